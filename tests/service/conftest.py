"""Real parts for the service tests: a uvicorn server on 127.0.0.1 in a thread, zenoh peers on loopback."""

from __future__ import annotations

import json
import socket
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest
import uvicorn

from lidia_service.app import create_app
from lidia_service.settings import Settings


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def zenoh_peer_config(listen: list[str] | None = None, connect: list[str] | None = None):
    """A loopback peer: multicast and gossip scouting off, explicit endpoints."""
    import zenoh

    config = zenoh.Config()
    config.insert_json5("mode", json.dumps("peer"))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(connect))
    return config


def write_zenoh_config(path: Path, listen: list[str]) -> Path:
    path.write_text(json.dumps({"mode": "peer", "listen": {"endpoints": listen},
                                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}))  # fmt: skip
    return path


class Server:
    """A real uvicorn server in a background thread; stops by itself at the end of the test."""

    def __init__(self, settings: Settings):
        self.settings = settings
        self.port = free_port()
        self.app = create_app(settings)
        config = uvicorn.Config(self.app, host="127.0.0.1", port=self.port, log_level="warning", lifespan="on")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> Server:
        self.thread.start()
        deadline = time.monotonic() + 30
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("the test server did not start")
            time.sleep(0.02)
        return self

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=30)

    @property
    def engine(self):
        return self.app.state.engine


@contextmanager
def running(settings: Settings):
    server = Server(settings).start()
    try:
        yield server
    finally:
        server.stop()


# The server, its client and the zenoh session are shared by the tests of one module (starting them takes most of
# a second); _fresh_store leaves the shared store as each test found it: the demo map only.
@pytest.fixture(scope="module")
def service_settings(tmp_path_factory):
    """Settings of a server with the demo map, a fresh store and a zenoh peer listening on loopback."""
    root = tmp_path_factory.mktemp("service")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = write_zenoh_config(root / "zenoh.json5", [endpoint])
    settings = Settings(store=root / "store", demo=True, zenoh_config=config, instance="lidia_test",
                        max_poses=5000, max_body_bytes=8 << 20, max_upload_bytes=16 << 20)  # fmt: skip
    settings._endpoint = endpoint  # type: ignore[attr-defined]
    return settings


@pytest.fixture(scope="module")
def server(service_settings):
    with running(service_settings) as srv:
        yield srv


@pytest.fixture(autouse=True)
def _fresh_store(request):
    """After each test that used the shared store, remove the maps it created (through the server when it runs)."""
    yield
    if "service_settings" not in request.fixturenames:
        return
    from lidia_core.store import MapStore

    store = MapStore(request.getfixturevalue("service_settings").store)
    delete = request.getfixturevalue("server").engine.delete_map if "server" in request.fixturenames else store.delete
    for entry in store.list():
        delete(entry.name)


@pytest.fixture(scope="module")
def http(server):
    with httpx.Client(base_url=server.url, timeout=60) as client:
        yield client


@pytest.fixture(scope="module")
def zsession(service_settings, server):
    import zenoh

    session = zenoh.open(zenoh_peer_config(connect=[service_settings._endpoint]))
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:  # wait until the service's queryables are reachable
        if any(r.ok for r in session.get("lidia/v1/maps", timeout=1.0)):
            break
        time.sleep(0.05)
    yield session
    session.close()


def zget(session, key: str, payload: bytes | None = None, encoding: str | None = None, timeout: float = 30.0):
    """One zenoh query; returns (ok: bool, payload bytes, encoding str, seconds)."""
    import zenoh

    kwargs = {"timeout": timeout}
    if payload is not None:
        kwargs["payload"] = payload
    if encoding is not None:
        kwargs["encoding"] = zenoh.Encoding(encoding)
    start = time.perf_counter()
    replies = list(session.get(key, **kwargs))
    elapsed = time.perf_counter() - start
    assert len(replies) == 1, f"expected one reply, got {len(replies)}"
    r = replies[0]
    sample = r.ok if r.ok is not None else r.err
    return r.ok is not None, sample.payload.to_bytes(), str(sample.encoding), elapsed
