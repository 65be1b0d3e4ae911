"""Two service replicas on one zenoh network (real peer sessions on loopback): their queryables are complete, so
a query with the default target is answered once, by one replica; each names itself in a liveliness token."""

from __future__ import annotations

import json
import time

import pytest

from lidia_service.engine import Engine
from lidia_service.settings import Settings
from lidia_service.zenoh_api import ZenohService
from tests.service.conftest import free_port, zenoh_peer_config


@pytest.fixture(scope="module")
def replicas(tmp_path_factory):
    import zenoh

    store = tmp_path_factory.mktemp("shared-store")  # one store, as a shared volume would be
    endpoints = [f"tcp/127.0.0.1:{free_port()}" for _ in range(2)]
    services = []
    for i, name in enumerate(("replica_a", "replica_b")):
        settings = Settings(store=store, demo=True, instance=name)
        connect = endpoints[:i]  # b connects to a; the client to both
        session = zenoh.open(zenoh_peer_config(listen=[endpoints[i]], connect=connect))
        service = ZenohService(Engine(settings), settings, session=session)
        service.start()
        services.append((service, session))
    client = zenoh.open(zenoh_peer_config(connect=endpoints))
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:  # until both replicas' tokens are seen
        if len(list(client.liveliness().get("lidia/v1/alive/*", timeout=1.0))) == 2:
            break
        time.sleep(0.05)
    yield client
    client.close()
    for service, session in services:
        service.close()
        session.close()


def replies(client, target=None) -> list:
    import zenoh

    kwargs = {"timeout": 10.0, "consolidation": zenoh.ConsolidationMode.NONE}  # see every reply, duplicates too
    if target is not None:
        kwargs["target"] = target
    return list(client.get("lidia/v1/maps", **kwargs))


def test_replicas_each_name_themselves_in_a_liveliness_token(replicas):
    keys = sorted(str(r.ok.key_expr) for r in replicas.liveliness().get("lidia/v1/alive/*", timeout=5.0))
    assert keys == ["lidia/v1/alive/replica_a", "lidia/v1/alive/replica_b"]


def test_default_target_gets_one_answer_from_one_replica(replicas):
    import zenoh

    for _ in range(20):
        got = replies(replicas)
        assert len(got) == 1 and got[0].ok is not None
        assert [m["name"] for m in json.loads(got[0].ok.payload.to_bytes())] == ["demo"]
    # Asking every replica is possible, and then each answers: the routing above is zenoh's choice, not a lack of
    # replicas.
    assert len(replies(replicas, zenoh.QueryTarget.ALL)) == 2
