"""REST over a real uvicorn server on 127.0.0.1: answers equal the core's, errors are RFC 9457 problems."""

from __future__ import annotations

import io
import json
import zipfile

import httpx
import numpy as np
import pytest

from lidia_core import Sun, best_view, look_at_T_cw, score
from lidia_core.demo import demo_map, demo_scene
from lidia_service.schemas import T_cw_to_wire
from tests.helpers.http import SUN, assert_problem, ring_request, upload_files
from tests.scenes import EXAMPLES
from tests.service.conftest import running


def test_rest_health_ready_and_list(http):
    assert http.get("/healthz").json() == {"status": "ok"}
    assert http.get("/readyz").json() == {"status": "ready", "store": True, "zenoh": True}
    maps = http.get("/v1/maps").json()
    assert [m["name"] for m in maps] == ["demo"] and maps[0]["builtin"]
    assert http.get("/v1/maps/demo").json()["counts"]["landmarks"] == 3000


def test_rest_quality_equals_the_core(http):
    request, T = ring_request(include_landmark_ids=True, metric="logdet")
    body = http.post("/v1/maps/demo/quality", json=request).json()
    demo = demo_map()  # the service scores with the map's normals: the side-aware lighting rule
    expected = score(demo.landmarks, demo.scene, demo.camera, T, [Sun(SUN["direction"])], metric="logdet",
                     include_landmark_ids=True, normals=demo.normals)  # fmt: skip
    assert body["map_checksum"] == demo.landmarks.checksum and body["occlusion_modelled"] is True
    assert body["options"] == {"metric": "logdet", "perturbation": "camera", "include_landmark_ids": True,
                               "lighting": "side", "visibility": "exact"}  # fmt: skip
    assert body["lighting_applied"] == "side"
    np.testing.assert_allclose([r["lidia"] for r in body["results"]], expected.lidia, rtol=1e-12)
    np.testing.assert_allclose([r["fif"] for r in body["results"]], expected.fif, rtol=1e-12)
    assert [r["n_lidia"] for r in body["results"]] == expected.n_lidia.tolist()
    assert [r["landmark_ids"] for r in body["results"]] == [ids.tolist() for ids in expected.lidia_ids]


def test_rest_best_view_equals_the_core(http):
    body = http.post("/v1/maps/demo/best-view", json={"position": {"x": 12.0, "y": -4.0, "z": 3.0}, "lights": [SUN],
                                                     "n_directions": 200}).json()  # fmt: skip
    demo = demo_scene()
    view = best_view(
        demo.landmarks, demo.scene, demo.camera, [12.0, -4.0, 3.0], [Sun(SUN["direction"])], n_directions=200
    )
    for name in ("lidia", "fif"):
        assert body["best"][name]["quality"] == pytest.approx(view.best[name].quality, rel=1e-12)
        np.testing.assert_allclose(body["best"][name]["T_cw"], view.best[name].T_cw, atol=1e-12)
    assert body["n_orientations"] == 800


def test_rest_errors_are_problems_and_the_service_keeps_serving(http):
    request, _ = ring_request(2)
    assert_problem(http.post("/v1/maps/nope/quality", json=request), 404, "map-not-found")
    body = assert_problem(
        http.post("/v1/maps/demo/quality", json={"poses": [{"q_cw": [1, 0, 0, 0]}]}), 422, "invalid-input"
    )
    assert body["field"].startswith("poses")
    body = assert_problem(http.post("/v1/maps/demo/quality", json={"poses": [{"q_cw": [1.1, 0, 0, 0], "t_cw": [0, 0, 0]}]}),
                          422, "invalid-input")  # fmt: skip
    assert body["field"] == "poses[0].q_cw"
    assert_problem(http.post("/v1/maps/demo/quality", content=b"{not json", headers={"content-type": "application/json"}),
                   422, "invalid-input")  # fmt: skip
    assert_problem(http.post("/v1/maps/Bad..Name/quality", json=request), 422, "invalid-input")
    r = http.put("/v1/maps/demo/quality", json=request)
    assert_problem(r, 405, "method-not-allowed")
    assert r.headers["allow"] == "POST"
    assert http.patch("/v1/maps").headers["allow"] == "GET, POST"
    assert_problem(http.get("/v2/nothing"), 404, "not-found")
    assert http.post("/v1/maps/demo/quality", json=request).status_code == 200


