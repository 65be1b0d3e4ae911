"""The engine as the one operations layer: every transport's scoring goes through ``Engine.score_poses`` (one
poses limit, one counter, the light masks of its cache), plans read that cache too, and operations carry one
name on every transport."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lidia_core import Sun, score
from lidia_core.demo import demo_map, demo_ring
from lidia_core.errors import TooLarge
from lidia_service import engine as engine_module
from lidia_service.binary import POSE_BATCH_ENCODING, encode_pose_batch
from lidia_service.engine import Engine
from lidia_service.schemas import Options, PlanRequest, QualityRequest
from lidia_service.settings import Settings
from tests.helpers.http import metric_value
from tests.service.conftest import zget

SUN = {"type": "sun", "direction": [-0.6, 0.5, -0.4]}


@pytest.fixture
def mask_casts(monkeypatch):
    """The illumination masks the engine casts (its cache misses), one entry per light."""
    casts = []
    real = engine_module.ordered_illumination_mask

    def counted(landmarks, scene, light):
        casts.append(light.key)
        return real(landmarks, scene, light)

    monkeypatch.setattr(engine_module, "ordered_illumination_mask", counted)
    return casts


@pytest.fixture
def engine(tmp_path):
    return Engine(Settings(store=tmp_path / "store", demo=True, zenoh=False, max_poses=40))


def test_score_poses_in_chunks_casts_each_light_once_and_gives_the_cores_numbers(engine, mask_casts):
    T = demo_ring(17)
    done = []
    options = Options()
    lights = QualityRequest.model_validate({"poses": [], "lights": [SUN]}).lights
    stored, chunked = engine.score_poses("demo", T, lights, options, chunk_poses=5,
                                         progress=lambda a, n: done.append((a, n)))  # fmt: skip
    assert done == [(5, 17), (10, 17), (15, 17), (17, 17)]
    assert len(mask_casts) == 1  # four chunks, one mask
    engine.score_poses("demo", T[:3], lights, options)
    assert len(mask_casts) == 1  # and the next request finds it cached
    demo = demo_map()
    whole = score(demo.landmarks, demo.scene, demo.camera, T, [Sun(SUN["direction"])], normals=demo.normals)
    for key in ("n_fov", "n_geo", "n_lidia", "inside_mesh"):
        np.testing.assert_array_equal(getattr(chunked, key), getattr(whole, key), err_msg=key)
    for key in ("lidia", "fif", "graded"):
        np.testing.assert_allclose(getattr(chunked, key), getattr(whole, key), rtol=1e-12, err_msg=key)
    assert chunked.n_rays == whole.n_rays and stored.name == "demo"


def test_score_poses_refuses_more_poses_than_the_limit_whatever_the_transport(engine):
    with pytest.raises(TooLarge, match="41 poses in one request; the limit is 40"):
        engine.score_poses("demo", demo_ring(41), [], Options())


def test_plans_read_the_engines_mask_cache(engine, mask_casts):
    request = PlanRequest.model_validate({"lights": [SUN], "iterations": 30, "mode": "sphere"})
    first = engine.plan("demo", request)
    second = engine.plan("demo", request)
    assert len(mask_casts) == 1  # the second plan cast no mask
    assert first.model_dump(exclude={"seconds"}) == second.model_dump(exclude={"seconds"})


def test_the_binary_batch_goes_through_the_engine(http, zsession, server):
    limit = server.settings.max_poses
    def scored() -> float:
        (line,) = [x for x in http.get("/metrics").text.splitlines() if x.startswith("lidia_poses_scored_total ")]
        return float(line.split()[1])

    before = scored()
    values = demo_ring(6).reshape(6, 16)
    ok, payload, _, _ = zget(zsession, "lidia/v1/maps/demo/quality", encode_pose_batch("T_cw", values, lights=[SUN]),
                             POSE_BATCH_ENCODING)  # fmt: skip
    assert ok and scored() == before + 6
    over = np.tile(values[:1], (limit + 1, 1))
    ok, payload, _, _ = zget(zsession, "lidia/v1/maps/demo/quality", encode_pose_batch("T_cw", over), POSE_BATCH_ENCODING)
    problem = json.loads(payload)
    assert not ok and problem["status"] == 413
    assert problem["detail"] == f"{limit + 1} poses in one request; the limit is {limit}"  # the JSON path's words


def test_operations_carry_one_name_on_every_transport(http, zsession):
    http.get("/v1/maps")
    http.get("/v1/maps/demo")
    assert zget(zsession, "lidia/v1/maps")[0] and zget(zsession, "lidia/v1/maps/demo")[0]
    for operation in ("list_maps", "get_map"):
        for transport in ("rest", "zenoh"):
            assert metric_value(http, "lidia_requests_total", operation=operation, transport=transport,
                                outcome="ok") >= 1, (operation, transport)  # fmt: skip
    names = {line.split('operation="')[1].split('"')[0] for line in http.get("/metrics").text.splitlines()
             if line.startswith("lidia_requests_total{")}  # fmt: skip
    assert names <= set(engine_module.OPERATIONS)


def test_cli_score_of_many_poses_casts_each_light_once(tmp_path, mask_casts):
    from typer.testing import CliRunner

    from lidia_cli.main import PROGRESS_CHUNK, app

    n = 2 * PROGRESS_CHUNK + 500  # three progress chunks
    np.savez(tmp_path / "poses.npz", T_cw=np.tile(demo_ring(4), (n // 4 + 1, 1, 1))[:n])
    (tmp_path / "lights.json").write_text(json.dumps({"lights": [SUN, {**SUN, "direction": [0.3, 0.2, -1.0]}]}))
    r = CliRunner().invoke(app, ["score", "demo", "--poses", str(tmp_path / "poses.npz"), "--lights",
                                 str(tmp_path / "lights.json"), "--out", str(tmp_path / "out.csv"),
                                 "--store", str(tmp_path / "store")])  # fmt: skip
    assert r.exit_code == 0, r.stderr
    assert len(mask_casts) == 2  # one per light, not one per light and chunk
    assert len((tmp_path / "out.csv").read_text().splitlines()) == n + 1
