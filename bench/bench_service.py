"""Load benchmark of the service: REST, zenoh JSON and zenoh binary quality requests; prints markdown tables.

This is not a test: it starts the service in a separate process, loads it with concurrent clients and prints
figures (requests/s, poses/s, latency percentiles, errors, peak memory) and the payload sizes of one request in
JSON and in the binary ``lidia.PoseBatch`` form.

Usage::

    python bench/bench_service.py            # 3 transports x batches of 1, 100, 1000 poses, 30 s each
    python bench/bench_service.py --quick    # 5 s per case, batches of 1 and 100
    python bench/bench_service.py --clients 8 --duration 10
    python bench/bench_service.py --targets  # the request-path targets beside a bare FastAPI app and the core

``--targets`` also starts a bare FastAPI app (the same ``QualityRequest`` body model, a fixed answer of the same
shape, no scoring) and times the core's ``score()`` on the same poses in this process, then compares: REST with
one pose against the bare app's requests/s (target at least 70 %), zenoh JSON with one pose (target 2,500
requests/s), and 100-pose requests against the core's own time (target within 1.3×). The cases alternate
(bare, REST, zenoh, ..., then bare and REST again) so that a change in the machine's load hits both sides.

The server is a child process (``python bench/bench_service.py --serve ...``): the demo map, a fresh store in a
temporary directory, a zenoh peer listening on ``tcp/127.0.0.1:<port>`` with multicast and gossip scouting
off, HTTP on 127.0.0.1 only. It is always terminated at the end.

Each case runs ``--clients`` worker threads for ``--duration`` seconds; each thread sends one request at a time
(closed loop) and stops by itself at the deadline or after a bounded number of requests. REST workers have one
keep-alive ``httpx.Client`` each; zenoh workers share one peer session. Request bodies are encoded once, before
timing, so the figures are those of the server (client and server still share the machine's cores).

Memory: the server's ``VmHWM`` (peak RSS since it started; it cannot be reset, so it is read after each case)
and ``VmRSS``, and the client's peak RSS (``getrusage``).
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import platform
import resource
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

MAP_ID = "demo"
SUN = {"type": "sun", "direction": [-1.0, 0.0, 0.0]}
QUALITY_KEY = f"lidia/v1/maps/{MAP_ID}/quality"
QUALITY_PATH = f"/v1/maps/{MAP_ID}/quality"
FULL_BATCHES = (1, 100, 1000)
QUICK_BATCHES = (1, 100)
TRANSPORTS = ("REST", "zenoh JSON", "zenoh binary")
#: Upper bound on requests per worker and case, so that every loop ends by itself even with a fast server.
MAX_REQUESTS_PER_WORKER = 1_000_000
REQUEST_TIMEOUT_S = 120.0
READY_TIMEOUT_S = 180.0
#: Other heavy processes on the machine (evaluations and benchmarks of other sessions) that distort timings.
HEAVY_PATTERNS = ("lidia eval", "bench_score")
HEAVY_WAIT_S = 20 * 60
REL_TOL = 1e-9
#: Columns compared between the transports: two scores (within REL_TOL) and three counts (exactly).
COLUMNS = ("lidia", "fif", "n_fov", "n_geo", "n_lidia")
#: A case during which other processes used more CPU than this (percent of one core) is run again, up to RETRIES.
MAX_OTHER_CPU_PCT = 20
RETRIES = 2


# ----------------------------------------------------------------------------------------------------------------
# The server (child process)
# ----------------------------------------------------------------------------------------------------------------
def write_zenoh_config(path: Path, endpoint: str) -> Path:
    path.write_text(
        json.dumps(
            {
                "mode": "peer",
                "listen": {"endpoints": [endpoint]},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            }
        )
    )
    return path


def serve(port: int, endpoint: str, store: Path, workers: int | None) -> None:
    import uvicorn

    from lidia_service.app import create_app
    from lidia_service.settings import Settings

    config = write_zenoh_config(store.parent / "zenoh-server.json5", endpoint)
    extra = {"zenoh_workers": workers} if workers else {}
    settings = Settings(store=store, demo=True, zenoh_config=config, max_poses=10_000, instance="bench", **extra)
    uvicorn.run(create_app(settings), host="127.0.0.1", port=port, log_level="warning")


def serve_bare(port: int) -> None:
    """A bare FastAPI app: the same body model and route, a fixed answer of the response's shape, no scoring."""
    import uvicorn
    from fastapi import FastAPI

    from lidia_service.schemas import QualityRequest

    app = FastAPI()
    head = {"map_id": MAP_ID, "map_checksum": "0" * 64, "occlusion_modelled": True,
            "options": {"metric": "trace", "perturbation": "world", "include_landmark_ids": False},
            "camera_frame": "optical"}  # fmt: skip
    row = {"lidia": 90.76344436548858, "fif": 94.80031179435771, "graded": 41.97434090402934, "n_fov": 3000,
           "n_geo": 1395, "n_lidia": 751, "landmark_ids": None}  # fmt: skip

    @app.get("/readyz")
    def readyz() -> dict:
        return {"status": "ready"}

    def score_poses(map_id: str, request) -> dict:
        return {**head, "results": [row] * len(request.poses)}

    score_poses.__annotations__["request"] = QualityRequest  # a real class: this module's annotations are strings
    app.post("/v1/maps/{map_id}/quality")(score_poses)

    uvicorn.run(app, host="127.0.0.1", port=port, log_level="warning")


