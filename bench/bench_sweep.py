"""Benchmark of sweeps (every pose under every light set): in-process, and on a Dask LocalCluster of 1 and 2
workers; prints a markdown table.

Usage::

    python bench/bench_sweep.py            # the full run: 10,000 poses × 100 suns on the demo map and on a
                                           # 100k-landmark map (tens of minutes on two cores)
    python bench/bench_sweep.py --quick    # reduced sizes (about two minutes on two cores)
    python bench/bench_sweep.py --poses 2000 --large-poses 100 --suns 100 --separate-sets 10
    python bench/bench_sweep.py --maps demo --separate-sets 10     # the demo map at full size only

What is measured
----------------
For each map (the demo spacecraft with its 3,000 landmarks; the same mesh with 100,000 landmarks sampled on it):

1. ``shared``: :func:`lidia_core.sweep.sweep` in this process (every core): each pose's occlusion rays are
   cast once for all the light sets of its block;
2. ``separate``: :func:`lidia_core.score` once per light set (the sun masks cached, as the service does), the
   way a sweep runs without sharing; on the first ``--separate-sets`` light sets only, reported as a rate;
3. ``cluster N``: :func:`lidia_cluster.sweep_on_cluster` on a ``LocalCluster`` of N worker processes with one
   thread each (loopback, the map scattered once per worker), after a warm-up sweep that loads the map and the
   compiled kernels on every worker (the start-up and warm-up times are reported apart).

The rate is pose × light-set pairs per second; "vs in-process" is the cluster's time over the shared sweep's
on the same cores. The cluster's results are checked bit for bit against the in-process ones.
"""

from __future__ import annotations

import argparse
import logging
import os
import platform
import time

import numpy as np

from lidia_core import Sun, score
from lidia_core.demo import demo_camera, spacecraft_mesh
from lidia_core.geometry import look_at_T_cw
from lidia_core.landmarks import LandmarkMap
from lidia_core.raycast import Scene, worker_count
from lidia_core.store import StoredMap
from lidia_core.sweep import COLUMNS, MaskCache, concatenate_rows, plan_blocks, sweep
from lidia_core.warmup import compile_kernels, prepare_map


def make_map(n_landmarks: int, name: str) -> StoredMap:
    """The demo spacecraft with ``n_landmarks`` landmarks sampled on it and the normals of their faces."""
    import trimesh

    mesh = spacecraft_mesh()
    points, faces = trimesh.sample.sample_surface(mesh, n_landmarks, seed=7)
    landmarks = LandmarkMap(points=np.asarray(points, dtype=np.float64), sigma=1.0)
    normals = np.asarray(mesh.face_normals[faces], dtype=np.float64)
    manifest = {"name": name, "map_checksum": landmarks.checksum}
    return StoredMap(name, landmarks, demo_camera(), Scene.from_trimesh(mesh), normals, manifest)


def make_poses(n: int, seed: int = 0) -> np.ndarray:
    """Cameras on a 14 m sphere around the craft looking near its centre, (n, 4, 4) T_cw."""
    rng = np.random.default_rng(seed)
    positions = rng.normal(size=(n, 3))
    positions *= 14.0 / np.linalg.norm(positions, axis=1, keepdims=True)
    return look_at_T_cw(positions, rng.normal(scale=1.5, size=(n, 3)))


def make_suns(k: int) -> list[list[Sun]]:
    """A sun along a tilted orbit, k steps: one light set per step."""
    angles = np.linspace(0.0, 2.0 * np.pi, k, endpoint=False)
    directions = np.stack([np.cos(angles), np.sin(angles), np.full(k, -0.35)], axis=1)
    return [[Sun(tuple(d))] for d in directions]


def timed(fn):
    start = time.perf_counter()
    value = fn()
    return value, time.perf_counter() - start


def same_bits(a: dict, b: dict) -> bool:
    return all((a[c] is None and b[c] is None) or a[c].tobytes() == b[c].tobytes() for c in COLUMNS)


