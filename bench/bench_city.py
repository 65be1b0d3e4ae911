"""City-scale benchmark of the visibility modes: ``score()``, ``best_view()`` and a box plan, exact against fast.

This is not a test: it measures and prints markdown tables that can be pasted into a README.

Usage::

    python bench/bench_city.py                 # 250 m, 500 m and 1 km cities, B = 1,000 (several minutes)
    python bench/bench_city.py --quick         # the 250 m city and the whole-object scenes, B = 200
    python bench/bench_city.py --out FILE.md   # also write the tables to FILE.md

What is measured, per scene and visibility mode:

1. ``score()`` of B street-level poses (:func:`lidia_core.city.street_poses`) under one oblique sun whose mask is
   cached (computed once per map and light, as the service's engine does; its time is given apart): poses/s,
   rays cast per pose (the fast mode's depth grids included), and the agreement of the fast mode with the exact
   one: the mean over poses of |n(fast) − n(exact)| / max(1, n(exact)) for P_geo and P_LIDIA, the Spearman
   correlation of their LIDIA values, and the share of poses whose LIDIA is the same bit for bit.
2. What the fast mode precomputes: the landmark tree (build time and memory), once per map.
3. ``best_view()`` at a street position with 1,000 directions, and ``plan_in_box`` along a street (2,000
   iterations, poses looking down the street), in both modes.
4. Whole-object scenes (the demo spacecraft, the spacecraft subdivided to ~100k faces with 100k landmarks, and
   Hubble from ``../shared/data`` where present), cameras on a sphere around them: everything is in view, nothing
   can be culled, and the fast mode must not be slower than the exact one by more than 10 %.

Timing: ``time.perf_counter``, best of a few runs for short calls; every kernel is compiled and every Embree scene
built before timing. Figures depend on the machine: the header prints its cores, CPU and load.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

from lidia_core import culling
from lidia_core.city import BLOCK_M, EYE_HEIGHT_M, STREET_M, city_camera, generate_city, street_poses
from lidia_core.demo import demo_camera, demo_map, spacecraft_mesh
from lidia_core.geometry import look_at_T_cw
from lidia_core.landmarks import LandmarkMap
from lidia_core.lights import Sun, illumination_cache_key, illumination_mask
from lidia_core.planning import plan_in_box
from lidia_core.quality import score
from lidia_core.raycast import Scene, worker_count
from lidia_core.viewpoint import best_view
from lidia_core.warmup import compile_kernels, prepare_map

#: The cities of the issue: side (m) and landmarks.
CITIES = [(250.0, 100_000), (500.0, 400_000), (1000.0, 1_600_000)]
SUN = Sun((-0.5, -0.3, -0.8))
MODES = ("exact", "fast")

#: Targets.
TARGET_POSES_PER_S = 1000.0
TARGET_GROWTH = 2.0
TARGET_ERROR = 0.01
TARGET_SPEARMAN = 0.995
TARGET_WHOLE_OBJECT_SLOWDOWN = 1.10


def best_of(fn, budget: float = 3.0, reps: int = 5):
    """The best wall time of up to ``reps`` calls of ``fn`` within about ``budget`` seconds, and its result."""
    best, result, spent = float("inf"), None, 0.0
    for _ in range(reps):
        t = time.perf_counter()
        result = fn()
        dt = time.perf_counter() - t
        best, spent = min(best, dt), spent + dt
        if spent > budget:
            break
    return best, result


def cached_masks(landmarks: LandmarkMap, scene: Scene, lights):
    """Masks of the world lights, computed once (timed), and a provider for ``score(light_masks=...)``."""
    t = time.perf_counter()
    masks = {illumination_cache_key(landmarks, scene, li): illumination_mask(landmarks, scene, li) for li in lights}
    seconds = time.perf_counter() - t
    return (lambda light: masks[illumination_cache_key(landmarks, scene, light)]), seconds


def agreement(fast, exact) -> dict:
    """The fast mode's agreement with the exact one over the poses."""

    def err(a, b):
        return float(np.mean(np.abs(a - b) / np.maximum(1, b)))

    same = np.array_equal(fast.lidia, exact.lidia)
    rho = 1.0 if same else float(spearmanr(fast.lidia, exact.lidia).statistic)
    return {"geo": err(fast.n_geo, exact.n_geo), "lidia": err(fast.n_lidia, exact.n_lidia), "spearman": rho,
            "bitequal": float(np.mean(fast.lidia == exact.lidia))}  # fmt: skip