#: Callables scoring the benchmark's n poses with the core directly, as the service calls it (``"core"`` cases).
CORE_CALLS: dict = {}


def prepare_core(n: int):
    """``score()`` of the benchmark's n poses on the demo map in this process, the map prepared and the sun's mask
    cached as in the service; returns a callable giving the number of results."""
    from lidia_core import Sun, score
    from lidia_core.demo import demo_map, demo_ring
    from lidia_core.lights import illumination_cache_key, illumination_mask
    from lidia_core.warmup import compile_kernels, prepare_map

    compile_kernels()
    stored = demo_map()
    prepare_map(stored.landmarks, stored.scene)
    masks: dict = {}

    def provide(light):
        key = illumination_cache_key(stored.landmarks, stored.scene, light)
        if key not in masks:
            masks[key] = illumination_mask(stored.landmarks, stored.scene, light)
        return masks[key]

    T_cw, lights = demo_ring(n), [Sun(tuple(SUN["direction"]))]

    def call() -> int:
        return len(score(stored.landmarks, stored.scene, stored.camera, T_cw, lights, light_masks=provide,
                         normals=stored.normals))  # fmt: skip

    call()
    return call


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def proc_status(pid: int) -> dict[str, int]:
    """``VmHWM`` and ``VmRSS`` of a process, in KiB."""
    out = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            key, _, value = line.partition(":")
            if key in ("VmHWM", "VmRSS"):
                out[key] = int(value.split()[0])
    return out


def proc_cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process (all its threads), seconds."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def machine_busy_seconds() -> float:
    """CPU time spent busy by the whole machine (all cores, all processes), from ``/proc/stat``, seconds."""
    with open("/proc/stat") as f:
        values = [int(v) for v in f.readline().split()[1:]]
    idle = values[3] + (values[4] if len(values) > 4 else 0)
    total = sum(values[:8])  # guest time is already counted in user
    return (total - idle) / os.sysconf("SC_CLK_TCK")


def own_cpu_seconds() -> float:
    t = os.times()
    return t.user + t.system


def client_peak_rss_kib() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux


def wait_ready(url: str, child: subprocess.Popen, timeout: float) -> float:
    import httpx

    start = time.monotonic()
    with httpx.Client(timeout=5.0) as client:
        while True:
            if child.poll() is not None:
                raise RuntimeError(f"the server exited with status {child.returncode} before it was ready")
            try:
                if client.get(url + "/readyz").status_code == 200:
                    return time.monotonic() - start
            except httpx.HTTPError:
                pass
            if time.monotonic() - start > timeout:
                raise RuntimeError(f"the server was not ready after {timeout:.0f} s")
            time.sleep(0.1)


