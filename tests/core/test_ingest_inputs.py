"""Mesh files that lose precision or cannot be decoded say so; vertices no face uses are dropped alike."""

from __future__ import annotations

import json
import struct
import warnings

import numpy as np
import pytest
import trimesh

from lidia_core import Camera, Scene
from lidia_core.errors import InvalidInput
from lidia_core.ingest import IngestOptions, IngestWarning, build_bundle, read_mesh


def grid(n: int, cell: float, offset) -> trimesh.Trimesh:
    g = np.arange(n + 1) * cell
    x, y = np.meshgrid(g, g, indexing="ij")
    vertices = np.column_stack([x.ravel(), y.ravel(), 0.1 * np.sin(x.ravel() + y.ravel())]) + offset
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    return trimesh.Trimesh(vertices, np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])]),
                           process=False)  # fmt: skip


def test_float32_mesh_far_from_its_origin_warns_then_refuses(tmp_path):
    far = np.array([1.0e6, -2.0e6, 0.0])
    # A coarse grid (0.5 m cells, which float32 still holds at 2e6 m: a spacing of 0.25 m) with a patch of 2 cm
    # faces beside it, which it does not: those are lost.
    coarse, fine = grid(20, 0.5, far), grid(4, 0.02, far + [3.0, 3.0, 1.0])
    mixed = trimesh.util.concatenate([coarse, fine])
    path = tmp_path / "far.ply"
    mixed.export(path)  # trimesh's PLY export writes float32 vertices
    mesh = read_mesh(path)
    notes = mesh.metadata["lidia_notes"]
    assert len(notes) == 1 and str(path) in notes[0] and "float32" in notes[0]
    lost = len(mixed.faces) - Scene(np.asarray(mesh.vertices), np.asarray(mesh.faces)).n_faces
    assert 0 < lost <= len(fine.faces)
    assert f"{lost} of {len(mixed.faces)} faces" in notes[0]
    points = np.asarray(coarse.vertices)[:50]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        bundle = build_bundle(points, None, Camera(100, 100, 50, 50, 100, 100), mesh, IngestOptions(), {})
    assert notes[0] in bundle.info["notes"]
    assert any(issubclass(w.category, IngestWarning) and "float32" in str(w.message) for w in caught)
    # Most of the faces lost: refused, naming the file.
    path = tmp_path / "fine.ply"
    fine.export(path)
    with pytest.raises(InvalidInput, match="float32") as err:
        read_mesh(path)
    assert err.value.field == str(path)
    # The same meshes near the origin, or in float64, lose nothing and say nothing.
    near = tmp_path / "near.ply"
    trimesh.util.concatenate([grid(20, 0.5, 0.0), grid(4, 0.02, [3.0, 3.0, 1.0])]).export(near)
    assert "lidia_notes" not in read_mesh(near).metadata


def _glb(doc: dict) -> bytes:
    body = json.dumps(doc).encode()
    body += b" " * (-len(body) % 4)
    return b"glTF" + struct.pack("<II", 2, 12 + 8 + len(body)) + struct.pack("<II", len(body), 0x4E4F534A) + body


def test_draco_compressed_glb_is_refused_naming_the_file_and_the_decoder(tmp_path):
    path = tmp_path / "craft.glb"
    ext = "KHR_draco_mesh_compression"
    path.write_bytes(_glb({"asset": {"version": "2.0"}, "extensionsUsed": [ext], "extensionsRequired": [ext],
                           "meshes": [], "buffers": []}))  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing is loaded, so nothing warns
        with pytest.raises(InvalidInput, match="Draco") as err:
            read_mesh(path)
    assert err.value.field == str(path) and "DracoPy" in str(err.value)


def test_unused_vertices_are_dropped_whatever_their_values(tmp_path):
    vertices = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [np.nan, 0.0, 0.0], [50.0, 50.0, 50.0]])
    scene = Scene(vertices, np.array([[0, 1, 2]]))
    assert scene.vertices.shape == (3, 3) and scene.diameter == pytest.approx(np.sqrt(2.0))
    with pytest.raises(InvalidInput, match="a face uses"):
        Scene(vertices, np.array([[0, 1, 3]]))
    path = tmp_path / "stray.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv nan nan nan\nf 1 2 3\n")
    assert len(read_mesh(path).faces) == 1
    path.write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n")
    with pytest.raises(InvalidInput, match="non-finite") as err:
        read_mesh(path)
    assert err.value.field == str(path)
