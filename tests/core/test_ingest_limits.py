"""Ingest refuses what would exhaust or poison the server, before loading where the file's header tells: lying
.npy headers, complex arrays, too many landmarks or faces, coordinates whose squares overflow, glTF buffers
outside the file's folder."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from lidia_core import Camera
from lidia_core.demo import demo_scene
from lidia_core.errors import InvalidInput, TooLarge
from lidia_core.headers import count_lines, mesh_face_bound, npy_header, ply_counts
from lidia_core.ingest import IngestOptions, ingest_points, read_mesh, read_points
from tests.helpers.ingest import lying_npy

CAMERA = Camera(500.0, 500.0, 320.0, 240.0, 640, 480)


def test_npy_whose_header_claims_a_huge_shape_is_refused_before_loading(tmp_path):
    path = lying_npy(tmp_path / "huge.npy")
    assert path.stat().st_size < 200
    with pytest.raises(InvalidInput, match=r"claims shape \(1000000000000, 3\)"):
        read_points(path)


def test_complex_and_non_numeric_npy_are_refused(tmp_path):
    np.save(tmp_path / "c.npy", np.ones((4, 3), dtype=np.complex128))
    with pytest.raises(InvalidInput, match="complex128"):
        read_points(tmp_path / "c.npy")
    np.save(tmp_path / "s.npy", np.array([["a", "b", "c"]]))
    with pytest.raises(InvalidInput, match="real numbers"):
        read_points(tmp_path / "s.npy")
    np.save(tmp_path / "ok.npy", np.ones((4, 3), dtype=np.float32))
    points, _ = read_points(tmp_path / "ok.npy")
    assert points.dtype == np.float64 and points.shape == (4, 3)


def test_npy_header_reads_shape_and_dtype(tmp_path):
    np.save(tmp_path / "a.npy", np.zeros((7, 3), dtype="<i4"))
    assert npy_header(tmp_path / "a.npy") == ((7, 3), np.dtype("<i4"))


def test_landmark_limits_are_checked_from_headers(tmp_path):
    points = np.random.default_rng(0).normal(size=(50, 3))
    np.save(tmp_path / "p.npy", points)
    trimesh.PointCloud(points).export(tmp_path / "p.ply")
    np.savetxt(tmp_path / "p.csv", points, delimiter=",")
    assert ply_counts(tmp_path / "p.ply")["vertex"] == 50
    assert count_lines(tmp_path / "p.csv") == 51  # 50 lines and the empty one after the last newline
    for name in ("p.npy", "p.ply", "p.csv"):
        with pytest.raises(TooLarge, match="over the limit of 49"):
            read_points(tmp_path / name, max_landmarks=49)
        assert read_points(tmp_path / name, max_landmarks=50)[0].shape == (50, 3)


def test_a_ply_header_claiming_many_vertices_is_refused_without_loading(tmp_path):
    # The header claims 10⁹ vertices; the body holds none: the limit answers before any parser runs.
    (tmp_path / "lie.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1000000000\nproperty float x\n"
                                       b"property float y\nproperty float z\nend_header\n")  # fmt: skip
    with pytest.raises(TooLarge, match="1000000000 landmarks"):
        read_points(tmp_path / "lie.ply", max_landmarks=5_000_000)


def test_face_limits_are_checked_before_and_after_loading(tmp_path):
    mesh = demo_scene(n_landmarks=10).mesh
    for suffix in ("ply", "stl", "off", "obj", "glb"):
        path = tmp_path / f"m.{suffix}"
        mesh.export(path)
        bound = mesh_face_bound(path)
        assert bound is None or bound >= len(mesh.faces)
        with pytest.raises(TooLarge, match="mesh faces"):
            read_mesh(path, max_faces=len(mesh.faces) - 1)
        assert len(read_mesh(path, max_faces=len(mesh.faces)).faces) == len(mesh.faces)


def test_coordinates_whose_squares_overflow_are_refused(tmp_path):
    points = np.random.default_rng(1).normal(size=(20, 3))
    points[7] = [1e300, 0.0, 0.0]
    np.save(tmp_path / "far.npy", points)
    with pytest.raises(InvalidInput, match=r"point 7 lies beyond ±1e\+09 m"):
        ingest_points(tmp_path / "far.npy", camera=CAMERA)
    np.save(tmp_path / "near.npy", points[[0, 1, 2, 3]] * 1e6)
    with pytest.raises(InvalidInput, match="after scale"):
        ingest_points(tmp_path / "near.npy", camera=CAMERA, options=IngestOptions(scale=1e4))


def _gltf(folder, uri: str):
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    faces = np.array([0, 1, 2], np.uint32)
    blob = vertices.tobytes() + faces.tobytes()
    document = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
                "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
                "buffers": [{"uri": uri, "byteLength": len(blob)}],
                "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 36},
                                {"buffer": 0, "byteOffset": 36, "byteLength": 12}],
                "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3",
                               "max": [1, 1, 0], "min": [0, 0, 0]},
                              {"bufferView": 1, "componentType": 5125, "count": 3, "type": "SCALAR"}]}  # fmt: skip
    return blob, document


@pytest.mark.parametrize("uri", ["../secret.bin", "/etc/secret.bin", "file:///tmp/secret.bin", "sub/../../secret.bin"])
def test_gltf_buffers_outside_the_files_folder_are_refused(tmp_path, uri):
    folder = tmp_path / "upload"
    folder.mkdir()
    blob, document = _gltf(folder, uri)
    (tmp_path / "secret.bin").write_bytes(blob)
    (folder / "m.gltf").write_text(json.dumps(document))
    with pytest.raises(InvalidInput, match=r"buffers\[0\]\.uri: must name a file in the glTF's own folder"):
        read_mesh(folder / "m.gltf")


def test_gltf_buffers_in_the_files_folder_load(tmp_path):
    blob, document = _gltf(tmp_path, "m.bin")
    (tmp_path / "m.bin").write_bytes(blob)
    (tmp_path / "m.gltf").write_text(json.dumps(document))
    assert len(read_mesh(tmp_path / "m.gltf").faces) == 1


def test_trimesh_itself_refuses_a_buffer_outside_the_folder(tmp_path):
    # The pinned trimesh (>= 5.2.5) follows no glTF buffer URI out of the file's folder even without our check.
    folder = tmp_path / "upload"
    folder.mkdir()
    blob, document = _gltf(folder, "../secret.bin")
    (tmp_path / "secret.bin").write_bytes(blob)
    (folder / "m.gltf").write_text(json.dumps(document))
    with pytest.raises(ValueError, match="escapes"):
        trimesh.load(str(folder / "m.gltf"), process=False)