def wait_for_quiet_machine(log, enabled: bool = True) -> None:
    """Wait (up to ``HEAVY_WAIT_S``) until no other evaluation or benchmark runs on the machine."""
    if not enabled:
        return
    start = time.monotonic()
    noted = False
    while True:
        found = []
        for pattern in HEAVY_PATTERNS:
            res = subprocess.run(["pgrep", "-f", pattern], capture_output=True, text=True)
            found += [p for p in res.stdout.split() if int(p) != os.getpid()]
        if not found:
            if noted:
                log(f"> Note: waited {time.monotonic() - start:.0f} s for other heavy processes to finish.")
            return
        if time.monotonic() - start > HEAVY_WAIT_S:
            log(f"> Note: other heavy processes (pids {', '.join(found)}) still run after {HEAVY_WAIT_S} s; "
                "timing anyway, figures may be distorted.")  # fmt: skip
            return
        if not noted:
            print(f"waiting for other heavy processes to finish (pids {', '.join(found)}) ...", flush=True)
            noted = True
        time.sleep(5.0)


# ----------------------------------------------------------------------------------------------------------------
# Requests
# ----------------------------------------------------------------------------------------------------------------
@dataclass
class Bodies:
    n: int
    json: bytes
    binary: bytes


def make_bodies(n: int) -> Bodies:
    from lidia_core.demo import demo_ring
    from lidia_service.binary import encode_pose_batch

    T_cw = demo_ring(n)
    request = {"poses": [{"T_cw": T.tolist()} for T in T_cw], "lights": [SUN]}
    body = json.dumps(request, separators=(",", ":")).encode()
    binary = encode_pose_batch("T_cw", T_cw.reshape(n, 16), lights=[SUN])
    return Bodies(n, body, binary)


def zenoh_session(endpoint: str):
    import zenoh

    config = zenoh.Config()
    config.insert_json5("mode", json.dumps("peer"))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    session = zenoh.open(config)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:  # until the service's queryables are reachable
        if any(r.ok is not None for r in session.get("lidia/v1/maps", timeout=1.0)):
            return session
        time.sleep(0.05)
    session.close()
    raise RuntimeError("the service's zenoh queryables are not reachable")


def zenoh_query(session, payload: bytes, encoding: str) -> tuple[bool, bytes, str]:
    """One quality query: (ok, payload, encoding); not ok unless exactly one reply came and it is a sample."""
    import zenoh

    replies = list(
        session.get(QUALITY_KEY, payload=payload, encoding=zenoh.Encoding(encoding), timeout=REQUEST_TIMEOUT_S)
    )
    if len(replies) != 1:
        return False, f"{len(replies)} replies".encode(), ""
    reply = replies[0]
    if reply.ok is None:
        return False, reply.err.payload.to_bytes(), str(reply.err.encoding)
    return True, reply.ok.payload.to_bytes(), str(reply.ok.encoding)


def json_results(body: bytes) -> np.ndarray:
    """(B, 5) COLUMNS of a JSON quality response (None as -inf)."""
    results = json.loads(body)["results"]
    return np.array([[float("-inf") if r[c] is None else r[c] for c in COLUMNS] for r in results], dtype=np.float64)


def agree(a: np.ndarray, b: np.ndarray) -> tuple[bool, float]:
    """Same shape, same counts, lidia and fif within REL_TOL relative; and the worst relative difference."""
    if a.shape != b.shape:
        return False, float("inf")
    if not np.array_equal(a[:, 2:], b[:, 2:]):
        return False, float("inf")
    x, y = a[:, :2], b[:, :2]
    same_inf = np.isinf(x) & (x == y)
    finite = np.isfinite(x) & np.isfinite(y)
    if not np.all(same_inf | finite):
        return False, float("inf")
    rel = np.abs(x[finite] - y[finite]) / np.maximum(np.maximum(np.abs(x[finite]), np.abs(y[finite])), 1e-300)
    worst = float(rel.max()) if rel.size else 0.0
    return worst <= REL_TOL, worst


