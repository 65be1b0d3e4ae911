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
def replicas_parts(tmp_path_factory):
    """Two replicas, each a ZenohService over its own Engine and peer session, on one shared store; yields their
    (engine, listen endpoint, session zid) and keeps them up for the module."""
    import zenoh

    store = tmp_path_factory.mktemp("shared-store")  # one store, as a shared volume would be
    endpoints = [f"tcp/127.0.0.1:{free_port()}" for _ in range(2)]
    services = []
    for i, name in enumerate(("replica_a", "replica_b")):
        settings = Settings(store=store, demo=True, instance=name)
        session = zenoh.open(zenoh_peer_config(listen=[endpoints[i]], connect=endpoints[:i]))  # b connects to a
        service = ZenohService(Engine(settings), settings, session=session)
        service.start()
        services.append((service, session))
    yield [
        (service.engine, endpoint, str(session.info.zid())) for (service, session), endpoint in zip(services, endpoints)
    ]
    for service, session in services:
        service.close()
        session.close()


@pytest.fixture(scope="module")
def replicas(replicas_parts):
    """A client peer connected to both replicas, once it sees both liveliness tokens."""
    import zenoh

    client = zenoh.open(zenoh_peer_config(connect=[endpoint for _, endpoint, _ in replicas_parts]))
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        if len(list(client.liveliness().get("lidia/v1/alive/*", timeout=1.0))) == 2:
            break
        time.sleep(0.05)
    yield client
    client.close()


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


def test_a_map_saved_through_one_replica_is_served_by_the_other(replicas_parts):
    import zenoh

    from tests.sweep_world import sweep_bundle, sweep_map, sweep_poses

    (engine_a, _, _), (_, endpoint_b, zid_b) = replicas_parts
    only_b = zenoh.open(zenoh_peer_config(connect=[endpoint_b]))  # a peer that reaches replica b alone
    try:
        request = json.dumps({"poses": [{"T_cw": t.tolist()} for t in sweep_poses(3)],
                              "lights": [{"type": "sun", "direction": [0.4, -0.3, -1.0]}]}).encode()  # fmt: skip

        def ask_b() -> dict:
            deadline = time.monotonic() + 10
            while True:
                got = list(only_b.get("lidia/v1/maps/boxes/quality", payload=request, timeout=10.0))
                if len(got) == 1 or time.monotonic() > deadline:
                    break
                time.sleep(0.05)  # b's queryables not yet seen by the new peer
            assert len(got) == 1
            assert got[0].ok is not None, got[0].err.payload.to_bytes()
            assert str(got[0].replier_id.zid) == zid_b  # answered by b, which never saw the upload
            return json.loads(got[0].ok.payload.to_bytes())

        first = engine_a.store.save("boxes", sweep_bundle(sweep_map(300, seed=1)))
        assert ask_b()["map_checksum"] == first["map_checksum"]
        # Replaced through a: b's next request reads the new map (its cache key is the map directory's identity,
        # and a replace swaps whole directories, so b never reads half of one).
        second = engine_a.store.save("boxes", sweep_bundle(sweep_map(300, seed=2)), replace=True)
        assert second["map_checksum"] != first["map_checksum"]
        assert ask_b()["map_checksum"] == second["map_checksum"]
    finally:
        only_b.close()
