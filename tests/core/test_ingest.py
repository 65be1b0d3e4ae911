"""Ingest: COLMAP models (real ones from ../shared/data), point files, meshes, cameras, scale, transform, checks."""

from __future__ import annotations

import json
import shutil
import struct
import warnings

import numpy as np
import pytest
import trimesh

from lidia_core import Camera, InvalidInput
from lidia_core.errors import TooLarge
from lidia_core.ingest import (
    IngestOptions,
    IngestWarning,
    build_bundle,
    ingest_colmap,
    ingest_points,
    read_camera_json,
    read_colmap,
    read_mesh,
    read_points,
)
from tests.scenes import EXAMPLES, SHARED_DATA

MAUPERTUIS = SHARED_DATA / "colmap_maupertuis" / "reconstruction"
SCEAUX = SHARED_DATA / "colmap_sceaux" / "colmap_example_model_bin"
HUBBLE = SHARED_DATA / "hubble" / "hubble.obj"
MUNICH = SHARED_DATA / "munich" / "munich_merged.ply"
needs_shared = pytest.mark.skipif(not SHARED_DATA.is_dir(), reason="../shared/data is absent in this checkout")
# The shipped example model (examples/make_examples.py): the same model as text and as binary, PINHOLE camera.
EX_TEXT = EXAMPLES / "colmap" / "text"
EX_BIN = EXAMPLES / "colmap" / "sparse" / "0"
EX_CAMERA = Camera(500.0, 500.0, 320.0, 240.0, 640, 480)  # examples/camera.json, the camera it was written with
TEXT_MODELS = [pytest.param(EX_TEXT, id="examples-text"), pytest.param(MAUPERTUIS, id="maupertuis", marks=needs_shared)]
BIN_MODELS = [pytest.param(EX_BIN, id="examples-bin"), pytest.param(SCEAUX, id="sceaux", marks=needs_shared)]


def parse_points3d_txt(path):
    """An independent reader of COLMAP's points3D.txt: id -> (xyz, error, track length)."""
    out = {}
    for line in path.read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        f = line.split()
        out[int(f[0])] = (np.array(list(map(float, f[1:4]))), float(f[7]), (len(f) - 8) // 2)
    return out


def parse_points3d_bin(path):
    """An independent reader of COLMAP's points3D.bin."""
    out = {}
    with open(path, "rb") as fh:
        (n,) = struct.unpack("<Q", fh.read(8))
        for _ in range(n):
            pid, x, y, z, _r, _g, _b, err, track = struct.unpack("<Q3d3BdQ", fh.read(8 + 24 + 3 + 8 + 8))
            fh.read(8 * track)
            out[pid] = (np.array([x, y, z]), err, track)
    return out


@pytest.mark.parametrize("model_dir", TEXT_MODELS)
def test_colmap_text_model_reads_every_point_with_its_id(model_dir):
    model = read_colmap(model_dir)
    expected = parse_points3d_txt(model_dir / "points3D.txt")
    assert len(model.ids) == len(expected) == {EX_TEXT: 423, MAUPERTUIS: 1039}[model_dir]
    for pid, xyz, err, track in zip(model.ids, model.points, model.errors, model.track_lengths):
        e_xyz, e_err, e_track = expected[int(pid)]
        np.testing.assert_allclose(xyz, e_xyz, rtol=1e-12)
        assert err == pytest.approx(e_err) and track == e_track


@pytest.mark.parametrize("model_dir", BIN_MODELS)
def test_colmap_binary_model_reads_every_point_and_filters(model_dir):
    model = read_colmap(model_dir)
    expected = parse_points3d_bin(model_dir / "points3D.bin")
    assert len(model.ids) == len(expected) == {EX_BIN: 423, SCEAUX: 7862}[model_dir]
    order = np.argsort(model.ids)
    np.testing.assert_allclose(model.points[order], np.array([expected[k][0] for k in sorted(expected)]), rtol=1e-12)
    max_error = float(np.median([err for _, err, _ in expected.values()]))  # a filter that keeps about half
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        b = ingest_colmap(model_dir, options=IngestOptions(min_track_length=4, max_reprojection_error=max_error))
    want = {k for k, (_, err, track) in expected.items() if track >= 4 and err <= max_error}
    assert 0 < len(want) < len(expected) and set(b.landmarks.ids.tolist()) == want
    messages = " ".join(str(w.message) for w in caught if issubclass(w.category, IngestWarning))
    assert "no mesh" in messages
    if model_dir == SCEAUX:
        assert "SIMPLE_RADIAL" in messages and "distortion is ignored" in messages


def test_colmap_example_text_and_binary_models_are_the_same_model():
    text, binary = read_colmap(EX_TEXT), read_colmap(EX_BIN)
    np.testing.assert_array_equal(text.ids, binary.ids)
    np.testing.assert_allclose(binary.points, text.points, rtol=1e-15)
    np.testing.assert_array_equal(text.track_lengths, binary.track_lengths)
    # the example landmarks are the CSV's points (to its six digits), ids aside: the model keeps those seen twice
    csv_points = np.loadtxt(EXAMPLES / "landmarks.csv", delimiter=",", skiprows=1)[:, :3]
    assert np.abs(text.points[:, None, :] - csv_points[None]).max(axis=2).min(axis=1).max() < 1e-9


def test_colmap_radial_camera_warns_that_distortion_is_ignored(tmp_path):
    d = _copy_model(EX_TEXT, tmp_path / "model")
    (d / "cameras.txt").write_text("1 SIMPLE_RADIAL 640 480 500 320 240 0.01\n")
    with pytest.warns(IngestWarning, match="SIMPLE_RADIAL.*distortion is ignored"):
        b = ingest_colmap(d)
    assert b.camera == EX_CAMERA


@pytest.mark.parametrize(
    ("model_dir", "camera"),
    [pytest.param(EX_TEXT, EX_CAMERA, id="examples-pinhole"),
     pytest.param(MAUPERTUIS, Camera(1847.53, 1847.53, 959.5, 539.5, 1919, 1079), id="maupertuis-simple-pinhole",
                  marks=needs_shared)],
)  # fmt: skip
def test_colmap_pinhole_cameras_become_the_pinhole_camera(model_dir, camera):
    b = ingest_colmap(model_dir)
    assert b.camera == camera
    assert b.scene is None and b.normals is None


@pytest.mark.parametrize("model_dir", TEXT_MODELS)
def test_colmap_explicit_camera_json_wins(tmp_path, model_dir):
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"fx": 800, "fy": 810, "cx": 320, "cy": 240, "width": 640, "height": 480}))
    b = ingest_colmap(model_dir, camera=read_camera_json(cam))
    assert b.camera == Camera(800.0, 810.0, 320.0, 240.0, 640, 480)
    with pytest.raises(InvalidInput):
        ingest_colmap(model_dir, camera=read_camera_json(cam), camera_id=1)
    with pytest.raises(InvalidInput, match="camera_id"):
        ingest_colmap(model_dir, camera_id=7)