def check_correctness(url: str, session, bodies: Bodies) -> tuple[bool, str]:
    import httpx

    from lidia_service.binary import POSE_BATCH_ENCODING, decode_quality_batch

    with httpx.Client(base_url=url, timeout=REQUEST_TIMEOUT_S) as client:
        r = client.post(QUALITY_PATH, content=bodies.json, headers={"Content-Type": "application/json"})
    if r.status_code != 200:
        return False, f"REST answered {r.status_code}: {r.text[:300]}"
    rest = json_results(r.content)
    ok, payload, enc = zenoh_query(session, bodies.json, "application/json")
    if not ok:
        return False, f"zenoh JSON failed: {payload[:300]!r}"
    zjson = json_results(payload)
    ok, payload, enc = zenoh_query(session, bodies.binary, POSE_BATCH_ENCODING)
    if not ok:
        return False, f"zenoh binary failed: {payload[:300]!r}"
    header, table = decode_quality_batch(payload)
    if header.get("map_id") != MAP_ID or int(header.get("n", -1)) != bodies.n:
        return False, f"zenoh binary header {header}"
    names = list(header.get("columns", ()))
    missing = [c for c in COLUMNS if c not in names]
    if missing:
        return False, f"zenoh binary: columns {missing} missing from {names}"
    full_table = np.asarray(table)
    table = full_table[:, [names.index(c) for c in COLUMNS]]  # the binary form may carry more columns
    notes = []
    good = True
    for name, other in (("zenoh JSON", zjson), ("zenoh binary", np.asarray(table))):
        same, worst = agree(rest, other)
        good &= same
        notes.append(f"REST vs {name}: {'agree' if same else 'DISAGREE'} (worst relative difference {worst:.1e})")
    if "graded" in names:  # the optional graded score, where both forms carry it
        graded_json = [
            float("-inf") if p.get("graded") is None else p["graded"] for p in json.loads(r.content)["results"]
        ]
        a, b = np.array(graded_json), full_table[:, names.index("graded")]
        finite = np.isfinite(a) & np.isfinite(b)
        same = bool(np.all(finite | (a == b)))
        rel = np.abs(a - b)[finite] / np.maximum(np.maximum(np.abs(a), np.abs(b))[finite], 1e-300)
        worst = float(rel.max()) if rel.size else 0.0
        same &= worst <= REL_TOL
        good &= same
        notes.append(f"graded, REST vs zenoh binary: {'agree' if same else 'DISAGREE'} (worst {worst:.1e})")
    if rest.shape[0] != bodies.n:
        good = False
        notes.append(f"REST returned {rest.shape[0]} results for {bodies.n} poses")
    finite = np.isfinite(rest[:, :2]).all(axis=1).sum()
    notes.append(f"{finite} of {bodies.n} poses with finite lidia and fif; mean n_lidia {rest[:, 4].mean():.1f}")
    return good, "; ".join(notes)


# ----------------------------------------------------------------------------------------------------------------
# Load
# ----------------------------------------------------------------------------------------------------------------
@dataclass
class Case:
    transport: str
    batch: int
    latencies: list[float] = field(default_factory=list)
    errors: int = 0
    first_error: str = ""
    elapsed: float = 0.0
    server_cpu_s: float = 0.0
    client_cpu_s: float = 0.0
    other_cpu_s: float = 0.0
    server_hwm_kib: int = 0
    server_rss_kib: int = 0
    client_rss_kib: int = 0


