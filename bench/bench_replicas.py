"""Benchmark of service replicas behind zenoh: requests/s with one and with two ``lidia serve`` processes on one
store, and how zenoh routes the queries; prints a markdown table.

Usage::

    python bench/bench_replicas.py                 # 10 s per case, 8 client threads
    python bench/bench_replicas.py --duration 5    # shorter

Each replica is a child process (``lidia serve --demo``) with a zenoh peer listening on loopback (multicast and
gossip scouting off; the second replica connects to the first), HTTP on 127.0.0.1 only; they are terminated at
the end. The client is one peer session connected to every replica; ``--clients`` threads each send one
quality request at a time (the demo map, ``--poses`` poses, one sun) for ``--duration`` seconds, with the
default query target (the queryables are complete: one replica answers) or ``ALL`` (every replica answers;
replies not consolidated). "answered by" is each replica's count of zenoh quality requests, from its /metrics.

On a 2-core machine the figure shows that routing works and what it costs, not a speed-up: two replicas share
the same two cores.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def peer_config(listen=None, connect=None):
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


def start_replicas(n: int, root: Path) -> tuple[list[subprocess.Popen], list[str], list[str]]:
    endpoints = [f"tcp/127.0.0.1:{free_port()}" for _ in range(n)]
    procs, urls = [], []
    for i in range(n):
        config = {"mode": "peer", "listen": {"endpoints": [endpoints[i]]}, "connect": {"endpoints": endpoints[:i]},
                  "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}  # fmt: skip
        path = root / f"replica{i}.json5"
        path.write_text(json.dumps(config))
        port = free_port()
        env = {**os.environ, "LIDIA_INSTANCE": f"replica_{i}"}
        cmd = [sys.executable, "-m", "lidia_cli.main", "serve", "--demo", "--port", str(port), "--store",
               str(root / "store"), "--zenoh-config", str(path)]  # fmt: skip
        log = open(root / f"replica{i}.log", "w")  # noqa: SIM115 - lives as long as the process
        procs.append(subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT))
        urls.append(f"http://127.0.0.1:{port}")
    deadline = time.monotonic() + 180
    for url, proc in zip(urls, procs):
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"a replica exited: see {root}")
            try:
                if httpx.get(f"{url}/readyz", timeout=1.0).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("a replica did not become ready")
            time.sleep(0.1)
    return procs, urls, endpoints


def answered(url: str) -> int:
    text = httpx.get(f"{url}/metrics", timeout=10).text
    pattern = r'lidia_requests_total\{operation="quality",outcome="ok",transport="zenoh"\} ([0-9.e+]+)'
    return sum(int(float(v)) for v in re.findall(pattern, text))


def run_case(session, payload: bytes, clients: int, duration: float, target) -> dict:
    import zenoh

    counts = {"queries": 0, "replies": 0, "errors": 0}
    lock = threading.Lock()
    stop = time.monotonic() + duration
    kwargs = {"payload": payload, "timeout": 30.0, "consolidation": zenoh.ConsolidationMode.NONE}
    if target is not None:
        kwargs["target"] = target

    def worker() -> None:
        for _ in range(1_000_000):  # bounded, and stopped by the deadline long before
            if time.monotonic() > stop:
                return
            replies = list(session.get("lidia/v1/maps/demo/quality", **kwargs))
            ok = sum(r.ok is not None for r in replies)
            with lock:
                counts["queries"] += 1
                counts["replies"] += ok
                counts["errors"] += ok == 0

    threads = [threading.Thread(target=worker) for _ in range(clients)]
    start = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    counts["seconds"] = time.perf_counter() - start
    return counts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--poses", type=int, default=100)
    opts = parser.parse_args()
    import zenoh

    from lidia_core.demo import demo_ring

    payload = json.dumps({"poses": [{"T_cw": t.tolist()} for t in demo_ring(opts.poses)],
                          "lights": [{"type": "sun", "direction": [-1.0, 0.0, 0.0]}]}).encode()  # fmt: skip
    rows = []
    for n, target_name in ((1, "default"), (2, "default"), (2, "ALL")):
        root = Path(tempfile.mkdtemp(prefix="lidia-replicas-"))
        procs, urls, endpoints = start_replicas(n, root)
        try:
            session = zenoh.open(peer_config(connect=endpoints))
            try:
                deadline = time.monotonic() + 10
                while len(list(session.liveliness().get("lidia/v1/alive/*", timeout=1.0))) < n:
                    if time.monotonic() > deadline:
                        raise RuntimeError("the replicas' liveliness tokens were not seen")
                target = None if target_name == "default" else zenoh.QueryTarget.ALL
                run_case(session, payload, 2, 1.0, target)  # warm-up: masks cached, connections up
                before = [answered(u) for u in urls]
                counts = run_case(session, payload, opts.clients, opts.duration, target)
                by = [answered(u) - b for u, b in zip(urls, before)]
            finally:
                session.close()
        finally:
            for proc in procs:
                proc.send_signal(signal.SIGTERM)
            for proc in procs:
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    proc.kill()
        rows.append((n, target_name, counts, by))

    print(f"Replicas on {os.cpu_count()} CPUs ({platform.machine()}), Python {platform.python_version()}; "
          f"{opts.clients} client threads, {opts.poses} poses per request, {opts.duration:g} s per case\n")  # fmt: skip
    print("| replicas | target | queries/s | poses/s | replies per query | errors | answered by |")
    print("|---:|---|---:|---:|---:|---:|---|")
    for n, target_name, c, by in rows:
        qps = c["queries"] / c["seconds"]
        print(f"| {n} | {target_name} | {qps:,.1f} | {qps * opts.poses:,.0f} | {c['replies'] / max(1, c['queries']):.2f}"
              f" | {c['errors']} | {' / '.join(map(str, by))} |")  # fmt: skip


if __name__ == "__main__":
    main()