def _copy_model(src, dst):
    dst.mkdir()
    for f in src.iterdir():
        shutil.copy(f, dst / f.name)
        (dst / f.name).chmod(0o644)
    return dst


@pytest.mark.parametrize(
    ("model", "damage", "field_part"),
    [
        (EX_BIN, lambda d: (d / "points3D.bin").unlink(), "points3D"),
        (EX_BIN, lambda d: (d / "points3D.bin").write_bytes((d / "points3D.bin").read_bytes()[:4000]), "points3D.bin"),
        (EX_BIN, lambda d: (d / "images.bin").write_bytes(bytes(range(256)) * 20), "images.bin"),
        (EX_BIN, lambda d: (d / "cameras.bin").write_bytes(b""), "cameras.bin"),
        (EX_TEXT, lambda d: (d / "points3D.txt").write_text((d / "points3D.txt").read_text() + "7 1 2 zz\n"), ""),
        (EX_TEXT, lambda d: (d / "cameras.txt").write_text("1 NOT_A_MODEL 10 10 1 2 3\n"), ""),
    ],
    ids=["missing", "truncated", "garbage", "empty", "garbage-text-row", "unknown-camera-model"],
)
def test_colmap_broken_models_raise_invalid_input_naming_the_file(tmp_path, model, damage, field_part):
    d = _copy_model(model, tmp_path / "model")
    damage(d)
    with pytest.raises(InvalidInput) as err:
        read_colmap(d)
    assert str(d) in err.value.field and field_part in err.value.field


def test_colmap_folder_that_does_not_exist(tmp_path):
    with pytest.raises(InvalidInput, match="does not exist"):
        read_colmap(tmp_path / "nope")


