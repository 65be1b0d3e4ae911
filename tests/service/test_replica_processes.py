"""Two ``lidia serve`` processes behind zenoh (real processes on loopback: peer mode, multicast and gossip scouting
off, explicit endpoints) sharing one map store: a map uploaded over REST to one is answered over zenoh by the
other; a client's queries are each answered once, equal to one replica's answer, and none is lost when a replica
is killed by its pid mid-run (the client retries as the README shows)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest

from tests.service.conftest import free_port, zenoh_peer_config
from tests.sweep_world import sweep_map, sweep_poses

KEY = "lidia/v1/maps/boxes/quality"


pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="the replicas are tied to the test process by prctl")

#: Runs the rest of argv with PR_SET_PDEATHSIG set (kept across exec, same pid): the replica gets SIGTERM when
#: the test process goes away, so it stops by itself even if the test is killed.
_TIED = ("import ctypes, os, signal, sys; ctypes.CDLL('libc.so.6').prctl(1, signal.SIGTERM); "
         "os.execv(sys.executable, [sys.executable, *sys.argv[1:]])")  # fmt: skip


@pytest.fixture(scope="module")
def replicas(tmp_path_factory):
    root = tmp_path_factory.mktemp("replicas")
    store = root / "store"
    zenoh_ports = [free_port(), free_port()]
    endpoints = [f"tcp/127.0.0.1:{p}" for p in zenoh_ports]
    procs, urls = [], []
    try:
        for i, name in enumerate(("replica_a", "replica_b")):
            config = {"mode": "peer", "listen": {"endpoints": [endpoints[i]]}, "connect": {"endpoints": endpoints[:i]},
                      "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}  # fmt: skip
            (root / f"{name}.json5").write_text(json.dumps(config))
            port = free_port()
            env = {**os.environ, "LIDIA_INSTANCE": name, "LIDIA_ZENOH_WORKERS": "2"}
            cmd = [sys.executable, "-c", _TIED, "-m", "lidia_cli.main", "serve", "--port", str(port), "--store",
                   str(store), "--zenoh-config", str(root / f"{name}.json5")]  # fmt: skip
            log = open(root / f"{name}.log", "w")  # noqa: SIM115 - closed with the process
            procs.append(subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT))
            urls.append(f"http://127.0.0.1:{port}")
        deadline = time.monotonic() + 90
        for url, proc in zip(urls, procs):
            while True:
                assert proc.poll() is None, (root / "replica_a.log").read_text()[-2000:]
                try:
                    if httpx.get(f"{url}/readyz", timeout=1.0).status_code == 200:
                        break
                except httpx.HTTPError:
                    pass
                assert time.monotonic() < deadline, "a replica did not become ready"
                time.sleep(0.1)
        yield {"procs": procs, "urls": urls, "endpoints": endpoints, "root": root}
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.terminate()
        for proc in procs:
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()


@pytest.fixture(scope="module")
def uploaded(replicas):
    """The boxes map uploaded over REST to replica a; returns its manifest."""
    world = sweep_map(400)
    root = replicas["root"]
    np.save(root / "points.npy", world.landmarks.points)
    import trimesh

    trimesh.Trimesh(world.scene.vertices, world.scene.faces, process=False).export(root / "boxes.ply")
    camera = {"fx": 300.0, "fy": 300.0, "cx": 160.0, "cy": 120.0, "width": 320, "height": 240}
    with open(root / "points.npy", "rb") as points, open(root / "boxes.ply", "rb") as mesh:
        r = httpx.post(f"{replicas['urls'][0]}/v1/maps", data={"name": "boxes", "camera": json.dumps(camera)},
                       files={"landmarks": ("points.npy", points), "mesh": ("boxes.ply", mesh)}, timeout=60)  # fmt: skip
    assert r.status_code == 201, r.text
    return r.json()


def zenoh_requests(url: str) -> int:
    """Quality queries a replica answered over zenoh, from its /metrics."""
    text = httpx.get(f"{url}/metrics", timeout=10).text
    pattern = r'lidia_requests_total\{operation="quality",outcome="ok",transport="zenoh"\} ([0-9.e+]+)'
    return sum(int(float(v)) for v in re.findall(pattern, text))


def ask(session, payload: bytes, attempts: int = 5, timeout: float = 2.0) -> list:
    """The README's retrying query (the default target: one complete replica), asked again when no replica
    answered (a lost replica leaves only zenoh's own timeout error, which has no replier); returns the replicas'
    replies of the answered attempt (not consolidated, so a second answer would show)."""
    import zenoh

    for _ in range(attempts):
        replies = session.get(KEY, payload=payload, timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE)
        replies = [r for r in replies if r.replier_id is not None]
        if replies:
            return replies
    raise AssertionError("no replica answered")


REQUEST = json.dumps({"poses": [{"T_cw": t.tolist()} for t in sweep_poses(2)],
                      "lights": [{"type": "sun", "direction": [0.4, -0.3, -1.0]}]}).encode()  # fmt: skip


def test_map_uploaded_over_rest_to_one_replica_is_answered_over_zenoh_by_the_other(replicas, uploaded):
    import zenoh

    url_a, url_b = replicas["urls"]
    before_a, before_b = zenoh_requests(url_a), zenoh_requests(url_b)
    only_b = zenoh.open(zenoh_peer_config(connect=[replicas["endpoints"][1]]))
    try:
        replies = ask(only_b, REQUEST)
    finally:
        only_b.close()
    assert len(replies) == 1 and replies[0].ok is not None, replies[0].err.payload.to_bytes()
    assert json.loads(replies[0].ok.payload.to_bytes())["map_checksum"] == uploaded["map_checksum"]
    assert (zenoh_requests(url_a), zenoh_requests(url_b)) == (before_a, before_b + 1)


def test_queries_are_answered_once_and_none_is_lost_when_a_replica_is_killed(replicas, uploaded):
    import zenoh

    reference = httpx.post(f"{replicas['urls'][1]}/v1/maps/boxes/quality", content=REQUEST,
                           headers={"content-type": "application/json"}, timeout=30).json()  # fmt: skip
    client = zenoh.open(zenoh_peer_config(connect=replicas["endpoints"]))
    answered, victim = 0, None
    try:
        deadline = time.monotonic() + 10
        while len(list(client.liveliness().get("lidia/v1/alive/*", timeout=1.0))) < 2:
            assert time.monotonic() < deadline
        for i in range(1000):
            if i == 300:
                # Kill the replica that has been answering (zenoh routes the default target to one of them).
                counts = [zenoh_requests(url) for url in replicas["urls"]]
                victim = int(np.argmax(counts))
                survivor_url = replicas["urls"][1 - victim]
                survivor_before = counts[1 - victim]
                os.kill(replicas["procs"][victim].pid, signal.SIGKILL)
            replies = ask(client, REQUEST)
            assert len(replies) == 1 and replies[0].ok is not None  # one answer, from one replica
            assert json.loads(replies[0].ok.payload.to_bytes()) == reference
            answered += 1
    finally:
        client.close()
    assert answered == 1000 and victim is not None
    assert replicas["procs"][victim].wait(timeout=10) == -signal.SIGKILL
    assert zenoh_requests(survivor_url) - survivor_before >= 700  # the rest were all the survivor's