def score_modes(landmarks, scene, camera, T, lights, masks, normals=None) -> dict:
    """Both modes on the same poses: {mode: (seconds, result)}."""
    out = {}
    for mode in MODES:
        score(landmarks, scene, camera, T[:2], lights, light_masks=masks, normals=normals, visibility=mode)  # warm
        out[mode] = best_of(lambda mode=mode: score(landmarks, scene, camera, T, lights, light_masks=masks,
                                                    normals=normals, visibility=mode), budget=5.0, reps=3)  # fmt: skip
    return out


def peak_rss_mib() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def city_rows(sizes, n_poses: int, with_planning: bool) -> tuple[list[str], list[dict]]:
    lines, rows = [], []
    camera = city_camera()
    for size_m, n_landmarks in sizes:
        t = time.perf_counter()
        city = generate_city(size_m, n_landmarks)
        gen = time.perf_counter() - t
        t = time.perf_counter()
        prepare_map(city.landmarks, city.scene)
        prep = time.perf_counter() - t
        rss0 = peak_rss_mib()
        t = time.perf_counter()
        tree = culling.build_tree(city.landmarks.spatially_ordered.points)
        tree_s = time.perf_counter() - t
        culling.landmark_tree(city.landmarks.spatially_ordered)
        masks, mask_s = cached_masks(city.landmarks, city.scene, [SUN])
        T = street_poses(city, n_poses)
        runs = score_modes(city.landmarks, city.scene, camera, T, [SUN], masks)
        agree = agreement(runs["fast"][1], runs["exact"][1])
        row = {"size": size_m, "faces": city.scene.n_faces, "L": len(city.landmarks), "gen": gen, "prepare": prep,
               "tree_s": tree_s, "tree_mib": tree.nbytes / 2**20, "mask_s": mask_s, "agree": agree,
               "n_geo": float(runs["exact"][1].n_geo.mean()), "rss": rss0}  # fmt: skip
        for mode in MODES:
            seconds, result = runs[mode]
            row[mode] = {"pps": n_poses / seconds, "rays": result.n_rays / n_poses, "ms": 1e3 * seconds / n_poses}
        if with_planning:
            row.update(view_and_plan(city, camera, masks))
        rows.append(row)
        print(f"  city {size_m:.0f} m done: exact {row['exact']['pps']:.1f} poses/s, fast {row['fast']['pps']:.1f}",
              file=sys.stderr)  # fmt: skip
    lines.append(f"### score(), B = {n_poses} street-level poses, one cached sun mask")
    lines.append("")
    lines.append("| city | faces | landmarks L | mode | poses/s | ms/pose | rays per pose | n_geo (exact) | "
                 "err n_geo | err n_lidia | Spearman LIDIA | LIDIA bit-equal |")  # fmt: skip
    lines.append("|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for row in rows:
        a = row["agree"]
        for mode in MODES:
            m = row[mode]
            tail = (f"{a['geo']:.2%} | {a['lidia']:.2%} | {a['spearman']:.6f} | {a['bitequal']:.0%}"
                    if mode == "fast" else "– | – | – | –")  # fmt: skip
            lines.append(f"| {row['size']:.0f} m | {row['faces']:,} | {row['L']:,} | {mode} | {m['pps']:,.0f} | "
                         f"{m['ms']:.3f} | {m['rays']:,.0f} | {row['n_geo']:,.0f} | {tail} |")  # fmt: skip
    lines.append("")
    lines.append("Precomputed per map (the fast mode's landmark tree) and per map and light (the sun's mask, both modes):")
    lines.append("")
    lines.append("| city | generate s | prepare_map s | tree build s | tree MiB | sun mask s |")
    lines.append("|---|---:|---:|---:|---:|---:|")
    for row in rows:
        lines.append(f"| {row['size']:.0f} m | {row['gen']:.1f} | {row['prepare']:.2f} | {row['tree_s']:.3f} | "
                     f"{row['tree_mib']:.1f} | {row['mask_s']:.2f} |")  # fmt: skip
    if with_planning:
        lines.append("")
        lines.append("### best_view (1,000 directions × 4 rolls) and a box plan (2,000 iterations) along a street")
        lines.append("")
        lines.append("| city | mode | best_view s | best_view rays | same LIDIA winner | plan s | plan found | plan cost |")
        lines.append("|---|---|---:|---:|---|---:|---|---:|")
        for row in rows:
            for mode in MODES:
                v, p = row["view"][mode], row["plan"][mode]
                same = "–" if mode == "exact" else ("yes" if row["view"]["same"] else "no")
                lines.append(f"| {row['size']:.0f} m | {mode} | {v['s']:.2f} | {v['rays']:,} | {same} | {p['s']:.1f} | "
                             f"{p['found']} | {p['cost']:.4g} |")  # fmt: skip
    return lines, rows


def view_and_plan(city, camera, masks) -> dict:
    """best_view at a street position and a box plan along a street, in both modes."""
    streets = city.streets
    line = streets[len(streets) // 2]
    seg = int(np.flatnonzero(city.open_segments[0, len(streets) // 2])[0])
    x0 = streets[seg] + STREET_M / 2
    position = np.array([x0 + BLOCK_M / 2, line, EYE_HEIGHT_M])
    out = {"view": {}, "plan": {}}
    for mode in MODES:
        best_view(city.landmarks, city.scene, camera, position, [SUN], n_directions=10, light_masks=masks,
                  visibility=mode)  # fmt: skip
        s, v = best_of(lambda mode=mode: best_view(city.landmarks, city.scene, camera, position, [SUN],
                                                    n_directions=1000, light_masks=masks, visibility=mode), reps=2)  # fmt: skip
        out["view"][mode] = {"s": s, "rays": v.n_rays, "index": v.best["lidia"].index}
        lo = np.array([x0, line - STREET_M / 4, 1.0])
        hi = np.array([x0 + BLOCK_M, line + STREET_M / 4, 3.0])
        t = time.perf_counter()
        plan = plan_in_box(city.landmarks, city.scene, camera, [SUN], lo, hi, lo + [0.5, 0.5, 0.5], hi - 0.5,
                           target=np.array([x0 + BLOCK_M + 60.0, line, EYE_HEIGHT_M]), iterations=2000, step=2.0,
                           visibility=mode)  # fmt: skip
        out["plan"][mode] = {"s": time.perf_counter() - t, "found": plan.found, "cost": plan.cost}
    out["view"]["same"] = out["view"]["fast"]["index"] == out["view"]["exact"]["index"]
    return out


def sphere_poses(n: int, radius: float, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return look_at_T_cw(radius * d, rng.normal(scale=0.1 * radius, size=3))


def whole_object_scenes(n_poses: int) -> list[str]:
    import trimesh

    scenes = []
    demo = demo_map()
    scenes.append(("demo spacecraft", demo.landmarks, demo.scene, demo.camera, 14.0))
    base = spacecraft_mesh()
    v, f = trimesh.remesh.subdivide_to_size(base.vertices, base.faces, max_edge=0.08)
    mesh = trimesh.Trimesh(v, f, process=False)
    points, _ = trimesh.sample.sample_surface(mesh, 100_000, seed=5)
    scenes.append(("spacecraft ~100k faces", LandmarkMap(np.asarray(points)), Scene(v, f), demo_camera(), 14.0))
    hubble = Path(__file__).resolve().parents[2] / "shared" / "data" / "hubble" / "hubble.obj"
    if hubble.is_file():
        hm = trimesh.load(hubble, force="mesh")
        points, _ = trimesh.sample.sample_surface(hm, 100_000, seed=5)
        radius = 1.5 * float(np.linalg.norm(hm.extents))
        scenes.append(("Hubble", LandmarkMap(np.asarray(points)), Scene.from_trimesh(hm), demo_camera(), radius))
    lines = [f"### Whole-object scenes, B = {n_poses} poses on a sphere around the object, one cached sun mask", "",
             "| scene | faces | landmarks L | exact poses/s | fast poses/s | fast / exact time | err n_geo | "
             "Spearman LIDIA |", "|---|---:|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    for name, landmarks, scene, camera, radius in scenes:
        prepare_map(landmarks, scene)
        masks, _ = cached_masks(landmarks, scene, [SUN])
        T = sphere_poses(n_poses, radius)
        runs = score_modes(landmarks, scene, camera, T, [SUN], masks)
        a = agreement(runs["fast"][1], runs["exact"][1])
        te, tf = runs["exact"][0], runs["fast"][0]
        lines.append(f"| {name} | {scene.n_faces:,} | {len(landmarks):,} | {n_poses / te:,.0f} | {n_poses / tf:,.0f} | "
                     f"{tf / te:.2f} | {a['geo']:.2%} | {a['spearman']:.6f} |")  # fmt: skip
        print(f"  {name} done", file=sys.stderr)
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the 250 m city and the whole-object scenes, B = 200")
    parser.add_argument("--poses", type=int, default=None, help="poses per batch (default 1,000; 200 with --quick)")
    parser.add_argument("--no-planning", action="store_true", help="skip best_view and the plan")
    parser.add_argument("--out", type=Path, default=None, help="also write the tables to this markdown file")
    args = parser.parse_args(argv)
    n_poses = args.poses or (200 if args.quick else 1000)
    compile_kernels()
    sizes = CITIES[:1] if args.quick else CITIES
    lines = ["## City-scale visibility (`python bench/bench_city.py" + (" --quick" if args.quick else "") + "`)", "",
             f"- machine: {os.cpu_count()} cores ({worker_count()} used), {platform.processor() or platform.machine()}, "
             f"load average at start {', '.join(f'{x:.2f}' for x in os.getloadavg())}",
             f"- visibility fast: depth grid every {culling.DEPTH_TEXEL_PX} px, {culling.FINE_STEPS}× finer where the "
             f"surface bends, leaves of {culling.LEAF_SIZE} landmarks, fast mode from {culling.FAST_MIN_LANDMARKS:,} "
             "landmarks", ""]  # fmt: skip
    city_lines, rows = city_rows(sizes, n_poses, with_planning=not args.no_planning)
    lines += city_lines + [""]
    if len(rows) > 1:
        small, large = rows[0], rows[-1]
        growth = large["fast"]["ms"] / small["fast"]["ms"]
        lines.append(f"- fast mode, cost per pose from the {small['size']:.0f} m city to the {large['size']:.0f} m one: "
                     f"×{growth:.2f} (target ≤ ×{TARGET_GROWTH:g}); exact: ×{large['exact']['ms'] / small['exact']['ms']:.1f}")  # fmt: skip
    lines.append(f"- fast mode on the largest city: {rows[-1]['fast']['pps']:,.0f} poses/s (target ≥ {TARGET_POSES_PER_S:,.0f} "
                 f"on 2 cores); worst agreement over the cities: err n_geo {max(r['agree']['geo'] for r in rows):.2%}, "
                 f"err n_lidia {max(r['agree']['lidia'] for r in rows):.2%} (target ≤ {TARGET_ERROR:.0%}), Spearman "
                 f"{min(r['agree']['spearman'] for r in rows):.6f} (target ≥ {TARGET_SPEARMAN})")  # fmt: skip
    lines.append("")
    lines += whole_object_scenes(min(n_poses, 200)) + [""]
    lines.append(f"- peak RSS of the process: {peak_rss_mib():,.0f} MiB")
    text = "\n".join(lines)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