# ----------------------------------------------------------------------------------------------------------------
def test_points_from_npy_csv_and_ply_agree(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 3))
    rows = [tuple(map(float, p)) for p in pts]
    np.save(tmp_path / "p.npy", pts)
    (tmp_path / "p.csv").write_text(
        "x,y,z,id\n" + "".join(f"{x!r},{y!r},{z!r},{i + 100}\n" for i, (x, y, z) in enumerate(rows))
    )
    (tmp_path / "q.csv").write_text("".join(f"{x!r},{y!r},{z!r}\n" for x, y, z in rows))
    trimesh.PointCloud(pts).export(tmp_path / "p.ply")
    for name in ("p.npy", "p.csv", "q.csv"):
        got, ids = read_points(tmp_path / name)
        np.testing.assert_array_equal(got, pts)
        assert (ids.tolist() == list(range(100, 150))) if name == "p.csv" else ids is None
    got, _ = read_points(tmp_path / "p.ply")
    np.testing.assert_allclose(got, pts, rtol=1e-6)  # PLY stores float32 here


@pytest.mark.parametrize(
    ("filename", "content", "where", "message"),
    [
        ("nan.csv", "x,y,z\n1,2,3\n1,nan,3\n", "nan.csv:3", "non-finite"),
        ("cols.csv", "1,2,3\n1,2\n", "cols.csv:2", "columns"),
        ("mixed.csv", "1,2,3\n1,2,3,4\n", "mixed.csv:2", "columns"),
        ("word.csv", "1,2,3\n1,two,3\n", "word.csv:2", "not a number"),
        ("empty.csv", "", "empty.csv", "empty"),
        ("pts.txt", "1,2,3\n", "pts.txt", "unsupported"),
    ],
)
def test_bad_point_files_name_the_file_and_line(tmp_path, filename, content, where, message):
    (tmp_path / filename).write_text(content)
    with pytest.raises(InvalidInput, match=message) as err:
        read_points(tmp_path / filename)
    assert err.value.field.endswith(where)


def test_bad_npy_point_files(tmp_path):
    np.save(tmp_path / "wide.npy", np.zeros((4, 4)))
    np.save(tmp_path / "nan.npy", np.array([[0.0, 1.0, np.nan]]))
    (tmp_path / "junk.npy").write_bytes(b"\x93NUMPY garbage")
    for name, message in (("wide.npy", "shape"), ("nan.npy", "non-finite"), ("junk.npy", "readable")):
        with pytest.raises(InvalidInput, match=message):
            read_points(tmp_path / name)


def test_file_over_the_size_limit_is_refused(tmp_path):
    np.save(tmp_path / "p.npy", np.zeros((1000, 3)))
    with pytest.raises(TooLarge, match="p.npy"):
        read_points(tmp_path / "p.npy", max_file_bytes=1000)


# ----------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("fmt", ["ply", "obj", "stl", "off", "glb"])
def test_meshes_in_every_format_read_back(tmp_path, fmt):
    mesh = trimesh.creation.icosphere(subdivisions=2)
    path = tmp_path / f"m.{fmt}"
    mesh.export(path)
    loaded = read_mesh(path)
    assert len(loaded.faces) == len(mesh.faces)
    np.testing.assert_allclose(loaded.area, mesh.area, rtol=1e-5)


def test_multipart_gltf_scene_is_flattened_with_its_transforms(tmp_path):
    scene = trimesh.Scene()
    scene.add_geometry(
        trimesh.creation.box(extents=(1, 1, 1)), transform=trimesh.transformations.translation_matrix((5, 0, 0))
    )
    scene.add_geometry(
        trimesh.creation.box(extents=(1, 1, 1)), transform=trimesh.transformations.translation_matrix((-5, 0, 0))
    )
    scene.export(tmp_path / "two.glb")
    loaded = read_mesh(tmp_path / "two.glb")
    assert len(loaded.faces) == 24
    np.testing.assert_allclose(loaded.bounds, [[-5.5, -0.5, -0.5], [5.5, 0.5, 0.5]], atol=1e-6)


@pytest.mark.parametrize(
    ("filename", "content", "message"),
    [("empty.ply", b"", "empty"), ("text.obj", b"this is not a mesh\n", "no triangles"),
     ("junk.stl", b"\x00\x01" * 10, "readable|no triangles"), ("cloud.txt", b"1 2 3", "unsupported")],
)  # fmt: skip
def test_bad_mesh_files_raise_invalid_input(tmp_path, filename, content, message):
    (tmp_path / filename).write_bytes(content)
    with pytest.raises(InvalidInput, match=message) as err:
        read_mesh(tmp_path / filename)
    assert filename in err.value.field