def run_case(transport: str, bodies: Bodies, url: str, session, clients: int, duration: float, pid: int) -> Case:
    import httpx

    from lidia_service.binary import POSE_BATCH_ENCODING, QUALITY_BATCH_ENCODING

    case = Case(transport, bodies.n)
    lock = threading.Lock()
    marker = b'"lidia":'
    start_barrier = threading.Barrier(clients + 1)
    deadline_box: list[float] = []

    def valid_json(body: bytes) -> bool:
        return body.endswith(b"]}") and body.count(marker) == bodies.n

    def record(latencies: list[float], errors: int, first: str) -> None:
        with lock:
            case.latencies.extend(latencies)
            case.errors += errors
            if first and not case.first_error:
                case.first_error = first

    def worker() -> None:
        latencies: list[float] = []
        errors, first = 0, ""
        client = httpx.Client(base_url=url, timeout=REQUEST_TIMEOUT_S) if transport == "REST" else None
        try:
            # One untimed request per worker: the connection, the server's caches.
            if client is not None:
                client.post(QUALITY_PATH, content=bodies.json, headers={"Content-Type": "application/json"})
            start_barrier.wait()
            deadline = deadline_box[0]
            for _ in range(MAX_REQUESTS_PER_WORKER):
                if time.perf_counter() >= deadline:
                    break
                t0 = time.perf_counter()
                try:
                    if transport == "REST":
                        r = client.post(QUALITY_PATH, content=bodies.json, headers={"Content-Type": "application/json"})
                        ok = r.status_code == 200 and valid_json(r.content)
                        why = f"HTTP {r.status_code}: {r.content[:200]!r}"
                    elif transport == "core":
                        ok, why = CORE_CALLS[bodies.n]() == bodies.n, "the core returned another number of results"
                    elif transport == "zenoh JSON":
                        ok, payload, enc = zenoh_query(session, bodies.json, "application/json")
                        ok = ok and valid_json(payload)
                        why = f"{enc}: {payload[:200]!r}"
                    else:
                        ok, payload, enc = zenoh_query(session, bodies.binary, POSE_BATCH_ENCODING)
                        ok = ok and enc == QUALITY_BATCH_ENCODING and len(payload) >= 8 + bodies.n * 40
                        why = f"{enc}: {payload[:200]!r}"
                except Exception as exc:  # counted, the loop goes on
                    ok, why = False, f"{type(exc).__name__}: {exc}"
                latencies.append(time.perf_counter() - t0)
                if not ok:
                    errors += 1
                    first = first or why
        finally:
            if client is not None:
                client.close()
            record(latencies, errors, first)

    threads = [threading.Thread(target=worker, name=f"bench-{i}", daemon=True) for i in range(clients)]
    for t in threads:
        t.start()
    cpu0, own0, busy0 = proc_cpu_seconds(pid), own_cpu_seconds(), machine_busy_seconds()
    t0 = time.perf_counter()
    deadline_box.append(t0 + duration)
    start_barrier.wait()
    for t in threads:
        t.join(timeout=duration + REQUEST_TIMEOUT_S + 30)
    case.elapsed = time.perf_counter() - t0
    case.server_cpu_s = proc_cpu_seconds(pid) - cpu0
    case.client_cpu_s = own_cpu_seconds() - own0
    case.other_cpu_s = max(0.0, machine_busy_seconds() - busy0 - case.server_cpu_s - case.client_cpu_s)
    status = proc_status(pid)
    case.server_hwm_kib, case.server_rss_kib = status["VmHWM"], status["VmRSS"]
    case.client_rss_kib = client_peak_rss_kib()
    return case


# ----------------------------------------------------------------------------------------------------------------
# Targets: REST against a bare FastAPI app, zenoh JSON requests/s, batches against the core
# ----------------------------------------------------------------------------------------------------------------
def _rps(c: Case) -> float:
    return len(c.latencies) / c.elapsed if c.elapsed else 0.0


def _pct(c: Case, q: float) -> float:
    return float(np.percentile(np.asarray(c.latencies) * 1e3, q)) if c.latencies else float("nan")


