"""The `visibility` option on the wire: REST/zenoh JSON requests, the zenoh binary header and the CLI reach the
core's fast mode, and unknown modes are refused."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pydantic import ValidationError
from typer.testing import CliRunner

from lidia_cli.main import EXIT_INVALID_INPUT, app
from lidia_core import Sun, score
from lidia_core.city import city_camera, generate_city, street_poses
from lidia_core.store import StoredMap
from lidia_service.binary import PoseBatchHeader
from lidia_service.handlers import best_view_request
from lidia_service.schemas import BestViewRequest, PlanRequest, QualityRequest, T_cw_to_wire
from tests.wire import score_stored


@pytest.fixture(scope="module")
def city_map():
    city = generate_city(300.0, 80_000, seed=4)
    return StoredMap("city", city.landmarks, city_camera(), city.scene, city.normals, {"map_checksum": "c" * 64})


def test_quality_request_in_fast_mode_gives_the_cores_fast_scores(city_map):
    T = street_poses(generate_city(300.0, 80_000, seed=4), 12, seed=3)
    sun = {"type": "sun", "direction": [-0.5, -0.3, -0.8]}
    wire = [T_cw_to_wire(t)["pose"] for t in T]
    responses = {mode: score_stored(city_map, QualityRequest(poses=wire, lights=[sun], visibility=mode))
                 for mode in ("exact", "fast")}  # fmt: skip
    core = score(city_map.landmarks, city_map.scene, city_map.camera, T, [Sun((-0.5, -0.3, -0.8))],
                 normals=city_map.normals, visibility="fast")  # fmt: skip
    fast = responses["fast"]
    assert fast.options.visibility == "fast" and responses["exact"].options.visibility == "exact"
    np.testing.assert_allclose([r.lidia for r in fast.results], core.lidia, rtol=1e-12)
    assert [r.n_fov for r in fast.results] == core.n_fov.tolist()
    # The fast mode's n_fov leaves out hidden boxes across the image border: it differs from the exact one here.
    assert [r.n_fov for r in fast.results] != [r.n_fov for r in responses["exact"].results]


def test_best_view_request_takes_the_fast_mode(city_map):
    request = BestViewRequest(position={"x": 0.0, "y": 0.0, "z": 1.6}, n_directions=50, visibility="fast")
    response = best_view_request(city_map, request)
    assert set(response.best) >= {"lidia", "fif"}


@pytest.mark.parametrize("model", [QualityRequest, BestViewRequest, PlanRequest])
def test_unknown_visibility_is_refused_by_every_request(model):
    base = {
        QualityRequest: {"poses": []},
        BestViewRequest: {"position": {"x": 0, "y": 0, "z": 0}},
        PlanRequest: {"mode": "sphere", "start": {"x": 0, "y": 1, "z": 0}, "goal": {"x": 0, "y": -1, "z": 0},
                      "sphere": {"center": {"x": 0, "y": 0, "z": 0}, "radius": 1.0}},
    }[model]  # fmt: skip
    assert model.model_validate({**base, "visibility": "fast"}).visibility == "fast"
    assert model.model_validate(base).visibility == "exact"
    with pytest.raises(ValidationError, match="visibility"):
        model.model_validate({**base, "visibility": "quick"})


def test_binary_header_carries_the_visibility():
    assert PoseBatchHeader.model_validate({"layout": "T_cw", "n": 0, "visibility": "fast"}).visibility == "fast"
    with pytest.raises(ValidationError):
        PoseBatchHeader.model_validate({"layout": "T_cw", "n": 0, "visibility": "quick"})


def test_cli_score_takes_visibility_and_refuses_an_unknown_one(tmp_path):
    T = street_poses(generate_city(300.0, 80_000, seed=4), 2, seed=3)
    poses = tmp_path / "poses.json"
    poses.write_text(json.dumps({"poses": [T_cw_to_wire(t)["pose"] for t in T[:1]]}))
    runner = CliRunner()
    ok = runner.invoke(app, ["score", "demo", "--poses", str(poses), "--visibility", "fast", "--json"])
    assert ok.exit_code == 0, ok.output
    assert json.loads(ok.stdout)["options"]["visibility"] == "fast"
    bad = runner.invoke(app, ["score", "demo", "--poses", str(poses), "--visibility", "quick"])
    assert bad.exit_code == EXIT_INVALID_INPUT
    assert "visibility" in bad.output
