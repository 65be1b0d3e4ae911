"""Peak memory of ingest: landmarks from a .npy (or a CSV) with the demo mesh, in a child process per size.

The figure is the child's peak RSS (``VmHWM``) during ``ingest_points`` minus its RSS just before (imports done,
files written), per landmark, next to the bytes of the arrays a map keeps (points, ids, normals: 56 B a
landmark). Before the consistency check was chunked, trimesh's closest-point query alone held about 9 KB per
landmark.

Usage::

    python bench/bench_ingest.py                  # 20,000 and 100,000 landmarks
    python bench/bench_ingest.py --sizes 200000
    python bench/bench_ingest.py --format csv     # landmarks from a CSV file
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

CHILD = r"""
import json, sys, time, warnings
import numpy as np
from lidia_core.demo import demo_scene
from lidia_core.ingest import ingest_points

def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) * 1024

n, folder, kind = int(sys.argv[1]), sys.argv[2], sys.argv[3]
demo = demo_scene(n_landmarks=10)
points = demo.mesh.sample(n, seed=0) + np.random.default_rng(0).normal(scale=0.01, size=(n, 3))
if kind == "csv":
    np.savetxt(f"{folder}/points.csv", points, delimiter=",", fmt="%.9f", header="x,y,z", comments="")
else:
    np.save(f"{folder}/points.npy", points)
demo.mesh.export(f"{folder}/mesh.ply")
del points
before = status("VmRSS:")
with open("/proc/self/clear_refs", "w") as fh:  # reset VmHWM to the current RSS
    fh.write("5")
start = time.perf_counter()
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    bundle = ingest_points(f"{folder}/points.{kind}", camera=demo.camera, mesh_path=f"{folder}/mesh.ply")
seconds = time.perf_counter() - start
peak = status("VmHWM:")
print(json.dumps({"n": n, "seconds": seconds, "peak_over_start": peak - before, "kept": 56 * n}))
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[20_000, 100_000])
    parser.add_argument("--format", choices=("npy", "csv"), default="npy", help="the landmark file's format")
    args = parser.parse_args()
    root = Path(__file__).resolve().parents[1]
    print("| landmarks | seconds | peak RSS over the start | per landmark | arrays kept |")
    print("|---|---|---|---|---|")
    for n in args.sizes:
        with tempfile.TemporaryDirectory(prefix="lidia-bench-ingest-") as folder:
            out = subprocess.run([sys.executable, "-c", CHILD, str(n), folder, args.format], cwd=root, capture_output=True,
                                 text=True, timeout=1800, check=True).stdout  # fmt: skip
        r = json.loads(out.strip().splitlines()[-1])
        print(f"| {n:,} | {r['seconds']:.1f} | {r['peak_over_start'] / 2**20:.0f} MiB | "
              f"{r['peak_over_start'] / n:.0f} B | {r['kept'] / 2**20:.1f} MiB |")  # fmt: skip


if __name__ == "__main__":
    main()
