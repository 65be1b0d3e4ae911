"""The CLI's map commands end to end: ingest, list, show, score, best-view, rm, and their exit codes."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from lidia_cli.main import (
    EXIT_INVALID_INPUT,
    EXIT_MAP_CORRUPT,
    EXIT_MAP_EXISTS,
    EXIT_MAP_NOT_FOUND,
    EXIT_TOO_LARGE,
    app,
)
from lidia_core import Camera, LandmarkMap, Scene, Sun, best_view, look_at_T_cw, score
from lidia_core.demo import demo_scene
from lidia_service.schemas import T_cw_to_wire
from tests.scenes import EXAMPLES, SHARED_DATA

runner = CliRunner()


def lidia(*args, env=None):
    return runner.invoke(app, [str(a) for a in args], env=env)


@pytest.fixture
def files(tmp_path):
    """The demo's landmarks, mesh and camera written as a user would have them, plus poses and lights files."""
    demo = demo_scene(n_landmarks=800, seed=3)
    np.save(tmp_path / "points.npy", demo.landmarks.points)
    demo.mesh.export(tmp_path / "craft.ply")
    (tmp_path / "camera.json").write_text(json.dumps(demo.camera.to_dict()))
    T = look_at_T_cw([[13.0, 2.0, 3.0], [-9.0, 9.0, 1.0], [0.0, -12.0, 6.0]], [0.0, 0.0, 0.0])
    wires = [T_cw_to_wire(t) for t in T]
    (tmp_path / "poses.json").write_text(json.dumps({"poses": [w["pose"] for w in wires]}))
    (tmp_path / "poses.csv").write_text("qw,qx,qy,qz,tx,ty,tz\n" + "".join(
        ",".join(map(repr, w["q_cw"] + w["t_cw"])) + "\n" for w in wires))  # fmt: skip
    np.savez(tmp_path / "poses.npz", T_wc=np.linalg.inv(T))
    (tmp_path / "lights.json").write_text(json.dumps({"lights": [{"type": "sun", "direction": [-1.0, 0.3, -0.2]}]}))
    return tmp_path, T, demo


def test_ingest_then_score_matches_the_core_on_the_same_arrays(files):
    d, T, demo = files
    store = d / "store"
    r = lidia("ingest", "points", d / "points.npy", "--camera", d / "camera.json", "--mesh", d / "craft.ply",
              "--name", "craft", "--store", store)  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "100.0% of landmarks within" in r.stdout
    mesh = trimesh.load(d / "craft.ply", process=False)
    expected = score(LandmarkMap(np.load(d / "points.npy")), Scene(mesh.vertices, mesh.faces),
                     Camera(**json.loads((d / "camera.json").read_text())), T, [Sun((-1.0, 0.3, -0.2))])  # fmt: skip
    outputs = {}
    for poses in ("poses.json", "poses.csv", "poses.npz"):
        out = d / f"result-{poses.replace('.', '-')}.json"
        r = lidia("score", "craft", "--poses", d / poses, "--lights", d / "lights.json", "--out", out, "--store", store)
        assert r.exit_code == 0, r.output
        doc = json.loads(out.read_text())
        outputs[poses] = doc
        np.testing.assert_allclose([x["lidia"] for x in doc["results"]], expected.lidia, rtol=1e-9)
        np.testing.assert_allclose([x["fif"] for x in doc["results"]], expected.fif, rtol=1e-9)
        assert [x["n_lidia"] for x in doc["results"]] == expected.n_lidia.tolist()
    counts = {
        json.dumps([[x[k] for k in ("n_fov", "n_geo", "n_lidia")] for x in o["results"]]) for o in outputs.values()
    }
    assert len(counts) == 1  # every form of the same poses sees the same sets
    # The same results as CSV and NPZ.
    for suffix in ("csv", "npz"):
        out = d / f"result.{suffix}"
        assert lidia("score", "craft", "--poses", d / "poses.json", "--lights", d / "lights.json", "--out", out,
                     "--store", store).exit_code == 0  # fmt: skip
    csv_rows = (d / "result.csv").read_text().splitlines()
    assert csv_rows[0] == "index,lidia,fif,n_fov,n_geo,n_lidia,graded,inside_mesh" and len(csv_rows) == 4  # with normals
    np.testing.assert_allclose([float(row.split(",")[1]) for row in csv_rows[1:]], expected.lidia, rtol=1e-12)
    with np.load(d / "result.npz") as z:
        np.testing.assert_allclose(z["fif"], expected.fif, rtol=1e-12)
        np.testing.assert_array_equal(z["n_geo"], expected.n_geo)