def run_targets(args, log, url: str, session, child, bodies: dict, duration: float, tmp: Path) -> bool:
    """The request-path targets, every case on this machine in this call, alternating bare and LIDIA."""
    bare_port = free_port()
    bare_url = f"http://127.0.0.1:{bare_port}"
    bare_log = open(tmp / "bare.log", "w+b")
    bare = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--serve-bare", "--port", str(bare_port)],
                            stdout=bare_log, stderr=subprocess.STDOUT, cwd=tmp)  # fmt: skip
    good = True
    try:
        wait_ready(bare_url, bare, READY_TIMEOUT_S)
        for n in (1, 100):
            CORE_CALLS[n] = prepare_core(n)
        me = os.getpid()
        bare_case, rest, zjson = ("REST (bare FastAPI)", "REST", bare_url, bare.pid), ("REST", "REST", url, child.pid), \
            ("zenoh JSON", "zenoh JSON", url, child.pid)  # fmt: skip
        core_case, zbin = ("core (in process)", "core", url, me), ("zenoh binary", "zenoh binary", url, child.pid)
        plan = [(*bare_case, 1), (*rest, 1), (*zjson, 1), (*core_case, 1),
                (*core_case, 100), (*rest, 100), (*zjson, 100), (*zbin, 100), (*core_case, 100),
                (*bare_case, 1), (*rest, 1), (*zjson, 1), (*core_case, 1)]  # fmt: skip
        log("## Cases (alternating; each row is one run)")
        log()
        log("| transport | poses/request | requests | requests/s | poses/s | p50 ms | p99 ms | max ms | errors | "
            "server CPU % | client CPU % | other CPU % | server VmHWM MiB | server VmRSS MiB | client peak RSS MiB |")  # fmt: skip
        log("|---|" + "---:|" * 14)
        cases: dict[tuple[str, int], list[Case]] = {}
        for label, transport, target, pid, n in plan:
            case = run_case(transport, bodies[n], target, session, args.clients, duration, pid)
            case.transport = label
            cases.setdefault((label, n), []).append(case)
            log(case_row(case))
            good &= not case.errors
        log()

        def pooled(label: str, n: int) -> tuple[float, float, float]:
            runs = cases[(label, n)]
            lat = np.concatenate([np.asarray(c.latencies) for c in runs]) * 1e3
            rps = sum(len(c.latencies) for c in runs) / sum(c.elapsed for c in runs)
            return rps, float(np.percentile(lat, 50)), float(np.percentile(lat, 99))

        bare_rps, bare_p50, bare_p99 = pooled("REST (bare FastAPI)", 1)
        rest_rps, rest_p50, rest_p99 = pooled("REST", 1)
        zen_rps, zen_p50, zen_p99 = pooled("zenoh JSON", 1)
        log("## Against the targets")
        log()
        core_rps = {n: pooled("core (in process)", n)[0] for n in (1, 100)}
        pairs = [a.latencies and b.latencies and _rps(b) / _rps(a)
                 for a, b in zip(cases[("REST (bare FastAPI)", 1)], cases[("REST", 1)])]  # fmt: skip
        log(f"The core's own `score()` with the same poses, called by the same {args.clients} closed-loop threads in "
            f"this process (the map prepared, the sun's mask cached, as in the service): {core_rps[1]:,.0f} calls/s "
            f"with 1 pose, {core_rps[100]:,.1f} calls/s with 100. REST / bare FastAPI in each adjacent pair of runs: "
            f"{', '.join(f'{100 * r:.0f} %' for r in pairs)}.")  # fmt: skip
        log()
        log("| target | measured | p50 / p99 ms | met |")
        log("|---|---:|---:|---|")
        ratio = rest_rps / bare_rps if bare_rps else 0.0
        log(f"| REST, 1 pose: ≥ 70 % of the bare FastAPI app's requests/s ({bare_rps:,.0f}/s; p50 {bare_p50:.2f}, "
            f"p99 {bare_p99:.2f} ms) | {rest_rps:,.0f}/s = {100 * ratio:.0f} % | {rest_p50:.2f} / {rest_p99:.2f} | "
            f"{'yes' if ratio >= 0.7 else 'no'} |")  # fmt: skip
        log(f"| zenoh JSON, 1 pose: ≥ 2,500 requests/s | {zen_rps:,.0f}/s | {zen_p50:.2f} / {zen_p99:.2f} | "
            f"{'yes' if zen_rps >= 2500 else 'no'} |")  # fmt: skip
        core_rps100, core_p50, core_p99 = pooled("core (in process)", 100)
        for label in ("REST", "zenoh JSON", "zenoh binary"):
            rps, p50, p99 = pooled(label, 100)
            factor = core_rps100 / rps if rps else float("inf")
            log(f"| {label}, 100 poses: ≤ 1.3 × the core's time ({1e3 / core_rps100:.1f} ms a call: 1 / calls/s; p50 "
                f"{core_p50:.1f}, p99 {core_p99:.1f} ms) | {1e3 / rps:.1f} ms a request = {factor:.2f} × | {p50:.1f} / "
                f"{p99:.1f} | {'yes' if factor <= 1.3 else 'no'} |")  # fmt: skip
        log()
        log(f"{args.clients} closed-loop clients per case, {duration:g} s per run; requests/s, p50 and p99 pool the runs "
            "of a row label. The clients, both servers and the core's timing share this machine's "
            f"{os.cpu_count()} cores; 'other CPU %' is the load from other processes during each run.")  # fmt: skip
    finally:
        bare.terminate()
        try:
            bare.wait(timeout=20)
        except subprocess.TimeoutExpired:
            bare.kill()
            bare.wait()
        bare_log.close()
    return good


