"""zenoh queryables over real loopback peers: same numbers as REST and the core, problem replies, liveliness."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from lidia_core import Sun, score
from lidia_core.demo import demo_map
from lidia_service.binary import (
    POSE_BATCH_ENCODING,
    QUALITY_BATCH_ENCODING,
    decode_quality_batch,
    encode_pose_batch,
)
from lidia_service.schemas import T_cw_to_wire
from tests.helpers.http import SUN, ring_request
from tests.service.conftest import zget

KEY = "lidia/v1/maps/demo/quality"


def test_zenoh_quality_json_binary_rest_and_core_agree(http, zsession):
    request, T = ring_request(8)
    rest = http.post("/v1/maps/demo/quality", json=request).json()
    ok, payload, encoding, _ = zget(zsession, KEY, json.dumps(request).encode(), "application/json")
    assert ok and encoding == "application/json"
    assert json.loads(payload) == rest
    # The binary form, in each of its three layouts.
    wires = [T_cw_to_wire(t) for t in T]
    layouts = {
        "T_cw": T.reshape(len(T), 16),
        "q_cw_t_cw": np.array([w["q_cw"] + w["t_cw"] for w in wires]),
        "ros": np.array(
            [[*w["pose"]["position"].values(), *(w["pose"]["orientation"][k] for k in "xyzw")] for w in wires]
        ),
    }
    demo = demo_map()  # the service scores with the map's normals: the side-aware lighting rule
    core = score(demo.landmarks, demo.scene, demo.camera, T, [Sun(SUN["direction"])], normals=demo.normals)
    for layout, values in layouts.items():
        ok, payload, encoding, _ = zget(
            zsession, KEY, encode_pose_batch(layout, values, lights=[SUN]), POSE_BATCH_ENCODING
        )
        assert ok and encoding == QUALITY_BATCH_ENCODING, payload
        header, table = decode_quality_batch(payload)
        assert header["map_checksum"] == rest["map_checksum"] and header["columns"][0] == "lidia"
        np.testing.assert_allclose(table[:, 0], core.lidia, rtol=1e-9)
        np.testing.assert_allclose(table[:, 1], core.fif, rtol=1e-9)
        np.testing.assert_array_equal(table[:, 2:5].astype(int), np.stack([core.n_fov, core.n_geo, core.n_lidia], 1))
        # the demo has normals; the last column flags cameras inside a closed part of the mesh
        assert header["columns"] == ["lidia", "fif", "n_fov", "n_geo", "n_lidia", "graded", "inside_mesh"]
        assert header["lighting_applied"] == "side" and not table[:, 6].any()
        np.testing.assert_allclose(table[:, 5], [r["graded"] for r in rest["results"]], rtol=1e-9)
    np.testing.assert_allclose([r["lidia"] for r in rest["results"]], core.lidia, rtol=1e-12)


def test_zenoh_binary_is_much_smaller_than_json():
    request, T = ring_request(1000)
    json_bytes = len(json.dumps(request).encode())
    binary_bytes = len(encode_pose_batch("T_cw", T.reshape(-1, 16), lights=[SUN]))
    assert binary_bytes < json_bytes / 2


def test_zenoh_best_view_and_list_match_rest(http, zsession):
    body = {"position": {"x": 12.0, "y": 2.0, "z": 1.0}, "lights": [SUN], "n_directions": 150}
    ok, payload, _, _ = zget(zsession, "lidia/v1/maps/demo/best-view", json.dumps(body).encode())
    assert ok and json.loads(payload) == http.post("/v1/maps/demo/best-view", json=body).json()
    ok, payload, _, _ = zget(zsession, "lidia/v1/maps")
    assert ok and json.loads(payload) == http.get("/v1/maps").json()


@pytest.mark.parametrize(
    ("key", "payload", "encoding", "status", "code"),
    [
        ("lidia/v1/maps/nope/quality", json.dumps({"poses": []}).encode(), None, 404, "map-not-found"),
        (KEY, b"{not json", None, 422, "invalid-input"),
        (KEY, json.dumps({"poses": [{"T_cw": [[1, 0, 0, 0]] * 3}]}).encode(), None, 422, "invalid-input"),
        (KEY, b"LPB1\xff\xff\xff\xff", POSE_BATCH_ENCODING, 422, "invalid-input"),
        (KEY, encode_pose_batch("T_cw", np.zeros((2, 16))), POSE_BATCH_ENCODING, 422, "invalid-input"),
        (KEY, encode_pose_batch("q_cw_t_cw", np.zeros((6000, 7))), POSE_BATCH_ENCODING, 413, "too-large"),
        (KEY, b"\x00" * 16, "application/octet-stream;lidia.PoseBatch.f32le.v9", 422, "invalid-input"),
        ("lidia/v1/maps/Not_A..slug/quality", b"{}", None, 422, "invalid-input"),
    ],
)
def test_zenoh_bad_queries_reply_err_with_a_problem_at_once(zsession, key, payload, encoding, status, code):
    ok, body, enc, seconds = zget(zsession, key, payload, encoding, timeout=20.0)
    assert not ok and enc == "application/problem+json"
    problem = json.loads(body)
    assert problem["status"] == status and problem["type"] == f"urn:lidia:problem:{code}"
    assert seconds < 5.0  # answered, not timed out
    ok, _, _, _ = zget(zsession, KEY, json.dumps(ring_request(1)[0]).encode())
    assert ok  # still serving


def test_zenoh_liveliness_token_is_discoverable(zsession, service_settings):
    keys = [str(r.ok.key_expr) for r in zsession.liveliness().get("lidia/v1/alive/**", timeout=5.0) if r.ok]
    assert keys == [f"lidia/v1/alive/{service_settings.instance}"]


def test_concurrent_queries_get_serial_answers_while_an_upload_runs(http, zsession, tmp_path):
    from tests.helpers.http import upload_files

    requests = [ring_request(n)[0] for n in (1, 3, 7, 12)]
    serial = [http.post("/v1/maps/demo/quality", json=r).json() for r in requests]
    demo, files = upload_files(tmp_path)
    results, errors = {}, []

    def rest_worker(i):
        try:
            for k in range(3):
                j = (i + k) % len(requests)
                results[("rest", i, k)] = (j, http.post("/v1/maps/demo/quality", json=requests[j]).json())
        except Exception as exc:
            errors.append(exc)

    def zenoh_worker(i):
        try:
            for k in range(3):
                j = (i + k) % len(requests)
                ok, payload, _, _ = zget(zsession, KEY, json.dumps(requests[j]).encode())
                assert ok
                results[("zenoh", i, k)] = (j, json.loads(payload))
        except Exception as exc:
            errors.append(exc)

    def upload():
        try:
            r = http.post("/v1/maps", data={"name": "craft", "camera": json.dumps(demo.camera.to_dict())}, files=files)
            assert r.status_code == 201, r.text
        except Exception as exc:
            errors.append(exc)

    threads = [threading.Thread(target=f, args=(i,)) for i in range(4) for f in (rest_worker, zenoh_worker)]
    threads.append(threading.Thread(target=upload))
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert errors == []
    assert len(results) == 24
    for j, body in results.values():
        assert body == serial[j]
    assert [m["name"] for m in http.get("/v1/maps").json()] == ["demo", "craft"]
    assert http.post("/v1/maps/craft/quality", json=requests[0]).status_code == 200


def test_zenoh_binary_header_carries_lighting_and_perturbation(zsession):
    _, T = ring_request(3)
    demo = demo_map()
    for options in ({"lighting": "paper", "perturbation": "world"}, {}):
        payload = encode_pose_batch("T_cw", T.reshape(len(T), 16), lights=[SUN], **options)
        ok, reply, _, _ = zget(zsession, KEY, payload, POSE_BATCH_ENCODING)
        assert ok, reply
        header, table = decode_quality_batch(reply)
        core = score(demo.landmarks, demo.scene, demo.camera, T, [Sun(SUN["direction"])], normals=demo.normals,
                     **options)  # fmt: skip
        assert header["options"]["lighting"] == options.get("lighting", "side") == header["lighting_applied"]
        assert header["options"]["perturbation"] == options.get("perturbation", "camera")
        np.testing.assert_allclose(table[:, 0], core.lidia, rtol=1e-9)
        np.testing.assert_allclose(table[:, 1], core.fif, rtol=1e-9)
