"""The CLI's ingest commands end to end: point files and COLMAP models, with their meshes, and their exit codes."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from lidia_cli.main import (
    EXIT_INVALID_INPUT,
    EXIT_TOO_LARGE,
)
from lidia_core import Camera, LandmarkMap, Scene, Sun, look_at_T_cw, score
from tests.helpers.cli import lidia
from tests.scenes import EXAMPLES, SHARED_DATA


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