# ----------------------------------------------------------------------------------------------------------------
# Report
# ----------------------------------------------------------------------------------------------------------------
def mib(kib: int) -> str:
    return f"{kib / 1024:.0f}"


def case_row(c: Case) -> str:
    n = len(c.latencies)
    lat = np.asarray(c.latencies) * 1e3
    p50, p99, worst = (np.percentile(lat, 50), np.percentile(lat, 99), lat.max()) if n else (np.nan,) * 3
    rps = n / c.elapsed if c.elapsed else 0.0
    ok_poses = (n - c.errors) * c.batch / c.elapsed if c.elapsed else 0.0
    cpu, client, other = (
        100.0 * x / c.elapsed if c.elapsed else 0.0 for x in (c.server_cpu_s, c.client_cpu_s, c.other_cpu_s)
    )
    return (
        f"| {c.transport} | {c.batch} | {n} | {rps:,.1f} | {ok_poses:,.0f} | {p50:.2f} | {p99:.2f} | {worst:.1f} | "
        f"{c.errors} | {cpu:.0f} | {client:.0f} | {other:.0f} | {mib(c.server_hwm_kib)} | {mib(c.server_rss_kib)} | {mib(c.client_rss_kib)} |"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="5 s per case, batches of 1 and 100 poses")
    parser.add_argument("--clients", type=int, default=4, help="concurrent client threads per case (4)")
    parser.add_argument("--duration", type=float, default=None, help="seconds per case (30; 5 with --quick)")
    parser.add_argument("--zenoh-workers", type=int, default=None, help="server's zenoh worker threads (default)")
    parser.add_argument("--no-wait", action="store_true", help="do not wait for other heavy processes (debugging)")
    parser.add_argument("--out", type=Path, default=Path(__file__).with_name("bench_service_results.md"))
    parser.add_argument("--targets", action="store_true", help="the request-path targets (bare FastAPI, core; 5 s cases)")
    parser.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--serve-bare", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--port", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--zenoh-endpoint", help=argparse.SUPPRESS)
    parser.add_argument("--store", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.serve:
        serve(args.port, args.zenoh_endpoint, args.store, args.zenoh_workers)
        return 0
    if args.serve_bare:
        serve_bare(args.port)
        return 0

    duration = args.duration if args.duration is not None else (5.0 if args.quick or args.targets else 30.0)
    batches = QUICK_BATCHES if args.quick or args.targets else FULL_BATCHES
    if args.targets and args.out == parser.get_default("out"):
        args.out = Path(__file__).with_name("bench_service_targets.md")
    lines: list[str] = []

    def log(line: str = "") -> None:
        print(line, flush=True)
        lines.append(line)

    tmp = Path(tempfile.mkdtemp(prefix="lidia-bench-service-"))
    port, zport = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    url = f"http://127.0.0.1:{port}"
    server_log = open(tmp / "server.log", "w+b")
    cmd = [sys.executable, str(Path(__file__).resolve()), "--serve", "--port", str(port), "--zenoh-endpoint", endpoint,
           "--store", str(tmp / "store")]  # fmt: skip
    if args.zenoh_workers:
        cmd += ["--zenoh-workers", str(args.zenoh_workers)]
    child = subprocess.Popen(cmd, stdout=server_log, stderr=subprocess.STDOUT, cwd=tmp)
    session = None
    good = True
    try:
        ready_s = wait_ready(url, child, READY_TIMEOUT_S)
        session = zenoh_session(endpoint)
        bodies = {n: make_bodies(n) for n in batches}

        wait_for_quiet_machine(log, not args.no_wait)
        log(f"# LIDIA service load benchmark: {os.cpu_count()} cores, {duration:g} s per case, {args.clients} clients")
        log()
        kind = "targets" if args.targets else "quick" if args.quick else "full"
        load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
        log(f"{kind} run, {time.strftime('%Y-%m-%d %H:%M:%S')}, load average {load}; Python "
            f"{platform.python_version()}, eclipse-zenoh {importlib.metadata.version('eclipse-zenoh')}; server: uvicorn in a child process "
            f"(pid {child.pid}, ready after {ready_s:.1f} s), demo map, one sun {json.dumps(SUN['direction'])}, "
            f"poses from `demo_ring(n)`; closed-loop clients (one request in flight each).")  # fmt: skip
        if args.no_wait:
            log("> Note: --no-wait: other heavy processes were not waited for; figures may be distorted.")
        log()

        check = bodies[100] if 100 in bodies else make_bodies(100)
        ok, note = check_correctness(url, session, check)
        good &= ok
        log(f"Correctness (100 poses, lidia and fif within {REL_TOL:g} relative): {'OK' if ok else 'FAILED'}; {note}")
        log()

        from lidia_service.binary import POSE_BATCH_ENCODING

        log("## Payload sizes of one request (bytes)")
        log()
        log(
            "| poses | JSON request | binary request | JSON / binary | JSON response | binary response | JSON / binary |"
        )
        log("|---:|---:|---:|---:|---:|---:|---:|")
        for n in FULL_BATCHES:
            b = bodies.get(n) or make_bodies(n)
            okj, rj, _ = zenoh_query(session, b.json, "application/json")
            okb, rb, _ = zenoh_query(session, b.binary, POSE_BATCH_ENCODING)
            good &= okj and okb
            log(f"| {n} | {len(b.json):,} | {len(b.binary):,} | {len(b.json) / len(b.binary):.2f} | {len(rj):,} | "
                f"{len(rb):,} | {len(rj) / len(rb):.2f} |")  # fmt: skip
        log()

        if args.targets:
            good &= run_targets(args, log, url, session, child, bodies, duration, tmp)
        else:
            log("## Throughput and latency")
            log()
            log("| transport | poses/request | requests | requests/s | poses/s | p50 ms | p99 ms | max ms | errors | "
                "server CPU % | client CPU % | other CPU % | server VmHWM MiB | server VmRSS MiB | client peak RSS MiB |")  # fmt: skip
            log("|---|" + "---:|" * 14)
            first_rows_status = proc_status(child.pid)
            cases: list[Case] = []
            retried: list[str] = []
            for transport in TRANSPORTS:
                for n in batches:
                    for attempt in range(1 + RETRIES):
                        wait_for_quiet_machine(log, not args.no_wait)
                        if child.poll() is not None:
                            raise RuntimeError(f"the server exited with status {child.returncode}")
                        case = run_case(transport, bodies[n], url, session, args.clients, duration, child.pid)
                        other = 100.0 * case.other_cpu_s / case.elapsed
                        if args.no_wait or other <= MAX_OTHER_CPU_PCT or attempt == RETRIES:
                            break
                        print(
                            f"({transport}, {n} poses: other processes used {other:.0f} % CPU; running it again)",
                            flush=True,
                        )
                        retried.append(f"{transport}/{n}")
                    cases.append(case)
                    log(case_row(case))
            log()
            errors = [c for c in cases if c.errors]
            good &= not errors
            for c in errors:
                log(f"- {c.transport}, {c.batch} poses: {c.errors} errors; first: {c.first_error}")
            if retried:
                log(f"Cases run again because other processes used over {MAX_OTHER_CPU_PCT} % CPU: {', '.join(retried)}.")
            log(f"Server memory: VmRSS {mib(first_rows_status['VmRSS'])} MiB before the load, "
                f"{mib(cases[-1].server_rss_kib)} MiB after it; VmHWM {mib(cases[-1].server_hwm_kib)} MiB.")  # fmt: skip
            log(
                "requests/s counts every request; poses/s only those answered correctly. Server CPU % is the server "
                f"process's CPU time over the case's wall time ({os.cpu_count()} cores = {100 * os.cpu_count()} %); "
                "client CPU % the same for this process; other CPU % the rest of the machine's busy time (other "
                "processes: interference)."
            )
    finally:
        if session is not None:
            session.close()
        child.terminate()
        try:
            child.wait(timeout=20)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()
        server_log.seek(0)
        tail = server_log.read().decode("utf-8", "replace").strip()
        server_log.close()
        if tail:
            lines.append("")
            lines.append("Server log (last 3000 characters):")
            lines.append("```")
            lines.append(tail[-3000:])
            lines.append("```")
            print("\n".join(lines[-5:]), flush=True)
        shutil.rmtree(tmp, ignore_errors=True)
        if lines:
            args.out.write_text("\n".join(lines) + "\n")
            print(f"saved to {args.out}")
    return 0 if good else 1


if __name__ == "__main__":
    sys.exit(main())