@needs_shared
def test_hubble_mesh_many_bodies_degenerate_faces_and_scale():
    mesh = read_mesh(HUBBLE)
    points, _ = trimesh.sample.sample_surface(mesh, 2000, seed=3)
    scale = 13.2 / np.ptp(mesh.vertices, axis=0).max()
    b = build_bundle(points, None, Camera(500, 500, 320, 240, 640, 480), mesh, IngestOptions(scale=scale), {})
    assert b.info["consistency"]["degenerate_faces_dropped"] == 16  # hubble.obj's degenerate faces, dropped
    assert np.ptp(b.scene.vertices, axis=0).max() == pytest.approx(13.2)
    assert np.ptp(b.landmarks.points, axis=0).max() == pytest.approx(13.2, rel=0.02)
    assert b.info["consistency"]["share_within_delta"] > 0.99
    assert any("degenerate" in n for n in b.info["notes"])


@needs_shared
def test_munich_city_block_ingests_with_normals_pointing_off_the_surface():
    mesh = read_mesh(MUNICH)
    points, faces = trimesh.sample.sample_surface(mesh, 1000, seed=5)
    b = build_bundle(points, None, Camera(500, 500, 320, 240, 640, 480), mesh, IngestOptions(), {})
    assert b.scene.n_faces > 38000 and b.info["consistency"]["share_within_delta"] > 0.99
    np.testing.assert_allclose(np.linalg.norm(b.normals, axis=1), 1.0, atol=1e-9)


# ----------------------------------------------------------------------------------------------------------------
def test_transform_and_scale_align_the_mesh_and_the_check_sees_misalignment(tmp_path):
    cube = trimesh.creation.box(extents=(2, 2, 2))
    points, _ = trimesh.sample.sample_surface(cube, 500, seed=1)  # the map: cube at the origin, in decimetres
    T = trimesh.transformations.rotation_matrix(0.7, (1, 2, 3))
    T[:3, 3] = (4.0, -1.0, 2.0)
    moved = cube.copy()
    moved.apply_transform(np.linalg.inv(T))  # the mesh in its own frame; T takes it back onto the map
    cam = Camera(500, 500, 320, 240, 640, 480)
    with pytest.warns(IngestWarning, match="misaligned"):
        bad = build_bundle(points, None, cam, moved, IngestOptions(), {})
    good = build_bundle(points, None, cam, moved, IngestOptions(transform=T, scale=0.1), {})
    assert bad.info["consistency"]["share_within_delta"] < 0.5
    assert good.info["consistency"]["share_within_delta"] == 1.0
    np.testing.assert_allclose(good.scene.bounds, [[-0.1] * 3, [0.1] * 3], atol=1e-12)
    np.testing.assert_allclose(good.landmarks.points, points * 0.1)


def test_consistency_share_counts_landmarks_within_delta_of_the_surface():
    plane = trimesh.Trimesh([[-5, -5, 0], [5, -5, 0], [5, 5, 0], [-5, 5, 0]], [[0, 1, 2], [0, 2, 3]])
    heights = np.array([0.0, 0.02, -0.04, 0.06, 0.2, -1.0, 0.049, 0.051])
    points = np.stack([np.zeros(8), np.linspace(-1, 1, 8), heights], axis=1)
    b = build_bundle(points, None, Camera(1, 1, 0, 0, 1, 1), plane, IngestOptions(consistency_delta=0.05), {})
    assert b.info["consistency"]["share_within_delta"] == pytest.approx(4 / 8)


def test_normals_are_those_of_the_nearest_face():
    cube = trimesh.creation.box(extents=(2, 2, 2))
    points = np.array([[0.2, 0.1, 1.0], [1.0, 0.3, -0.2], [0.0, -1.0, 0.5], [-0.3, 0.2, -1.0]])
    b = build_bundle(points, None, Camera(1, 1, 0, 0, 1, 1), cube, IngestOptions(), {})
    np.testing.assert_allclose(b.normals, [[0, 0, 1], [1, 0, 0], [0, -1, 0], [0, 0, -1]], atol=1e-12)


