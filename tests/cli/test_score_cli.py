"""The CLI's score and best-view commands against the core, and their exit codes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lidia_cli.main import (
    EXIT_INVALID_INPUT,
)
from lidia_core import Sun, best_view
from lidia_core.demo import demo_scene
from tests.helpers.cli import lidia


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