def test_best_view_cli_matches_the_core(files):
    d, _, demo = files
    r = lidia(
        "best-view", "demo", "--position", "12,-3,2", "--lights", d / "lights.json", "--directions", "300", "--json"
    )
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    view = best_view(demo_scene().landmarks, demo_scene().scene, demo.camera, [12, -3, 2], [Sun((-1.0, 0.3, -0.2))],
                     n_directions=300)  # fmt: skip
    for name in ("lidia", "fif"):
        assert doc["best"][name]["quality"] == pytest.approx(view.best[name].quality, rel=1e-12)
        np.testing.assert_allclose(doc["best"][name]["T_cw"], view.best[name].T_cw, atol=1e-12)
        np.testing.assert_allclose(doc["best"][name]["direction"], view.best[name].direction, atol=1e-12)


def test_maps_list_show_rm_and_exit_codes(files):
    d, _, _ = files
    store = d / "store"
    ingest = ("ingest", "points", d / "points.npy", "--camera", d / "camera.json", "--store", store)
    assert lidia(*ingest, "--name", "one").exit_code == 0
    assert lidia(*ingest, "--name", "two").exit_code == 0
    r = lidia(*ingest, "--name", "one")
    assert r.exit_code == EXIT_MAP_EXISTS and "--replace" in r.stderr
    assert lidia(*ingest, "--name", "one", "--replace").exit_code == 0
    r = lidia(*ingest, "--name", "../up")
    assert r.exit_code == EXIT_INVALID_INPUT and not (d / "up").exists()
    listing = json.loads(lidia("maps", "list", "--store", store, "--json").stdout)
    assert [(m["name"], m["ok"], m["has_mesh"]) for m in listing] == [("one", True, False), ("two", True, False)]
    shown = json.loads(lidia("maps", "show", "two", "--store", store).stdout)
    assert shown["counts"]["landmarks"] == 800 and "no mesh" in " ".join(shown["notes"])
    # A corrupted map is reported, the others still listed and usable.
    (store / "maps" / "two" / "landmarks.npy").write_bytes(b"\x93NUMPY broken")
    r = lidia("score", "two", "--poses", d / "poses.json", "--store", store)
    assert r.exit_code == EXIT_MAP_CORRUPT and "landmarks.npy" in r.stderr
    assert lidia("score", "one", "--poses", d / "poses.json", "--store", store).exit_code == 0
    assert lidia("maps", "rm", "two", "--store", store).exit_code == 0
    assert lidia("maps", "rm", "two", "--store", store).exit_code == EXIT_MAP_NOT_FOUND
    r = lidia("score", "nothing", "--poses", d / "poses.json", "--store", store)
    assert r.exit_code == EXIT_MAP_NOT_FOUND and r.stderr.count("\n") == 1


def test_score_without_mesh_says_occlusion_is_not_modelled(files):
    d, _, _ = files
    store = d / "store"
    lidia("ingest", "points", d / "points.npy", "--camera", d / "camera.json", "--name", "flat", "--store", store)
    r = lidia("score", "flat", "--poses", d / "poses.json", "--store", store)
    assert r.exit_code == 0
    assert json.loads(r.stdout)["occlusion_modelled"] is False and "no mesh" in r.stderr


@pytest.mark.parametrize(
    ("content", "field"),
    [
        ({"poses": [{"T_cw": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]}]}, "poses[0].T_cw"),
        ({"poses": [{"q_cw": [1, 0, 0, 0], "t_cw": [0, 0, 0], "T_cw": [[1, 0, 0, 0]] * 4}]}, "poses[0]"),
        ({"poses": [{"q_cw": [1.2, 0, 0, 0], "t_cw": [0, 0, 0]}]}, "poses[0].q_cw"),
        ({"lights": []}, "poses.json"),
    ],
)
def test_score_bad_poses_exit_3_naming_file_and_field(files, content, field):
    d, _, _ = files
    (d / "poses.json").write_text(json.dumps(content))
    r = lidia("score", "demo", "--poses", d / "poses.json")
    assert r.exit_code == EXIT_INVALID_INPUT
    assert field in r.stderr and r.stderr.strip().count("\n") == 0


def test_input_over_the_size_limit_exits_7(files):
    d, _, _ = files
    r = lidia("ingest", "points", d / "points.npy", "--camera", d / "camera.json", "--name", "big", "--store",
              d / "store", env={"LIDIA_MAX_UPLOAD_BYTES": "1000"})  # fmt: skip
    assert r.exit_code == EXIT_TOO_LARGE and "points.npy" in r.stderr
    assert not (d / "store" / "maps" / "big").exists()


