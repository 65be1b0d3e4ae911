"""No request can exhaust the server: every operation's cost is bounded before the work starts, long work stops
at its deadline or when its client goes away, heavy operations are limited, and what can be refused before a
body is read is refused then. A real uvicorn server on 127.0.0.1 and a real zenoh peer on loopback."""

from __future__ import annotations

import json
import re
import socket
import time

import httpx
import pytest

from lidia_service.binary import POSE_BATCH_ENCODING
from lidia_service.settings import Settings
from tests.helpers.http import assert_problem, metric_value
from tests.service.conftest import free_port, running, write_zenoh_config, zenoh_peer_config, zget

POSE = {"position": {"x": 14.0, "y": 0.0, "z": 4.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
#: A plan that takes many seconds on the demo map (about 2.5 ms an iteration here), within the work limit.
LONG_PLAN = {"mode": "sphere", "sphere": {"center": {"x": 0, "y": 0, "z": 0}, "radius": 13.0},
             "start": {"x": 13, "y": 0, "z": 3}, "goal": {"x": -13, "y": 0, "z": 3}, "iterations": 6000}  # fmt: skip
MAX_POSES = 50
MAX_BODY = 1 << 20


@pytest.fixture(scope="module")
def limited(tmp_path_factory):
    """A server with one slot for heavy operations, no queueing, a zenoh peer, and small body and pose limits."""
    tmp = tmp_path_factory.mktemp("limits")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = Settings(store=tmp / "store", demo=True, zenoh_config=write_zenoh_config(tmp / "z.json5", [endpoint]),
                        instance="lidia_limits", max_poses=MAX_POSES, max_body_bytes=MAX_BODY,
                        max_upload_bytes=4 << 20, max_concurrent=1, queue_wait_s=0.0, operation_timeout_s=60.0,
                        max_landmarks=1000, max_faces=100_000)  # fmt: skip
    with running(settings) as srv:
        srv.endpoint = endpoint
        yield srv


@pytest.fixture(scope="module")
def http(limited):
    with httpx.Client(base_url=limited.url, timeout=30) as client:
        yield client


@pytest.fixture(scope="module")
def zs(limited):
    import zenoh

    session = zenoh.open(zenoh_peer_config(connect=[limited.endpoint]))
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and not any(r.ok for r in session.get("lidia/v1/maps", timeout=1.0)):
        time.sleep(0.05)
    yield session
    session.close()


def raw_post(port: int, path: str, body: bytes, headers: dict | None = None, send_body: bool = True) -> socket.socket:
    """A POST over a plain socket (to hang up on purpose, or to send headers without their body)."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    head = {"Host": "127.0.0.1", "Content-Type": "application/json", "Content-Length": str(len(body)),
            **(headers or {})}  # fmt: skip
    sock.sendall((f"POST {path} HTTP/1.1\r\n" + "".join(f"{k}: {v}\r\n" for k, v in head.items()) + "\r\n").encode())
    if send_body:
        sock.sendall(body)
    return sock


def wait_for(predicate, seconds: float = 10.0) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return False


# ----------------------------------------------------------------------------------------------------------------
# best-view and plan: work bounded before it starts
# ----------------------------------------------------------------------------------------------------------------
def test_best_view_over_the_work_limit_is_413_at_once(http):
    start = time.perf_counter()
    r = http.post("/v1/maps/demo/best-view", json={"position": {"x": 14, "y": 0, "z": 4}, "n_directions": 200000,
                                                  "rolls_deg": [float(a) for a in range(0, 360, 10)]})  # fmt: skip
    body = assert_problem(r, 413, "too-large")
    assert "LIDIA_MAX_ORIENTATIONS" in body["detail"] and "7200000" in body["detail"]
    assert time.perf_counter() - start < 2.0


def test_best_view_work_limit_counts_landmarks(tmp_path):
    settings = Settings(store=tmp_path, demo=True, zenoh=False, instance="bv", max_view_work=3000 * 999)
    with running(settings) as srv, httpx.Client(base_url=srv.url) as client:
        ok = client.post("/v1/maps/demo/best-view", json={"position": {"x": 14, "y": 0, "z": 4}, "n_directions": 249})
        assert ok.status_code == 200, ok.text  # 249 × 4 rolls × 3000 landmarks is under 999 × 3000
        r = client.post("/v1/maps/demo/best-view", json={"position": {"x": 14, "y": 0, "z": 4}, "n_directions": 250})
        body = assert_problem(r, 413, "too-large")
        assert "LIDIA_MAX_VIEW_WORK" in body["detail"] and "3000 landmarks" in body["detail"]


def test_plan_over_the_work_limit_is_413(http):
    request = {**LONG_PLAN, "mode": "box", "box": {"min": {"x": -20, "y": -20, "z": 0}, "max": {"x": 20, "y": 20, "z": 9}},
               "orientation": "best_view", "iterations": 500}  # fmt: skip
    body = assert_problem(http.post("/v1/maps/demo/plan", json=request), 413, "too-large")
    assert "LIDIA_MAX_PLAN_WORK" in body["detail"] and "500 iterations" in body["detail"]


def test_plan_past_its_deadline_is_504_and_stops(tmp_path):
    settings = Settings(store=tmp_path, demo=True, zenoh=False, instance="dl", operation_timeout_s=0.3)
    with running(settings) as srv, httpx.Client(base_url=srv.url, timeout=30) as client:
        start = time.perf_counter()
        body = assert_problem(client.post("/v1/maps/demo/plan", json=LONG_PLAN), 504, "deadline-exceeded")
        assert time.perf_counter() - start < 3.0  # 6000 iterations would take many seconds
        assert "0.3 s" in body["detail"]
        r = client.post("/v1/maps/demo/best-view", json={"position": {"x": 14, "y": 0, "z": 4}, "n_directions": 60000})
        assert_problem(r, 504, "deadline-exceeded")
        assert metric_value(client, "lidia_requests_total", operation="plan", outcome="deadline") == 1


def test_plan_stops_when_its_client_goes_away(http, limited):
    before = metric_value(http, "lidia_requests_total", operation="plan", outcome="cancelled")
    sock = raw_post(limited.port, "/v1/maps/demo/plan", json.dumps(LONG_PLAN).encode())
    time.sleep(0.5)  # the plan is running
    sock.close()
    start = time.perf_counter()
    assert wait_for(lambda: metric_value(http, "lidia_requests_total", operation="plan", outcome="cancelled") > before)
    assert time.perf_counter() - start < 5.0  # long before the 6000 iterations could end
    assert http.post("/v1/maps/demo/quality", json={"poses": [POSE]}).status_code == 200  # the slot is free again


def test_heavy_operations_over_the_slots_get_503_with_retry_after(http, limited, zs):
    sock = raw_post(limited.port, "/v1/maps/demo/plan", json.dumps(LONG_PLAN).encode())
    try:
        assert wait_for(lambda: limited.engine._slots._value == 0, 5.0)  # the plan holds the only slot
        r = http.post("/v1/maps/demo/quality", json={"poses": [POSE]})
        body = assert_problem(r, 503, "busy")
        assert int(r.headers["retry-after"]) >= 1 and body["retry_after"] >= 1
        ok, payload, _, _ = zget(
            zs, "lidia/v1/maps/demo/best-view", json.dumps({"position": POSE["position"]}).encode()
        )
        assert not ok and json.loads(payload)["type"] == "urn:lidia:problem:busy"
        assert http.get("/v1/maps/demo").status_code == 200  # reads are not heavy
    finally:
        sock.close()
    assert wait_for(lambda: http.post("/v1/maps/demo/quality", json={"poses": [POSE]}).status_code == 200)


# ----------------------------------------------------------------------------------------------------------------
# sizes and counts before parsing
# ----------------------------------------------------------------------------------------------------------------
def test_a_batch_over_max_poses_is_413_before_any_pose_is_validated(http):
    # Invalid poses: were they validated first, the answer would be a 422.
    r = http.post("/v1/maps/demo/quality", json={"poses": [{"bogus": 1}] * (MAX_POSES + 1)})
    body = assert_problem(r, 413, "too-large")
    assert f"the limit is {MAX_POSES}" in body["detail"]
    assert_problem(http.post("/v1/maps/demo/quality", json={"poses": [{"bogus": 1}] * MAX_POSES}), 422, "invalid-input")


def test_zenoh_payload_over_the_body_limit_and_batch_over_max_poses_reply_413(zs):
    ok, payload, _, _ = zget(zs, "lidia/v1/maps/demo/quality", b" " * (MAX_BODY + 1))
    assert not ok and json.loads(payload)["status"] == 413 and str(MAX_BODY) in json.loads(payload)["detail"]
    ok, payload, _, _ = zget(
        zs, "lidia/v1/maps/demo/quality", json.dumps({"poses": [{"x": 1}] * (MAX_POSES + 1)}).encode()
    )
    assert not ok and json.loads(payload)["type"] == "urn:lidia:problem:too-large"


def test_text_plain_on_a_json_route_is_415(http):
    r = http.post(
        "/v1/maps/demo/quality", content=json.dumps({"poses": [POSE]}), headers={"content-type": "text/plain"}
    )
    body = assert_problem(r, 415, "unsupported-media-type")
    assert "text/plain" in body["detail"]
    assert_problem(
        http.post("/v1/maps/demo/quality", content=json.dumps({"poses": [POSE]})), 415, "unsupported-media-type"
    )
    assert http.post("/v1/maps/demo/quality", json={"poses": [POSE]}).status_code == 200


def test_integral_floats_are_integers(http):
    r = http.post("/v1/maps/demo/best-view", json={"position": POSE["position"], "n_directions": 64.0})
    assert r.status_code == 200 and r.json()["n_directions"] == 64
    assert_problem(http.post("/v1/maps/demo/best-view", json={"position": POSE["position"], "n_directions": 64.5}),
                   422, "invalid-input")  # fmt: skip


# ----------------------------------------------------------------------------------------------------------------
# deeply nested JSON: 422, never a RecursionError
# ----------------------------------------------------------------------------------------------------------------
DEEP = "[" * 100_000 + "]" * 100_000


def test_deeply_nested_json_is_422_everywhere(http, zs, limited):
    r = http.post(
        "/v1/maps/demo/quality", content='{"poses": ' + DEEP + "}", headers={"content-type": "application/json"}
    )
    assert_problem(r, 422, "invalid-input")
    files = {"landmarks": ("p.csv", b"0,0,0\n1,0,0\n")}
    body = assert_problem(
        http.post("/v1/maps", data={"name": "deep", "camera": DEEP}, files=files), 422, "invalid-input"
    )
    assert "nested too deeply" in body["detail"] and body["field"] == "camera"
    ok, payload, _, _ = zget(zs, "lidia/v1/maps/demo/best-view", DEEP.encode())
    assert not ok and json.loads(payload)["status"] == 422 and "nested too deeply" in json.loads(payload)["detail"]
    header = DEEP.encode()
    framed = b"LPB1" + len(header).to_bytes(4, "little") + header
    ok, payload, _, _ = zget(zs, "lidia/v1/maps/demo/quality", framed, POSE_BATCH_ENCODING)
    assert not ok and json.loads(payload)["status"] == 422
    assert http.get("/healthz").status_code == 200  # and the connection after them is fine


# ----------------------------------------------------------------------------------------------------------------
# the bearer token: checked before the body
# ----------------------------------------------------------------------------------------------------------------
def test_the_token_is_checked_before_the_body_is_read(tmp_path):
    settings = Settings(store=tmp_path, demo=True, zenoh=False, instance="tok", api_token="s3cret-t0ken",
                        max_upload_bytes=1 << 30)  # fmt: skip
    with running(settings) as srv:
        # Headers announcing 500 MB, and no body at all: the 401 comes without waiting for it.
        sock = raw_post(srv.port, "/v1/maps", b"x" * 0, {"Content-Length": str(500 << 20),
                                                         "Content-Type": "multipart/form-data; boundary=b"}, False)  # fmt: skip
        try:
            start = time.perf_counter()
            reply = sock.recv(65536).decode("latin-1")
            assert time.perf_counter() - start < 2.0
        finally:
            sock.close()
        assert reply.startswith("HTTP/1.1 401") and "application/problem+json" in reply
        assert re.search(r"(?im)^www-authenticate: Bearer", reply)
        with httpx.Client(base_url=srv.url) as client:
            assert_problem(client.delete("/v1/maps/x", headers={"Authorization": "Bearer wrong"}), 401, "unauthorized")
            r = client.delete("/v1/maps/x", headers={"Authorization": "Bearer s3cret-t0ken"})
            assert_problem(r, 404, "map-not-found")  # past the token


@pytest.mark.parametrize("token", ["", "   ", "\t", "pässwort", "two words", " padded"])
def test_unusable_tokens_are_configuration_errors(token, tmp_path):
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="api_token"):
        Settings(store=tmp_path, api_token=token, instance="t")


# ----------------------------------------------------------------------------------------------------------------
# uploads: limits from headers, coordinates, the client's names only
# ----------------------------------------------------------------------------------------------------------------
CAMERA = json.dumps({"fx": 500, "fy": 500, "cx": 320, "cy": 240, "width": 640, "height": 480})


def _npy(array) -> bytes:
    import io

    import numpy as np

    buf = io.BytesIO()
    np.save(buf, np.asarray(array))
    return buf.getvalue()


def test_upload_errors_and_manifests_name_the_clients_file_never_a_server_path(http, limited):
    from tests.helpers.ingest import lying_npy

    path = lying_npy(limited.settings.store.parent / "lie.npy")
    r = http.post(
        "/v1/maps", data={"name": "lie", "camera": CAMERA}, files={"landmarks": ("my points.npy", path.read_bytes())}
    )
    body = assert_problem(r, 422, "invalid-input")
    assert "my points.npy" in body["field"] and "claims shape" in body["detail"]
    assert str(limited.settings.store) not in r.text and ".uploads" not in r.text and "/tmp" not in r.text
    import numpy as np

    points = np.random.default_rng(2).normal(size=(30, 3)) * 5
    r = http.post(
        "/v1/maps", data={"name": "named", "camera": CAMERA}, files={"landmarks": ("dir/../field.npy", _npy(points))}
    )
    assert r.status_code == 201, r.text
    assert r.json()["sources"]["landmarks"]["path"] == "field.npy"
    assert str(limited.settings.store) not in http.get("/v1/maps/named").text
    assert not any((limited.settings.store / ".uploads").iterdir())  # the upload's folder is gone


def test_upload_over_the_landmark_limit_is_413_and_far_coordinates_422(http):
    import numpy as np

    many = np.random.default_rng(3).normal(size=(1001, 3))
    body = assert_problem(http.post("/v1/maps", data={"name": "many", "camera": CAMERA},
                                    files={"landmarks": ("many.npy", _npy(many))}), 413, "too-large")  # fmt: skip
    assert "1001 landmarks, over the limit of 1000" in body["detail"] and body["detail"].startswith("many.npy")
    far = many[:20].copy()
    far[3, 1] = 1e300
    body = assert_problem(http.post("/v1/maps", data={"name": "far", "camera": CAMERA},
                                    files={"landmarks": ("far.npy", _npy(far))}), 422, "invalid-input")  # fmt: skip
    assert "beyond ±1e+09 m" in body["detail"]
    assert_problem(http.get("/v1/maps/far"), 404, "map-not-found")
    complex_points = np.ones((5, 3), dtype=np.complex128)
    assert_problem(http.post("/v1/maps", data={"name": "cplx", "camera": CAMERA},
                             files={"landmarks": ("c.npy", _npy(complex_points))}), 422, "invalid-input")  # fmt: skip


def test_scoring_in_chunks_of_poses_equals_the_core_and_its_work_is_bounded(http, limited, monkeypatch):
    import numpy as np

    import lidia_service.engine as engine_module
    from lidia_core import score
    from lidia_core.demo import demo_scene
    from tests.helpers.http import ring_request

    request, T = ring_request(40)
    monkeypatch.setattr(engine_module, "SCORE_CHUNK_PAIRS", 3000 * 7)  # 7 poses a chunk on the demo map
    body = http.post("/v1/maps/demo/quality", json=request).json()
    demo = demo_scene()
    from lidia_core import Sun
    from lidia_core.demo import demo_map

    expected = score(demo.landmarks, demo.scene, demo.camera, T, [Sun(request["lights"][0]["direction"])],
                     normals=demo_map().normals)  # the service scores with the map's normals  # fmt: skip
    np.testing.assert_allclose([r["lidia"] for r in body["results"]], expected.lidia, rtol=1e-12)
    assert [r["n_fov"] for r in body["results"]] == expected.n_fov.tolist()
    monkeypatch.setattr(limited.engine.settings, "max_score_work", 3000 * 39)
    detail = assert_problem(http.post("/v1/maps/demo/quality", json=request), 413, "too-large")["detail"]
    assert "LIDIA_MAX_SCORE_WORK" in detail and "40 poses × 3000 landmarks" in detail


def test_an_over_long_batch_is_413_while_its_body_streams_in(http, zs):
    body = json.dumps({"poses": [{"T_cw": 0}] * 60_000}).encode()  # 780 KB, under the body limit
    assert len(body) < MAX_BODY
    start = time.perf_counter()
    detail = assert_problem(http.post("/v1/maps/demo/quality", content=body,
                                      headers={"content-type": "application/json"}), 413, "too-large")["detail"]  # fmt: skip
    assert detail.startswith("at least") and f"the limit is {MAX_POSES}" in detail
    assert time.perf_counter() - start < 2.0
    ok, payload, _, _ = zget(zs, "lidia/v1/maps/demo/quality", body)
    assert not ok and json.loads(payload)["detail"].startswith("at least")


def test_the_pose_key_counter_counts_each_pose_once_however_the_body_is_split():
    import random

    from lidia_service.schemas import PoseKeyCounter

    poses = [{"q_cw": [1, 0, 0, 0], "t_cw": [0, 0, 0]}, {"T_cw": [[1, 0, 0, 0]] * 4},
             {"position": {"x": 1, "y": 2, "z": 3}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}]  # fmt: skip
    lights = [{"type": "spot", "position": [0, 0, 0], "direction": [0, 0, 1], "half_angle_deg": 20}]
    body = json.dumps({"poses": poses * 40, "lights": lights}).encode()
    rng = random.Random(0)
    for _ in range(100):
        counter, i = PoseKeyCounter(), 0
        while i < len(body):
            k = rng.randint(1, 20)
            counter.feed(body[i : i + k])
            i += k
        assert counter.count == 120


def test_an_ingest_past_its_deadline_is_504_and_stores_nothing(tmp_path):
    from tests.helpers.http import upload_files

    settings = Settings(store=tmp_path / "store", zenoh=False, instance="ing", ingest_timeout_s=1e-6)
    demo, files = upload_files(tmp_path)
    with running(settings) as srv, httpx.Client(base_url=srv.url, timeout=30) as client:
        r = client.post("/v1/maps", data={"name": "late", "camera": json.dumps(demo.camera.to_dict())}, files=files)
        assert_problem(r, 504, "deadline-exceeded")
        assert_problem(client.get("/v1/maps/late"), 404, "map-not-found")
    assert not any((tmp_path / "store" / ".uploads").iterdir())


def test_a_running_service_recovers_a_map_another_replica_left_between_renames(tmp_path):
    from lidia_core.store import MapStore
    from lidia_service.engine import Engine
    from tests.helpers.store import bundle, killed_replace

    MapStore(tmp_path).save("seed", bundle(seed=2))
    engine = Engine(Settings(store=tmp_path, zenoh=False, instance="replica"))  # started before the crash
    killed_replace(tmp_path)  # another process on the same store dies mid-replace
    assert engine.get_map("craft").checksum == bundle(seed=1).landmarks.checksum