def test_rest_limits_answer_413_problems(http, server):
    too_many = {"poses": [{"q_cw": [1, 0, 0, 0], "t_cw": [0, 0, 14]}] * (server.settings.max_poses + 1)}
    assert_problem(http.post("/v1/maps/demo/quality", json=too_many), 413, "too-large")
    big = b"{" + b" " * (server.settings.max_body_bytes + 10) + b"}"
    assert_problem(http.post("/v1/maps/demo/quality", content=big, headers={"content-type": "application/json"}),
                   413, "too-large")  # fmt: skip

    def chunks():  # no content-length: the limit is enforced while streaming
        for _ in range(server.settings.max_body_bytes // (1 << 20) + 2):
            yield b" " * (1 << 20)

    assert_problem(http.post("/v1/maps/demo/quality", content=chunks(), headers={"content-type": "application/json"}),
                   413, "too-large")  # fmt: skip
    assert http.get("/healthz").status_code == 200


def test_rest_upload_score_conflict_replace_delete(http, tmp_path):
    demo, files = upload_files(tmp_path)
    form = {"name": "craft", "camera": json.dumps(demo.camera.to_dict())}
    r = http.post("/v1/maps", data=form, files=files)
    assert r.status_code == 201, r.text
    manifest = r.json()
    assert manifest["counts"]["landmarks"] == 600 and manifest["consistency"]["share_within_delta"] == 1.0
    assert_problem(http.post("/v1/maps", data=form, files=files), 409, "map-exists")
    request, T = ring_request(4)
    body = http.post("/v1/maps/craft/quality", json=request).json()
    expected = score(demo.landmarks, demo.scene, demo.camera, T, [Sun(SUN["direction"])])
    np.testing.assert_allclose([x["lidia"] for x in body["results"]], expected.lidia, rtol=1e-12)
    assert http.post("/v1/maps", data={**form, "replace": "true"}, files=files).status_code == 201
    assert http.delete("/v1/maps/craft").status_code == 204
    assert_problem(http.delete("/v1/maps/craft"), 404, "map-not-found")
    assert_problem(http.post("/v1/maps/craft/quality", json=request), 404, "map-not-found")


@pytest.mark.parametrize(
    ("form", "files", "code"),
    [
        ({"name": "../up"}, {"landmarks": ("p.npy", b"x")}, "invalid-input"),
        ({"name": "x"}, {"landmarks": ("p.exe", b"x")}, "invalid-input"),
        ({"name": "x"}, {"landmarks": ("p.npy", b"\x93NUMPY junk")}, "invalid-input"),
        ({"name": "x", "camera": "{bad"}, {"landmarks": ("p.csv", b"1,2,3\n")}, "invalid-input"),
        ({"name": "x", "camera": json.dumps({"fx": -1, "fy": 1, "cx": 0, "cy": 0, "width": 4, "height": 4})},
         {"landmarks": ("p.csv", b"1,2,3\n")}, "invalid-input"),
        ({"name": "x"}, {"landmarks": ("m.zip", b"PK not a zip")}, "invalid-input"),
        ({"name": "demo"}, {"landmarks": ("p.csv", b"1,2,3\n")}, "invalid-input"),
        ({"name": "x", "sigma": "1e-13"}, {"landmarks": ("p.csv", b"1,2,3\n")}, "invalid-input"),  # < SIGMA_MIN
    ],
)  # fmt: skip
def test_rest_bad_uploads_are_refused_and_leave_nothing(http, server, form, files, code):
    assert_problem(http.post("/v1/maps", data=form, files=files), 422, code)
    assert http.get("/v1/maps").json()[1:] == []
    assert (
        not any(p.name != "demo" for p in (server.settings.store / "maps").glob("*"))
        if (server.settings.store / "maps").exists()
        else True
    )


def test_rest_zipped_colmap_upload_ignores_member_paths(http, server):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for f in (EXAMPLES / "colmap" / "text").iterdir():
            zf.write(f, arcname=f"../../escape/{f.name}")
    r = http.post("/v1/maps", data={"name": "maupertuis"}, files={"landmarks": ("model.zip", buf.getvalue())})
    assert r.status_code == 201, r.text
    assert r.json()["counts"]["landmarks"] == 423 and r.json()["has_mesh"] is False  # examples/colmap: 423 points
    assert not (server.settings.store.parent / "escape").exists()
    body = http.post("/v1/maps/maupertuis/quality", json={"poses": [{"q_cw": [1, 0, 0, 0], "t_cw": [0, 0, 0]}]}).json()
    assert body["occlusion_modelled"] is False


def test_rest_writes_need_the_token_when_one_is_set(service_settings, tmp_path):
    settings = service_settings.model_copy(update={"api_token": "s3cret", "zenoh": False, "store": tmp_path / "store"})
    demo, files = upload_files(tmp_path)
    form = {"name": "craft", "camera": json.dumps(demo.camera.to_dict())}
    with running(settings) as srv, httpx.Client(base_url=srv.url) as http:
        r = http.post("/v1/maps", data=form, files=files)
        assert_problem(r, 401, "unauthorized")
        assert r.headers["www-authenticate"] == "Bearer"
        assert_problem(
            http.post("/v1/maps", data=form, files=files, headers={"Authorization": "Bearer nope"}), 401, "unauthorized"
        )
        assert (
            http.post("/v1/maps", data=form, files=files, headers={"Authorization": "Bearer s3cret"}).status_code == 201
        )
        assert http.get("/v1/maps/craft").status_code == 200  # reads stay open
        assert http.post("/v1/maps/craft/quality", json=ring_request(2)[0]).status_code == 200
        assert_problem(http.delete("/v1/maps/craft"), 401, "unauthorized")
        assert http.delete("/v1/maps/craft", headers={"Authorization": "Bearer s3cret"}).status_code == 204
        assert http.get("/readyz").json()["zenoh"] == "disabled"


def test_rest_cors_is_off_by_default(http):
    r = http.get("/v1/maps", headers={"Origin": "https://example.org"})
    assert "access-control-allow-origin" not in r.headers


def test_rest_readyz_is_503_when_the_store_is_unreadable(service_settings, tmp_path):
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("x")
    settings = service_settings.model_copy(update={"store": blocker / "store", "zenoh": False})
    with running(settings) as srv, httpx.Client(base_url=srv.url) as http:
        assert http.get("/healthz").status_code == 200
        assert_problem(http.get("/readyz"), 503, "unavailable")


def test_rest_restart_keeps_maps_and_scores(service_settings, tmp_path):
    demo, files = upload_files(tmp_path)
    request, _ = ring_request(5)
    settings = service_settings.model_copy(update={"zenoh": False, "store": tmp_path / "store"})
    with running(settings) as srv, httpx.Client(base_url=srv.url) as http:
        assert http.post("/v1/maps", data={"name": "craft", "camera": json.dumps(demo.camera.to_dict())},
                         files=files).status_code == 201  # fmt: skip
        before = http.post("/v1/maps/craft/quality", json=request).json()
    with running(settings) as srv, httpx.Client(base_url=srv.url) as http:
        assert [m["name"] for m in http.get("/v1/maps").json()] == ["demo", "craft"]
        assert http.post("/v1/maps/craft/quality", json=request).json() == before


def _metric(text: str, sample: str) -> float:
    """One sample's value in Prometheus text (0 where it is not there yet)."""
    lines = [line for line in text.splitlines() if line.startswith(sample + " ")]
    return float(lines[0].split()[-1]) if lines else 0.0


def test_rest_metrics_count_cache_hits_and_latencies(http):
    # The server is shared by this module's tests: count what these three requests add, under a sun of their own.
    request, _ = ring_request(3)
    request["lights"] = [{"type": "sun", "direction": [0.3, -1.0, -0.45]}]
    samples = ('lidia_cache_events_total{event="miss",kind="mask"}', 'lidia_cache_events_total{event="hit",kind="mask"}',
               'lidia_request_seconds_count{operation="quality",transport="rest"}', "lidia_poses_scored_total")  # fmt: skip
    before = http.get("/metrics").text
    for _ in range(3):
        http.post("/v1/maps/demo/quality", json=request)
    text = http.get("/metrics").text
    assert [_metric(text, s) - _metric(before, s) for s in samples] == [1.0, 2.0, 3.0, 9.0]


def test_wire_pose_from_best_view_scores_its_quality(http):
    body = http.post("/v1/maps/demo/best-view", json={"position": {"x": 0.0, "y": 13.0, "z": 2.0}, "lights": [SUN],
                                                     "n_directions": 100}).json()  # fmt: skip
    best = body["best"]["lidia"]
    again = http.post("/v1/maps/demo/quality", json={"poses": [best["pose"]], "lights": [SUN]}).json()
    assert again["results"][0]["lidia"] == pytest.approx(best["quality"], rel=1e-9)
    assert T_cw_to_wire(np.array(best["T_cw"]))["q_cw"] == pytest.approx(best["q_cw"])
    assert demo_map().checksum == body["map_checksum"]


def test_rest_plan_equals_the_core_and_zenoh_agrees(http, zsession):
    from lidia_core.planning import plan_on_sphere
    from tests.service.conftest import zget

    body = {"mode": "sphere", "model": "lidia", "lights": [SUN], "start": {"x": 1.5, "y": 14.0, "z": 0.5},
            "goal": {"x": 1.5, "y": -14.0, "z": 0.5}, "sphere": {"center": {"x": 1.5, "y": 0.0, "z": 0.5}, "radius": 14.0},
            "iterations": 400, "seed": 2}  # fmt: skip
    rest = http.post("/v1/maps/demo/plan", json=body).json()
    demo = demo_map()
    core = plan_on_sphere(demo.landmarks, demo.scene, demo.camera, [Sun(SUN["direction"])], [1.5, 0, 0.5], 14.0,
                          [1.5, 14.0, 0.5], [1.5, -14.0, 0.5], iterations=400, step=np.deg2rad(8.6), seed=2,
                          normals=demo.normals)  # fmt: skip
    assert rest["found"] and core.found and rest["cost"] == pytest.approx(core.cost, rel=1e-12)
    np.testing.assert_allclose([n["T_cw"] for n in rest["nodes"]], core.T_cw, atol=1e-12)
    assert rest["tree_size"] == core.tree_size and rest["iterations"] == 400
    ok, payload, _, _ = zget(zsession, "lidia/v1/maps/demo/plan", json.dumps(body).encode())
    zen = json.loads(payload)
    assert ok and zen["cost"] == rest["cost"] and zen["nodes"] == rest["nodes"]
    bad = dict(body, box={"min": {"x": -1, "y": -1, "z": -1}})  # a box in sphere mode
    assert_problem(http.post("/v1/maps/demo/plan", json=bad), 422, "invalid-input")


def test_rest_flags_a_camera_inside_the_mesh_and_refuses_positions_inside_it(http):
    T = look_at_T_cw([[0.2, 0.1, 0.3], [13.0, 0.0, 3.0]], [0.0, 0.0, 0.0])  # the first inside the bus
    body = http.post("/v1/maps/demo/quality", json={"poses": [{"T_cw": t.tolist()} for t in T]}).json()
    assert [r["inside_mesh"] for r in body["results"]] == [True, False] and body["n_inside_mesh"] == 1
    problem = assert_problem(
        http.post("/v1/maps/demo/best-view", json={"position": {"x": 0.1, "y": 0.2, "z": 0.3}, "n_directions": 10}),
        422, "invalid-input",
    )  # fmt: skip
    assert problem["field"] == "position"
    plan = {"mode": "box", "start": {"x": 0.0, "y": 0.0, "z": 0.0}, "goal": {"x": 9.0, "y": 0.0, "z": 0.0},
            "box": {"min": {"x": -10.0, "y": -10.0, "z": -10.0}, "max": {"x": 10.0, "y": 10.0, "z": 10.0}},
            "iterations": 5}  # fmt: skip
    assert assert_problem(http.post("/v1/maps/demo/plan", json=plan), 422, "invalid-input")["field"] == "start"