def bench_map(stored: StoredMap, n_poses: int, n_suns: int, separate_sets: int, workers: list[int]) -> list[dict]:
    T, sets = make_poses(n_poses), make_suns(n_suns)
    args = (stored.landmarks, stored.scene, stored.camera)
    prepare_map(stored.landmarks, stored.scene)
    blocks = plan_blocks(n_poses, n_suns, len(stored.landmarks))
    pairs = n_poses * n_suns
    rows = []
    masks = MaskCache(stored.landmarks, stored.scene)  # filled by the shared sweep (its time includes the masks)
    reference, shared_s = timed(lambda: sweep(*args, T, sets, normals=stored.normals, light_masks=masks))
    rows.append({"mode": "shared (in-process)", "seconds": shared_s, "pairs": pairs, "ratio": 1.0})
    k = min(separate_sets, n_suns)
    _, separate_s = timed(lambda: [score(*args, T, s, normals=stored.normals, light_masks=masks) for s in sets[:k]])
    rows.append({"mode": f"separate (score per set, {k} sets)", "seconds": separate_s, "pairs": n_poses * k,
                 "ratio": None})  # fmt: skip
    from distributed import Client, LocalCluster

    from lidia_cluster import sweep_on_cluster

    for n in workers:
        (cluster, client), start_s = timed(lambda n=n: _start(n, LocalCluster, Client))
        try:
            warm = T[: n * 16]
            _, warm_s = timed(lambda c=client, w=warm: list(sweep_on_cluster(c, stored, w, sets[:2], block_poses=16)))
            got, cluster_s = timed(lambda c=client: concatenate_rows(list(sweep_on_cluster(c, stored, T, sets))))
        finally:
            client.close()
            cluster.close()
        assert same_bits(got, reference), "the cluster's rows differ from the in-process ones"
        rows.append({"mode": f"cluster, {n} worker{'s' * (n > 1)}", "seconds": cluster_s, "pairs": pairs,
                     "ratio": cluster_s / shared_s, "note": f"start {start_s:.1f} s, warm-up {warm_s:.1f} s"})  # fmt: skip
    for row in rows:
        row["map"] = f"{stored.name} ({len(stored.landmarks):,} landmarks)"
        row["size"] = f"{n_poses:,} × {n_suns}"
        row["blocks"] = len(blocks)
    return rows


def _start(n: int, LocalCluster, Client):
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address=None, silence_logs=logging.ERROR)  # fmt: skip
    client = Client(cluster)
    client.wait_for_workers(n)
    return cluster, client


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="reduced sizes (about two minutes on two cores)")
    parser.add_argument("--poses", type=int, default=None, help="poses on the demo map (full: 10,000)")
    parser.add_argument("--large-poses", type=int, default=None, help="poses on the 100k-landmark map (full: 10,000)")
    parser.add_argument("--suns", type=int, default=100, help="light sets (suns along an orbit)")
    parser.add_argument("--separate-sets", type=int, default=None, help="light sets scored one by one (full: all)")
    parser.add_argument("--large-landmarks", type=int, default=100_000)
    parser.add_argument("--workers", default="1,2", help="cluster sizes, comma-separated")
    parser.add_argument("--maps", default="demo,large", help="maps to run, comma-separated (demo, large)")
    opts = parser.parse_args()
    poses = opts.poses or (3000 if opts.quick else 10_000)
    large_poses = opts.large_poses or (96 if opts.quick else 10_000)
    separate = opts.separate_sets or (10 if opts.quick else opts.suns)
    workers = [int(w) for w in opts.workers.split(",") if w]

    compile_kernels()
    maps = opts.maps.split(",")
    rows = bench_map(make_map(3000, "demo"), poses, opts.suns, separate, workers) if "demo" in maps else []
    if "large" in maps:
        rows += bench_map(make_map(opts.large_landmarks, "large"), large_poses, opts.suns, min(separate, 10), workers)

    cpu = platform.processor() or platform.machine()
    print(f"Sweeps on {worker_count()} cores ({os.cpu_count()} CPUs, {cpu}), Python {platform.python_version()}; "
          "the sun masks are part of the shared and cluster times (cached for the separate scoring)\n")  # fmt: skip
    print("| map | poses × suns | mode | blocks | seconds | pose×light / s | vs in-process | notes |")
    print("|---|---|---|---:|---:|---:|---:|---|")
    for r in rows:
        ratio = f"{r['ratio']:.2f}×" if r["ratio"] is not None else ""
        note = r.get("note", "")
        print(f"| {r['map']} | {r['size']} | {r['mode']} | {r['blocks']} | {r['seconds']:.2f} | "
              f"{r['pairs'] / r['seconds']:,.0f} | {ratio} | {note} |")  # fmt: skip
    for m in sorted({r["map"] for r in rows}):
        shared = next(r for r in rows if r["map"] == m and r["mode"].startswith("shared"))
        sep = next(r for r in rows if r["map"] == m and r["mode"].startswith("separate"))
        gain = (shared["pairs"] / shared["seconds"]) / (sep["pairs"] / sep["seconds"])
        print(f"\n{m}: sharing the visibility across light sets is {gain:.1f}× the rate of scoring each set apart")


if __name__ == "__main__":
    main()