def test_a_small_valid_face_gets_a_unit_normal_and_the_map_scores_with_the_graded_model():
    # A 5 cm box and a sliver beside it of doubled area 5e-14 m²: kept (above 2e-12 of the squared extent), but
    # trimesh's face normal is zero under 1e-13, and the graded model refuses a zero normal.
    from lidia_core import Sun, look_at_T_cw, score

    box = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
    sliver = np.array([[0.035, 0.0, 0.0], [0.045, 0.0, 0.0], [0.04, 5e-12, 0.0]])
    mesh = trimesh.Trimesh(np.vstack([box.vertices, sliver]), np.vstack([box.faces, [[8, 9, 10]]]), process=False)
    points = np.vstack([trimesh.sample.sample_surface(box, 50, seed=0)[0], [[0.04, 1e-12, 0.0]]])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IngestWarning)
        b = build_bundle(points, None, Camera(300, 300, 160, 120, 320, 240), mesh, IngestOptions(), {})
    assert b.scene.n_faces == 13
    np.testing.assert_allclose(np.linalg.norm(b.normals, axis=1), 1.0, rtol=1e-12)
    np.testing.assert_allclose(np.abs(b.normals[-1]), [0.0, 0.0, 1.0], atol=1e-9)  # the sliver lies in z = 0
    T = look_at_T_cw([[0.2, 0.1, 0.15]], [0.0, 0.0, 0.0])
    r = score(b.landmarks, b.scene, b.camera, T, [Sun((0.0, 0.0, -1.0))], normals=b.normals)
    assert r.graded[0] > 0


def test_ingest_notes_the_mesh_vertices_it_drops():
    cube = trimesh.creation.box(extents=(2, 2, 2))
    vertices = np.vstack([cube.vertices, [[9.0, 9.0, 9.0]]])  # used by no face
    b = build_bundle(np.array([[0.2, 0.1, 1.0]]), None, Camera(1, 1, 0, 0, 1, 1),
                     trimesh.Trimesh(vertices, cube.faces, process=False), IngestOptions(), {})  # fmt: skip
    assert b.scene.vertices.shape[0] == 8
    assert any("1 mesh vertices no remaining face uses" in note for note in b.info["notes"])


def test_ingest_points_with_mesh_end_to_end(tmp_path):
    cube = trimesh.creation.box(extents=(2, 2, 2))
    cube.export(tmp_path / "cube.stl")
    points, _ = trimesh.sample.sample_surface(cube, 100, seed=2)
    np.save(tmp_path / "pts.npy", points)
    b = ingest_points(tmp_path / "pts.npy", camera=Camera(50, 50, 50, 50, 100, 100), mesh_path=tmp_path / "cube.stl")
    assert b.scene.n_faces == 12 and len(b.landmarks) == 100
    assert b.info["sources"]["kind"] == "points" and len(b.info["sources"]["mesh"]["sha256"]) == 64


@pytest.mark.parametrize(
    ("spec", "field"),
    [
        ({"fx": -5, "fy": 5, "cx": 1, "cy": 1, "width": 10, "height": 10}, "camera.fx"),
        ({"fx": 5, "fy": 5, "cx": 1, "cy": 1, "width": 0, "height": 10}, "camera.width"),
        ({"fx": 5, "fy": 5, "cx": 1, "cy": 1, "width": 10.5, "height": 10}, "camera.width"),
        ({"fx": 5, "fy": 5, "cx": 1, "width": 10, "height": 10}, "camera.cy"),
        ({"fx": 5, "fy": 5, "cx": 1, "cy": 1, "width": 10, "height": 10, "k1": 0.1}, "camera.k1"),
        ({"K": [[5, 0, 1], [0, 5, 1]], "width": 10, "height": 10}, "K"),
    ],
)
def test_bad_camera_files_name_the_file_and_field(tmp_path, spec, field):
    path = tmp_path / "cam.json"
    path.write_text(json.dumps(spec))
    with pytest.raises(InvalidInput) as err:
        read_camera_json(path)
    assert err.value.field == f"{path}: {field}"


def test_camera_from_K_file(tmp_path):
    path = tmp_path / "cam.json"
    path.write_text(json.dumps({"K": [[500, 0, 320], [0, 501, 240], [0, 0, 1]], "width": 640, "height": 480}))
    assert read_camera_json(path) == Camera(500.0, 501.0, 320.0, 240.0, 640, 480)


@pytest.mark.parametrize(
    "kwargs",
    [{"scale": 0.0}, {"scale": float("nan")}, {"transform": np.eye(3)}, {"transform": np.diag([1.0, 2.0, 1.0, 1.0])},
     {"transform": np.diag([1.0, 1.0, -1.0, 1.0])}, {"min_track_length": -1}, {"consistency_delta": 0.0}],
)  # fmt: skip
def test_bad_ingest_options_raise_invalid_input(kwargs):
    with pytest.raises(InvalidInput):
        IngestOptions(**kwargs)
