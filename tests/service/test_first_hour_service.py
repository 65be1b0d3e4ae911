"""The service says what the CLI says: no-light warnings, and the built-in map that cannot be removed."""

from __future__ import annotations

import json
import time

import httpx
import pytest

from lidia_service.settings import Settings
from tests.service.conftest import free_port, running, write_zenoh_config, zenoh_peer_config
from tests.service.test_rest_api import assert_problem

POSE = {"position": {"x": 14, "y": 0, "z": 4}, "orientation": {"x": -0.5, "y": -0.5, "z": 0.5, "w": 0.5}}
SUN = {"type": "sun", "direction": [-1, 0, 0]}


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("svc")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = Settings(store=tmp / "store", demo=True, zenoh_config=write_zenoh_config(tmp / "z.json5", [endpoint]),
                        instance="lidia_first_hour")  # fmt: skip
    with running(settings) as srv, httpx.Client(base_url=srv.url, timeout=60) as http:
        import zenoh

        with zenoh.open(zenoh_peer_config(connect=[endpoint])) as session:
            deadline = time.monotonic() + 10
            while not any(r.ok for r in session.get("lidia/v1/maps", timeout=1.0)) and time.monotonic() < deadline:
                time.sleep(0.05)
            yield http, session


def test_rest_quality_without_lights_warns_and_with_lights_does_not(service):
    http, _ = service
    dark = http.post("/v1/maps/demo/quality", json={"poses": [POSE]}).json()
    assert dark["warnings"] == ["no light: nothing is lit"] and dark["results"][0]["lidia"] == 0
    lit = http.post("/v1/maps/demo/quality", json={"poses": [POSE], "lights": [SUN]}).json()
    assert lit["warnings"] == [] and lit["results"][0]["lidia"] > 0


def test_rest_best_view_without_lights_warns(service):
    http, _ = service
    body = http.post("/v1/maps/demo/best-view", json={"position": {"x": 14, "y": 0, "z": 4}, "n_directions": 10})
    assert body.json()["warnings"] == ["no light: nothing is lit"]


def test_zenoh_quality_without_lights_warns_like_rest(service):
    _, session = service
    (reply,) = list(session.get("lidia/v1/maps/demo/quality", payload=json.dumps({"poses": [POSE]}).encode(),
                                timeout=30))  # fmt: skip
    assert json.loads(reply.ok.payload.to_bytes())["warnings"] == ["no light: nothing is lit"]


def test_rest_delete_demo_is_409_built_in(service):
    http, _ = service
    body = assert_problem(http.delete("/v1/maps/demo"), 409, "map-builtin")
    assert "built-in" in body["detail"] and "no map named" not in body["detail"]
    assert "demo" in [m["name"] for m in http.get("/v1/maps").json()]  # still there
    assert_problem(http.delete("/v1/maps/nothing-here"), 404, "map-not-found")