def test_bad_mesh_and_camera_files_exit_3(files, tmp_path):
    d, _, _ = files
    (d / "empty.obj").write_bytes(b"")
    (d / "badcam.json").write_text(json.dumps({"fx": -1, "fy": 1, "cx": 0, "cy": 0, "width": 10, "height": 10}))
    r = lidia("ingest", "points", d / "points.npy", "--camera", d / "camera.json", "--mesh", d / "empty.obj",
              "--name", "x", "--store", d / "store")  # fmt: skip
    assert r.exit_code == EXIT_INVALID_INPUT and "empty.obj" in r.stderr
    r = lidia(
        "ingest", "points", d / "points.npy", "--camera", d / "badcam.json", "--name", "x", "--store", d / "store"
    )
    assert r.exit_code == EXIT_INVALID_INPUT and "badcam.json: camera.fx" in r.stderr
    assert not (d / "store" / "maps" / "x").exists()


def test_ingest_colmap_models_from_the_cli(tmp_path):
    store = tmp_path / "store"
    r = lidia("ingest", "colmap", EXAMPLES / "colmap" / "text", "--name", "lab-text", "--store", store, "--json")
    assert r.exit_code == 0, r.output
    manifest = json.loads(r.stdout)
    points3d = [ln for ln in (EXAMPLES / "colmap" / "text" / "points3D.txt").read_text().splitlines() if ln[:1] != "#"]
    assert manifest["counts"]["landmarks"] == len(points3d) and manifest["camera"]["fx"] == 500.0
    assert manifest["has_mesh"] is False and "no mesh" in r.stderr
    r = lidia("ingest", "colmap", EXAMPLES / "colmap" / "sparse" / "0", "--mesh", EXAMPLES / "craft.ply", "--name",
              "lab", "--min-track-length", "3", "--store", store, "--json")  # fmt: skip
    assert r.exit_code == 0, r.output
    shorter = sum(len(ln.split()[8:]) // 2 < 3 for ln in points3d)  # tracks of fewer than three images
    assert json.loads(r.stdout)["counts"]["landmarks"] == len(points3d) - shorter
    assert json.loads(r.stdout)["consistency"]["share_within_delta"] == 1.0  # the points lie on the mesh
    r = lidia("ingest", "colmap", EXAMPLES, "--name", "nope", "--store", store)  # a folder without a model
    assert r.exit_code == EXIT_INVALID_INPUT and "cameras" in r.stderr


@pytest.mark.skipif(not SHARED_DATA.is_dir(), reason="../shared/data is absent in this checkout")
def test_ingest_hubble_with_scale_and_score(tmp_path):
    mesh = trimesh.load(SHARED_DATA / "hubble" / "hubble.obj", force="mesh")
    points, _ = trimesh.sample.sample_surface(mesh, 1500, seed=9)
    np.save(tmp_path / "hubble_points.npy", points)
    (tmp_path / "cam.json").write_text(
        json.dumps({"fx": 500, "fy": 500, "cx": 320, "cy": 240, "width": 640, "height": 480})
    )
    scale = 13.2 / np.ptp(mesh.vertices, axis=0).max()
    store = tmp_path / "store"
    r = lidia("ingest", "points", tmp_path / "hubble_points.npy", "--camera", tmp_path / "cam.json", "--mesh",
              SHARED_DATA / "hubble" / "hubble.obj", "--scale", repr(float(scale)), "--name", "hubble", "--store", store, "--json")  # fmt: skip
    assert r.exit_code == 0, r.output
    manifest = json.loads(r.stdout)
    assert manifest["consistency"]["share_within_delta"] > 0.99
    assert max(np.ptp(np.array(manifest["consistency"]["mesh_bbox"]), axis=0)) == pytest.approx(13.2)
    T = look_at_T_cw([[20.0, 0.0, 0.0]], [0.0, 0.0, 0.0])
    (tmp_path / "p.json").write_text(json.dumps({"poses": [{"T_cw": T[0].tolist()}],
                                                  "lights": [{"type": "sun", "direction": [-1, 0, 0]}]}))  # fmt: skip
    r = lidia("score", "hubble", "--poses", tmp_path / "p.json", "--store", store)
    result = json.loads(r.stdout)["results"][0]
    assert 0 < result["n_lidia"] <= result["n_geo"] < result["n_fov"]
