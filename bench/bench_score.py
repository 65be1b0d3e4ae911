"""Benchmark of :func:`lidia_core.score` and :func:`lidia_core.best_view`; prints markdown tables.

This is not a test: it measures and prints figures that can be pasted into a README.

Usage::

    python bench/bench_score.py           # the full grid (a few minutes on two cores)
    python bench/bench_score.py --quick   # a subset (under a minute)

What is measured
----------------
1. ``score()`` for L landmarks, a mesh of about 10k or 100k+ faces and B poses, with one world-fixed sun:
   poses/s, rays/s, tracemalloc peak and peak RSS of the call, and the ratio of its time to the *raw Embree
   time* of the same rays: :meth:`Scene.run_normalized`, with the same threading (every core), on exactly the
   ray arrays that ``score()`` hands to Embree (captured by wrapping ``Scene.run_normalized`` in this process).
   The raw time is the faster of casting those arrays call by call, each split over the cores, or spreading
   the calls over the thread pool one thread each. ``score()`` also computes the sun mask (L rays), so the raw time includes those; a second ratio uses a
   precomputed (cached) sun mask, as the service does, against the occlusion rays alone. As an independent
   check the rays are rebuilt from their definition (``fov_mask`` + ``np.nonzero``, pairs at distance 0
   dropped, ``Scene.segment_rays``): their count must equal ``ScoreResult.n_rays`` and their ``n_geo`` match.
2. Where the time goes: cProfile of ``score()`` and ``best_view()`` pinned to one core.
3. ``best_view()`` at one position: directions/s and orientations/s (4 rolls per direction: 640 × 480).
4. A straightforward per-pose reference (a Python loop: project, then trimesh's Embree ray intersector for
   occlusion and for the sun) on a few poses: the speed-up of ``score()`` and the agreement of the counts.
5. The graded model's cost: ``score()`` with the landmarks' normals (LIDIA, FIF and graded) against the same
   call without them (LIDIA and FIF), under a world sun, a headlamp, and both (``--graded`` runs this alone).

Timing: ``time.perf_counter``; the Embree scenes and the thread pool are built before timing; short runs are
repeated and the best time is kept (a run that takes over the time budget is run once).
"""

from __future__ import annotations

import argparse
import cProfile
import ctypes
import gc
import math
import os
import platform
import pstats
import resource
import sys
import threading
import time
import tracemalloc
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector

from lidia_core import LandmarkMap, Scene, Spotlight, Sun, best_view, score
from lidia_core.demo import demo_camera, spacecraft_mesh
from lidia_core.fov import fov_mask
from lidia_core.geometry import Camera, camera_centers, look_at_T_cw
from lidia_core.information import pair_trace
from lidia_core.lights import illumination_mask
from lidia_core.quality import CHUNK_PAIRS
from lidia_core.raycast import thread_pool, worker_count
from lidia_core.viewpoint import default_rolls

#: Maximum edge length (metres) handed to ``trimesh.remesh.subdivide_to_size`` for each mesh size.
MESH_MAX_EDGE = {"~10k": 0.3, "~100k+": 0.08}
#: Radius of the sphere the cameras sit on, metres, and the standard deviation of the look-target jitter.
POSE_RADIUS = 14.0
TARGET_JITTER = 1.5
#: Oblique to every face of the (axis-aligned) spacecraft: a sun along an axis grazes four faces of each box, and
#: rays tangent to a face are answered either way by different intersectors (the reference's n_lidia then differed
#: from score()'s in up to 90 % of the poses, by up to 21 landmarks; with this sun they agree everywhere).
SUN = Sun((-1.0, 0.35, -0.25))

#: Targets from the issue.
TARGET_RATIO = 1.5
TARGET_DIRECTIONS_PER_S = 20_000
TARGET_SPEEDUP = 100.0
TARGET_GRADED_RATIO = 1.2
#: Largest batch for which score() is also timed with a cached sun mask.
CACHED_SUN_MAX_POSES = 100
#: Most timed repetitions per measurement of the score() table (within the time budget): sub-millisecond calls
#: need many for a stable best time.
SCORE_MAX_REPS = 200


# ----------------------------------------------------------------------------------------------------------------
# Scenes, landmarks, poses
# ----------------------------------------------------------------------------------------------------------------
def build_mesh(max_edge: float) -> trimesh.Trimesh:
    """The demo spacecraft subdivided until no edge is longer than ``max_edge``.

    Parameters
    ----------
    max_edge : float
        Longest edge allowed, metres.

    Returns
    -------
    trimesh.Trimesh
        The same shape with more, smaller faces.
    """
    base = spacecraft_mesh()
    vertices, faces = trimesh.remesh.subdivide_to_size(base.vertices, base.faces, max_edge=max_edge)
    return trimesh.Trimesh(vertices, faces, process=False)


def sample_landmarks(mesh: trimesh.Trimesh, n: int, seed: int) -> LandmarkMap:
    """``n`` landmarks sampled uniformly on the surface of ``mesh``.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        The surface to sample.
    n : int
        Number of landmarks.
    seed : int
        Seed of the sampler.

    Returns
    -------
    LandmarkMap
        The landmarks, sigma = 1 rad.
    """
    return sample_landmarks_with_normals(mesh, n, seed)[0]


def sample_landmarks_with_normals(mesh: trimesh.Trimesh, n: int, seed: int) -> tuple[LandmarkMap, np.ndarray]:
    """As :func:`sample_landmarks` (the same points), with each landmark's face normal, ``(n, 3) float64``."""
    points, face = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return LandmarkMap(points=np.asarray(points, dtype=np.float64), sigma=1.0), mesh.face_normals[face]


def make_poses(n: int, seed: int) -> np.ndarray:
    """Cameras at random points of a sphere of radius ``POSE_RADIUS``, looking at a jittered centre.

    Parameters
    ----------
    n : int
        Number of poses.
    seed : int
        Seed of the generator.

    Returns
    -------
    numpy.ndarray
        (n, 4, 4) float64 world-to-camera poses ``T_cw``.
    """
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(n, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    targets = rng.normal(scale=TARGET_JITTER, size=(n, 3))
    return look_at_T_cw(POSE_RADIUS * directions, targets)


# ----------------------------------------------------------------------------------------------------------------
# Measurement helpers
# ----------------------------------------------------------------------------------------------------------------
def best_time(fn: Callable[[], object], budget: float, max_reps: int = 9) -> tuple[float, int, object]:
    """Best wall time of repeated calls of ``fn``.

    Parameters
    ----------
    fn : callable
        The work, without arguments.
    budget : float
        Seconds to spend roughly; a first call longer than four budgets is not repeated, otherwise the first
        call is a warm-up and at least three more are timed.
    max_reps : int
        Most timed repetitions after the first call.

    Returns
    -------
    tuple
        (best seconds, number of timed calls, result of the last call).
    """
    t0 = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t0
    if first >= 4 * budget:
        return first, 1, out
    reps = int(min(max_reps, max(3, budget // max(first, 1e-6))))
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), reps, out


def traced_peak(fn: Callable[[], object]) -> int:
    """Peak bytes traced by tracemalloc (NumPy allocations included) during one call of ``fn``."""
    tracemalloc.start()
    tracemalloc.reset_peak()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def _status_kib(field: str) -> int | None:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def reset_peak_rss() -> bool:
    """Reset the kernel's peak-RSS counter of this process (Linux ``clear_refs``); False if unsupported."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def peak_rss_mib() -> float:
    """Peak resident set size since the last :func:`reset_peak_rss` (else since start), MiB."""
    kib = _status_kib("VmHWM")
    if kib is None:
        kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kib / 1024.0


def rss_mib() -> float:
    """Current resident set size, MiB (0 if unknown)."""
    kib = _status_kib("VmRSS")
    return (kib or 0) / 1024.0


def maxrss_mib() -> float:
    """``resource.getrusage(RUSAGE_SELF).ru_maxrss`` (lifetime peak of the process), MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# ----------------------------------------------------------------------------------------------------------------
# The rays score() casts: captured exactly, and reproduced independently
# ----------------------------------------------------------------------------------------------------------------
@contextmanager
def capture_rays() -> Iterator[list[tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """Record every ray array handed to :meth:`Scene.run_normalized` or :meth:`Scene.submit_normalized` inside
    the ``with`` block.

    The method is wrapped on the class for the duration of the block (in this process only; no file changes),
    so whatever path ``score()`` takes to build its rays, the arrays Embree receives are the ones kept.

    Yields
    ------
    list of tuple
        (origins32, directions32, tfar32) per call, in call order.
    """
    original = Scene.run_normalized
    calls: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    lock = threading.Lock()

    def spy(self, origins32, directions32, tfar32, threads=None):
        with lock:
            calls.append((origins32, directions32, tfar32))
        return original(self, origins32, directions32, tfar32, threads=threads)

    original_submit = Scene.submit_normalized

    def spy_submit(self, origins32, directions32, tfar32):
        with lock:
            calls.append((origins32, directions32, tfar32))
        return original_submit(self, origins32, directions32, tfar32)

    Scene.run_normalized = spy
    Scene.submit_normalized = spy_submit
    try:
        yield calls
    finally:
        Scene.run_normalized = original
        Scene.submit_normalized = original_submit


def reproduce_counts(landmarks: LandmarkMap, scene: Scene, camera: Camera, T_cw: np.ndarray) -> tuple[int, np.ndarray]:
    """The occlusion rays of ``score()`` rebuilt from the definition, chunk by chunk, and their per-pose result.

    FoV pairs of each pose (``fov_mask`` + ``np.nonzero``), pairs at distance 0 dropped, then
    ``Scene.segment_rays(landmarks, camera centres)`` in float64, cast with ``Scene.run_normalized``.

    Parameters
    ----------
    landmarks, scene, camera, T_cw
        As for :func:`lidia_core.score`.

    Returns
    -------
    tuple
        (number of rays, (B,) int64 count of unoccluded pairs per pose: ``n_geo``).
    """
    points = landmarks.points
    per_chunk = max(1, CHUNK_PAIRS // len(landmarks))
    n_rays = 0
    n_geo = np.zeros(T_cw.shape[0], dtype=np.int64)
    for a in range(0, T_cw.shape[0], per_chunk):
        T = T_cw[a : a + per_chunk]
        pose_idx, lm_idx = np.nonzero(fov_mask(points, T, camera))
        X = points[lm_idx]
        C = camera_centers(T)[pose_idx]
        away = np.einsum("ij,ij->i", X - C, X - C) > 0
        pose_idx, X, C = pose_idx[away], X[away], C[away]
        occluded = scene.run_normalized(*scene.segment_rays(X, C))
        n_rays += int(occluded.size)
        n_geo[a : a + T.shape[0]] += np.bincount(pose_idx[~occluded], minlength=T.shape[0])
    return n_rays, n_geo


def release_memory() -> None:
    """Hand freed heap memory back to the system (glibc ``malloc_trim``), so the next case's RSS starts clean."""
    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # pragma: no cover - not glibc
        pass


# ----------------------------------------------------------------------------------------------------------------
# 1. score() against raw Embree
# ----------------------------------------------------------------------------------------------------------------
@dataclass
class ScoreRow:
    """One line of the score() table."""

    faces: int
    n_landmarks: int
    n_poses: int
    n_rays: int
    t_score: float
    t_score_cached: float | None
    t_raw: float
    t_raw_occ: float
    reps: int
    traced_mib: float
    peak_rss: float
    rss_before: float
    check: str

    @property
    def ratio(self) -> float:
        return self.t_score / self.t_raw

    @property
    def ratio_cached(self) -> float | None:
        return None if self.t_score_cached is None else self.t_score_cached / self.t_raw_occ


def bench_score_case(
    mesh_faces: int, scene: Scene, landmarks: LandmarkMap, camera: Camera, T: np.ndarray, budget: float
) -> ScoreRow:
    """Time ``score()`` on one (mesh, L, B) case and the raw Embree time of the same rays.

    Parameters
    ----------
    mesh_faces : int
        Face count, for the table.
    scene, landmarks, camera, T
        The case.
    budget : float
        Seconds per timed measurement (see :func:`best_time`).

    Returns
    -------
    ScoreRow
        The figures.
    """
    lights = [SUN]
    cached_mask = illumination_mask(landmarks, scene, SUN)

    def run() -> object:
        return score(landmarks, scene, camera, T, lights)

    def run_cached() -> object:
        return score(landmarks, scene, camera, T, lights, light_masks=lambda _light: cached_mask)

    release_memory()
    rss_before = rss_mib()
    reset_peak_rss()
    t_score, reps, result = best_time(run, budget, SCORE_MAX_REPS)
    peak_rss = peak_rss_mib()
    # The L sun rays are at most 1% of the rays beyond B = 100: the cached-mask variant is timed up to there.
    t_cached = best_time(run_cached, budget, SCORE_MAX_REPS)[0] if T.shape[0] <= CACHED_SUN_MAX_POSES else None
    traced = traced_peak(run) / 2**20

    # The exact arrays score() hands to Embree: the sun mask's (a call with a cached mask casts none of them)
    # and the occlusion rays; then cast alone, with the same threading (threads=None: every core).
    with capture_rays() as sun_calls:
        illumination_mask(landmarks, scene, SUN)
    with capture_rays() as occ_calls:
        captured = run_cached()
    n_captured = sum(c[2].shape[0] for c in occ_calls)

    def raw(calls) -> Callable[[], list[np.ndarray]]:
        return lambda: [scene.run_normalized(*c) for c in calls]

    def raw_spread(calls) -> Callable[[], list[np.ndarray]]:
        return lambda: list(thread_pool().map(lambda c: scene.run_normalized(*c, threads=1), calls))

    # Raw Embree on every core, the faster of two ways: call by call, each split over the cores, or the calls
    # spread over the pool, one thread each (as score() runs its chunks).
    def best(fn) -> float:
        return best_time(fn, budget, SCORE_MAX_REPS)[0]

    t_raw_occ = min(best(raw(occ_calls)), best(raw_spread(occ_calls)))
    t_raw_sun = min(best(raw(sun_calls)), best(raw_spread(sun_calls)))
    occ_calls.clear()
    release_memory()

    # Independent check: the rays rebuilt from the definition (float64 segment_rays) and their n_geo.
    n_rebuilt, n_geo = reproduce_counts(landmarks, scene, camera, T)
    problems = []
    if not (n_rebuilt == n_captured == result.n_rays == captured.n_rays):
        problems.append(f"rays: rebuilt {n_rebuilt:,}, captured {n_captured:,}, n_rays {result.n_rays:,}")
    if not np.array_equal(n_geo, result.n_geo):
        diff = int(np.abs(n_geo - result.n_geo).sum())
        problems.append(f"n_geo differs in {np.count_nonzero(n_geo != result.n_geo)} poses ({diff} pairs)")
    return ScoreRow(
        faces=mesh_faces,
        n_landmarks=len(landmarks),
        n_poses=T.shape[0],
        n_rays=result.n_rays,
        t_score=t_score,
        t_score_cached=t_cached,
        t_raw=t_raw_occ + t_raw_sun,
        t_raw_occ=t_raw_occ,
        reps=reps,
        traced_mib=traced,
        peak_rss=peak_rss,
        rss_before=rss_before,
        check="; ".join(problems) or "ok",
    )


def print_score_table(rows: list[ScoreRow]) -> None:
    """Print the score() table in markdown."""
    print(
        "| faces | L | B | rays (n_rays) | score ms | poses/s | Mrays/s | raw embree ms | ratio | "
        "ratio, cached sun | tracemalloc peak MiB | peak RSS MiB (before) | runs | rays check |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|:---|")
    for r in rows:
        print(
            f"| {r.faces:,} | {r.n_landmarks:,} | {r.n_poses:,} | {r.n_rays:,} | {r.t_score * 1e3:,.1f} | "
            f"{r.n_poses / r.t_score:,.0f} | {r.n_rays / r.t_score / 1e6:.2f} | {r.t_raw * 1e3:,.1f} | "
            f"{r.ratio:.2f} | {'–' if r.ratio_cached is None else f'{r.ratio_cached:.2f}'} | {r.traced_mib:,.1f} | {r.peak_rss:,.0f} ({r.rss_before:,.0f}) | "
            f"{r.reps} | {r.check} |"
        )


# ----------------------------------------------------------------------------------------------------------------
# 2. Where the time goes: cProfile on one core
# ----------------------------------------------------------------------------------------------------------------
@contextmanager
def one_core() -> Iterator[None]:
    """Pin the calling thread to one CPU, so ``worker_count()`` is 1 and lidia runs everything on this thread."""
    if not hasattr(os, "sched_setaffinity"):  # pragma: no cover - not Linux
        yield
        return
    saved = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(saved)})
    try:
        yield
    finally:
        os.sched_setaffinity(0, saved)


def _profile_name(key: tuple[str, int, str]) -> str:
    filename, line, name = key
    if filename == "~":
        return name.replace("<built-in method ", "").replace("<method ", "").rstrip(">")
    return f"{os.path.basename(filename)}:{line}({name})"


def profile_one_core(fn: Callable[[], object], top: int = 10) -> tuple[float, list[tuple[str, float]]]:
    """Wall time and the functions with the most own time (cProfile ``tottime``) of one call, on one core.

    NumPy operators (``+``, ``@``) and ufuncs count in the Python function that uses them; C methods and
    builtins (``take``, ``nonzero``, ``einsum``, ``bincount``, Embree's ``run``) are listed on their own.

    Parameters
    ----------
    fn : callable
        The work, without arguments; timed (best of two unless the first takes over 2 s), then profiled
        (short calls several times, averaged).
    top : int
        Entries listed before "everything else".

    Returns
    -------
    tuple
        (seconds without the profiler, [(function, seconds of own time), ...] ending with everything else).
    """
    with one_core():
        walls = []
        for _ in range(2):
            t0 = time.perf_counter()
            fn()
            walls.append(time.perf_counter() - t0)
            if walls[0] > 2.0:  # long enough that a warm-up run changes nothing
                break
        wall = min(walls)
        # Short calls are profiled several times over (about 0.3 s in all) and averaged.
        n_calls = int(min(50, max(1, 0.3 // max(wall, 1e-6))))
        profiler = cProfile.Profile()
        profiler.enable()
        for _ in range(n_calls):
            fn()
        profiler.disable()
    stats = pstats.Stats(profiler).stats  # key -> (cc, nc, tottime, cumtime, callers)
    own: dict[str, float] = {}
    for key, value in stats.items():
        name = _profile_name(key)
        own[name] = own.get(name, 0.0) + value[2] / n_calls
    ranked = sorted(own.items(), key=lambda kv: -kv[1])
    rest = sum(v for _, v in ranked[top:])
    return wall, ranked[:top] + [("everything else", rest)]


def print_profile(title: str, wall_one: float, entries: list[tuple[str, float]], wall_all: float) -> None:
    """Print a cProfile table (one core) and the all-core time of the same call."""
    total = sum(v for _, v in entries)
    print(
        f"\n{title}: {wall_one * 1e3:,.1f} ms on one core ({total * 1e3:,.1f} ms profiled), "
        f"{wall_all * 1e3:,.1f} ms on {worker_count()} cores\n"
    )
    print("| function (cProfile own time, one core) | ms | share |")
    print("|:---|---:|---:|")
    for name, value in entries:
        print(f"| `{name}` | {value * 1e3:,.1f} | {100 * value / total:.0f}% |")


# ----------------------------------------------------------------------------------------------------------------
# 3. best_view()
# ----------------------------------------------------------------------------------------------------------------
def sweep_position() -> np.ndarray:
    """The camera position of the direction sweep: on the demo ring, radius ``POSE_RADIUS``, 4 m up."""
    return np.array([POSE_RADIUS, 0.0, 4.0])


# ----------------------------------------------------------------------------------------------------------------
# 4. The straightforward per-pose reference
# ----------------------------------------------------------------------------------------------------------------
def reference_score(
    intersector: RayMeshIntersector, landmarks: LandmarkMap, camera: Camera, T_cw: np.ndarray, sun: Sun, eps: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """FIF and LIDIA (trace) counts and FIF per pose, the straightforward way: a Python loop over poses.

    For each pose: project every landmark, keep those with z > 0 inside ``[0, W] × [0, H]``, cast a ray from
    the camera centre to each with trimesh's Embree intersector (first hit, with its location) and call the
    landmark occluded when the hit is closer than its distance minus ``eps``; then cast a ray from each
    unoccluded landmark towards the sun (first hit: shadowed).

    Parameters
    ----------
    intersector : trimesh.ray.ray_pyembree.RayMeshIntersector
        Built on the mesh.
    landmarks, camera, T_cw, sun
        As for :func:`lidia_core.score`.
    eps : float
        Metres of tolerance at the landmark end.

    Returns
    -------
    tuple
        n_geo (B,) int64, n_lidia (B,) int64, fif (B,) float64, and the seconds spent in the intersector.
    """
    points = landmarks.points
    towards_sun = -sun.direction
    n_geo = np.zeros(T_cw.shape[0], dtype=np.int64)
    n_lidia = np.zeros(T_cw.shape[0], dtype=np.int64)
    fif = np.zeros(T_cw.shape[0])
    t_embree = 0.0
    for k, T in enumerate(T_cw):
        R, t = T[:3, :3], T[:3, 3]
        center = -R.T @ t
        Xc = points @ R.T + t
        z = Xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = camera.fx * Xc[:, 0] / z + camera.cx
            v = camera.fy * Xc[:, 1] / z + camera.cy
        in_fov = np.flatnonzero((z > 0) & (u >= 0) & (u <= camera.width) & (v >= 0) & (v <= camera.height))
        X = points[in_fov]
        ray = X - center
        dist = np.linalg.norm(ray, axis=1)
        keep = dist > 0
        X, ray, dist = X[keep], ray[keep], dist[keep]
        origins = np.broadcast_to(center, X.shape)
        t0 = time.perf_counter()
        _, hit_ray, hit_loc = intersector.intersects_id(
            origins, ray / dist[:, None], multiple_hits=False, return_locations=True
        )
        t1 = time.perf_counter()
        hit_dist = np.full(X.shape[0], np.inf)
        hit_dist[hit_ray] = np.linalg.norm(hit_loc - center, axis=1)
        Xg = X[hit_dist >= dist - eps]
        t2 = time.perf_counter()
        shadowed = intersector.intersects_first(Xg + eps * towards_sun, np.broadcast_to(towards_sun, Xg.shape)) != -1
        t_embree += t1 - t0 + time.perf_counter() - t2
        n_geo[k] = Xg.shape[0]
        n_lidia[k] = int(np.count_nonzero(~shadowed))
        fif[k] = float(np.sum(pair_trace(Xg, center, landmarks.sigma)))
    return n_geo, n_lidia, fif, t_embree


# ----------------------------------------------------------------------------------------------------------------
# Main
# ----------------------------------------------------------------------------------------------------------------
# ----------------------------------------------------------------------------------------------------------------
# 5. The graded model against binary LIDIA
# ----------------------------------------------------------------------------------------------------------------
HEADLAMP = Spotlight.from_degrees((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 30.0, frame="camera", intensity=60.0)


def paired_best(fa: Callable[[], object], fb: Callable[[], object], budget: float, max_reps: int = 25):
    """Best times of two calls run alternately (a, b, a, b, …), so that load from elsewhere hits both alike."""
    ta = tb = math.inf
    spent, reps = 0.0, 0
    while reps < max_reps and (reps < 2 or spent < budget):
        t0 = time.perf_counter()
        fa()
        t1 = time.perf_counter()
        fb()
        t2 = time.perf_counter()
        ta, tb = min(ta, t1 - t0), min(tb, t2 - t1)
        spent += t2 - t0
        reps += 1
    return ta, tb, reps


def bench_graded(meshes: dict, camera: Camera, budget: float, cases) -> None:
    """Print the table of section 5: graded (normals given) against binary LIDIA, same poses and lights."""
    from lidia_core.demo import demo_map

    demo = demo_map()
    scenes = [("demo", demo.scene, demo.landmarks, demo.normals)]
    for mesh, scene in meshes.values():
        for n_landmarks in cases:
            landmarks, normals = sample_landmarks_with_normals(mesh, n_landmarks, seed=n_landmarks)
            scenes.append((f"{scene.n_faces:,}", scene, landmarks, normals))
    print("| faces | L | B | lights | LIDIA + FIF ms | with graded ms | ratio | runs |")
    print("|---:|---:|---:|:---|---:|---:|---:|---:|")
    ratios = []
    for label, scene, landmarks, normals in scenes:
        mask = illumination_mask(landmarks, scene, SUN)
        for n_poses in (100, 1000):
            T = make_poses(n_poses, seed=1000 + n_poses)
            for name, lights in (("sun (cached mask)", [SUN]), ("headlamp", [HEADLAMP]),
                                 ("sun (cached) + headlamp", [SUN, HEADLAMP])):  # fmt: skip

                def binary(lm=landmarks, sc=scene, T=T, li=lights, m=mask) -> object:
                    return score(lm, sc, camera, T, li, light_masks=lambda _light: m)

                def graded(lm=landmarks, sc=scene, T=T, li=lights, n=normals, m=mask) -> object:
                    return score(lm, sc, camera, T, li, light_masks=lambda _light: m, normals=n)

                ta, tb, reps = paired_best(binary, graded, budget)
                ratios.append(tb / ta)
                print(
                    f"| {label} | {len(landmarks):,} | {n_poses:,} | {name} | {ta * 1e3:,.1f} | {tb * 1e3:,.1f} | "
                    f"{tb / ta:.2f} | {reps} |"
                )
    print(
        f"\n- graded at most {TARGET_GRADED_RATIO}× binary LIDIA: {sum(r <= TARGET_GRADED_RATIO for r in ratios)}"
        f"/{len(ratios)} cases (ratio {min(ratios):.2f}–{max(ratios):.2f}, median {np.median(ratios):.2f}). "
        "The demo row is the built-in map (its ingest normals); the others use the sampled faces' normals. "
        f"Headlamp: a {np.rad2deg(HEADLAMP.half_angle):g}° spotlight at the optical centre, intensity "
        f"{HEADLAMP.intensity:g}."
    )


def cpu_model() -> str:
    """The CPU model name from /proc/cpuinfo, or the platform's processor string."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def load_average() -> str:
    """The 1, 5 and 15 minute load averages, as text."""
    try:
        return ", ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:  # pragma: no cover
        return "unknown"


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print markdown tables.

    Parameters
    ----------
    argv : list of str, optional
        Command-line arguments (``--quick``).

    Returns
    -------
    int
        Exit status.
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a subset that runs in under a minute")
    parser.add_argument("--graded", action="store_true", help="only section 5, the graded model's cost")
    args = parser.parse_args(argv)
    quick = args.quick
    budget = 0.3 if quick else 1.0
    if quick:
        landmark_counts, batches = (1_000, 10_000), (1, 100)
        ref_counts, ref_poses = (1_000, 10_000), 10
        sweep_counts = (1_000, 10_000)
        stage_cases = [(1_000, 1), (10_000, 100)]
        chunk_cases = [(10_000, 100)]
    else:
        landmark_counts, batches = (1_000, 10_000, 100_000), (1, 100, 1000)
        ref_counts, ref_poses = (1_000, 10_000, 100_000), 20
        sweep_counts = (1_000, 10_000, 100_000)
        stage_cases = [(1_000, 1), (10_000, 100), (10_000, 1000), (100_000, 100)]
        chunk_cases = [(1_000, 1000), (10_000, 100), (100_000, 10)]
    n_directions = 1000
    start = time.perf_counter()
    camera = demo_camera()

    import embreex

    print(f"# LIDIA scoring benchmark{' (--quick)' if quick else ''}\n")
    print(f"- cores: {os.cpu_count()} (os.cpu_count), {worker_count()} usable (lidia worker_count: threads used)")
    print(f"- CPU: {cpu_model()}")
    print(
        f"- Python {platform.python_version()}, NumPy {np.__version__}, trimesh {trimesh.__version__}, "
        f"embreex {getattr(embreex, '__version__', '?')}, {platform.system()} {platform.machine()}"
    )
    print(
        f"- scene: demo spacecraft subdivided (trimesh.remesh.subdivide_to_size); landmarks sampled on its "
        f"surface; cameras on a sphere of radius {POSE_RADIUS:g} m looking at the centre jittered by "
        f"N(0, {TARGET_JITTER:g} m); one sun, travelling along {np.round(SUN.direction, 3).tolist()}; camera {camera.width}×{camera.height}, "
        f"f = {camera.fx:g} px; metric trace"
    )
    print("- times: best of the runs shown (time.perf_counter), after building the Embree scene (Scene.warm())")
    print(f"- load average at start: {load_average()} (other processes share these cores; timings are noisy then)")

    meshes = {}
    for label, edge in MESH_MAX_EDGE.items():
        mesh = build_mesh(edge)
        meshes[label] = (mesh, Scene.from_trimesh(mesh).warm())
    thread_pool()
    # Warm-up: the thread pool's threads and NumPy's first-call paths.
    first_scene = next(iter(meshes.values()))[1]
    warm_landmarks = sample_landmarks(next(iter(meshes.values()))[0], 20_000, seed=0)
    score(warm_landmarks, first_scene, camera, make_poses(200, seed=0), [SUN])
    graded_cases = (1_000, 10_000) if quick else (1_000, 10_000, 100_000)
    if args.graded:
        print("\n## The graded model's cost against binary LIDIA\n")
        bench_graded(meshes, camera, budget, graded_cases)
        return 0

    # 1. score() vs raw Embree
    rows = []
    for mesh, scene in meshes.values():
        for n_landmarks in landmark_counts:
            landmarks = sample_landmarks(mesh, n_landmarks, seed=n_landmarks)
            for n_poses in batches:
                T = make_poses(n_poses, seed=1000 + n_poses)
                rows.append(bench_score_case(scene.n_faces, scene, landmarks, camera, T, budget))
    print("\n## score(): throughput and overhead over raw Embree on the same rays\n")
    print_score_table(rows)
    print(
        "\n- rays (n_rays): camera ↔ landmark occlusion rays, = ScoreResult.n_rays. 'rays check' ok: the arrays "
        "score() handed to Embree (captured) held that many rays, and the rays rebuilt from the definition "
        "(fov_mask + np.nonzero, d > 0, Scene.segment_rays) gave the same count and the same per-pose n_geo."
    )
    print(
        "- raw embree: Scene.run_normalized on the captured arrays, on every core, the faster of two ways: call "
        "by call with each call split over the cores (threads=None), or the calls spread over the thread pool, "
        "one thread each (as score() runs its chunks); plus the L sun-mask rays score() casts; ratio = score / raw. 'ratio, cached sun': score() with a "
        "precomputed sun mask (light_masks=...) / raw time of the occlusion rays alone (timed for "
        f"B <= {CACHED_SUN_MAX_POSES})."
    )
    print(
        "- Mrays/s counts the occlusion rays only. tracemalloc peak: one extra call, traced. Peak RSS: VmHWM of "
        "the process during the timed calls (reset before), with the RSS just before them in brackets."
    )

    # 2. where the time goes
    print("\n## Where score() spends its time (cProfile, one core)\n")
    print(
        "The call runs pinned to one CPU (worker_count() = 1: every chunk and every ray on the calling thread), "
        "so cProfile sees all of it. Own time per function; NumPy operators count in the function using them."
    )
    big_label = list(meshes)[-1]
    big_mesh, big_scene = meshes[big_label]
    for n_landmarks, n_poses in stage_cases:
        landmarks = sample_landmarks(big_mesh, n_landmarks, seed=n_landmarks)
        T = make_poses(n_poses, seed=1000 + n_poses)

        def run_case(lm=landmarks, T=T) -> object:
            return score(lm, big_scene, camera, T, [SUN])

        wall_one, entries = profile_one_core(run_case)
        wall_all = best_time(run_case, budget)[0]
        title = f"score(), {big_scene.n_faces:,} faces, L = {n_landmarks:,}, B = {n_poses:,}"
        print_profile(title, wall_one, entries, wall_all)

    # score()'s public chunk_pairs parameter: a batch that fits one chunk runs its NumPy stages on one thread.
    print("\n### score() and its chunk_pairs parameter\n")
    print("| faces | L | B | chunk_pairs | chunks | score ms | vs default |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for n_landmarks, n_poses in chunk_cases:
        landmarks = sample_landmarks(big_mesh, n_landmarks, seed=n_landmarks)
        T = make_poses(n_poses, seed=1000 + n_poses)
        base = None
        for chunk_pairs in (CHUNK_PAIRS, CHUNK_PAIRS * 4, CHUNK_PAIRS // 4):
            t, _, _ = best_time(
                lambda lm=landmarks, T=T, cp=chunk_pairs: score(lm, big_scene, camera, T, [SUN], chunk_pairs=cp), budget
            )
            base = base or t
            n_chunks = math.ceil(n_poses / max(1, chunk_pairs // n_landmarks))
            print(
                f"| {big_scene.n_faces:,} | {n_landmarks:,} | {n_poses:,} | {chunk_pairs:,}"
                f"{' (default)' if chunk_pairs == CHUNK_PAIRS else ''} | {n_chunks} | {t * 1e3:,.1f} | {base / t:.2f}× |"
            )

    # 3. best_view()
    print(f"\n## best_view(): direction sweep at one position {tuple(float(x) for x in sweep_position())} m\n")
    rolls = default_rolls(camera)
    print("| faces | L | visible G | directions | orientations | ms | directions/s | orientations/s | runs |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    sweep = {}
    for label, (mesh, scene) in meshes.items():
        for n_landmarks in sweep_counts:
            landmarks = sample_landmarks(mesh, n_landmarks, seed=n_landmarks)

            def run_sweep(lm=landmarks, sc=scene) -> object:
                return best_view(lm, sc, camera, sweep_position(), [SUN], n_directions=n_directions)

            t, reps, result = best_time(run_sweep, budget)
            visible = int(
                np.count_nonzero(
                    ~scene.occluded_segments(
                        landmarks.points, np.broadcast_to(sweep_position(), landmarks.points.shape)
                    )
                )
            )
            n_orient = n_directions * rolls.shape[0]
            sweep[(label, n_landmarks)] = n_directions / t
            print(
                f"| {scene.n_faces:,} | {n_landmarks:,} | {visible:,} | {n_directions:,} | {n_orient:,} | "
                f"{t * 1e3:,.1f} | {n_directions / t:,.0f} | {n_orient / t:,.0f} | {reps} |"
            )
    stage_lm = sample_landmarks(big_mesh, 10_000, seed=10_000)

    def run_stage_sweep() -> object:
        return best_view(stage_lm, big_scene, camera, sweep_position(), [SUN], n_directions=n_directions)

    wall_one, entries = profile_one_core(run_stage_sweep)
    wall_all = best_time(run_stage_sweep, budget)[0]
    title = (
        f"best_view(), {big_scene.n_faces:,} faces, L = 10,000, {n_directions:,} directions × {rolls.shape[0]} rolls"
    )
    print_profile(title, wall_one, entries, wall_all)

    # 4. reference
    print(f"\n## score() against a straightforward per-pose reference ({ref_poses} poses)\n")
    print(
        "Reference: a Python loop over poses; project, then trimesh.ray.ray_pyembree.RayMeshIntersector "
        "(intersects_id, first hit with location) camera → landmark, occluded if the hit is nearer than "
        "d − ε; then intersects_first landmark → sun for the unoccluded ones. 'ceiling': the reference's time "
        "over the raw Embree time per pose of score()'s own rays (B = 1000 row of the first table), the most any "
        "method casting one ray per field-of-view pair could gain.\n"
    )
    score_per_pose_b1000 = {(r.faces, r.n_landmarks): r.t_score / r.n_poses for r in rows if r.n_poses == 1000}
    raw_per_pose_b1000 = {(r.faces, r.n_landmarks): r.t_raw / r.n_poses for r in rows if r.n_poses == 1000}
    print(
        "| faces | L | reference ms/pose | score ms/pose, same poses | speed-up | score ms/pose at B = 1000 | "
        "speed-up | ceiling | reference in Embree | n_geo equal | n_geo within 1% | n_lidia equal | n_lidia within 1% | "
        "max FIF rel. diff |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    speedups = []
    for mesh, scene in meshes.values():
        intersector = RayMeshIntersector(mesh)
        intersector.intersects_first(np.zeros((1, 3)), np.ones((1, 3)))  # builds its Embree scene
        for n_landmarks in ref_counts:
            landmarks = sample_landmarks(mesh, n_landmarks, seed=n_landmarks)
            T = make_poses(ref_poses, seed=77)
            t0 = time.perf_counter()
            ref_geo, ref_lidia, ref_fif, t_ref_embree = reference_score(
                intersector, landmarks, camera, T, SUN, scene.surface_epsilon
            )
            t_ref = (time.perf_counter() - t0) / ref_poses
            t_score, _, res = best_time(lambda lm=landmarks, sc=scene, T=T: score(lm, sc, camera, T, [SUN]), budget)
            t_score /= ref_poses
            speedups.append(t_ref / t_score)
            b1000 = score_per_pose_b1000.get((scene.n_faces, n_landmarks))
            b1000_txt = f"{b1000 * 1e3:.3f} | {t_ref / b1000:,.0f}×" if b1000 else "– | –"
            raw1000 = raw_per_pose_b1000.get((scene.n_faces, n_landmarks))
            b1000_txt += f" | {t_ref / raw1000:,.0f}×" if raw1000 else " | –"
            if b1000:
                speedups[-1] = max(speedups[-1], t_ref / b1000)
            equal = np.mean(ref_geo == res.n_geo)
            close = np.mean(np.abs(ref_geo - res.n_geo) <= 0.01 * np.maximum(res.n_geo, 1))
            lidia_equal = np.mean(ref_lidia == res.n_lidia)
            lidia_close = np.mean(np.abs(ref_lidia - res.n_lidia) <= 0.01 * np.maximum(res.n_lidia, 1))
            fif_diff = float(np.max(np.abs(ref_fif - res.fif) / np.maximum(np.abs(res.fif), 1e-300)))
            print(
                f"| {scene.n_faces:,} | {n_landmarks:,} | {t_ref * 1e3:,.2f} | {t_score * 1e3:.3f} | "
                f"{t_ref / t_score:,.0f}× | {b1000_txt} | {t_ref_embree / (t_ref * ref_poses):.0%} | "
                f"{equal:.0%} | {close:.0%} | {lidia_equal:.0%} | {lidia_close:.0%} | {fif_diff:.1e} |"
            )

    # 5. graded
    print("\n## The graded model's cost against binary LIDIA\n")
    bench_graded(meshes, camera, budget, graded_cases)

    # Targets
    print("\n## Targets\n")
    ratios = [r.ratio for r in rows]
    ratios_cached = [r.ratio_cached for r in rows if r.ratio_cached is not None]
    met = sum(x <= TARGET_RATIO for x in ratios)
    met_cached = sum(x <= TARGET_RATIO for x in ratios_cached)
    print(
        f"- score() within {TARGET_RATIO}× of raw Embree on the same rays: {met}/{len(rows)} cases "
        f"(ratio {min(ratios):.2f}–{max(ratios):.2f}); with a cached sun mask {met_cached}/{len(ratios_cached)} "
        f"({min(ratios_cached):.2f}–{max(ratios_cached):.2f})"
    )
    at_10k = {k: v for k, v in sweep.items() if k[1] == 10_000}
    print(
        f"- best_view() ≥ {TARGET_DIRECTIONS_PER_S:,} directions/s at L = 10k: "
        + ", ".join(
            f"{label} faces {v:,.0f}/s ({'met' if v >= TARGET_DIRECTIONS_PER_S else 'missed'})"
            for (label, _), v in at_10k.items()
        )
    )
    print(
        f"- ≥ {TARGET_SPEEDUP:.0f}× the per-pose reference: best speed-up per case {min(speedups):,.0f}×–"
        f"{max(speedups):,.0f}× (met in "
        f"{sum(s >= TARGET_SPEEDUP for s in speedups)}/{len(speedups)} cases)"
    )
    print(
        f"\nresource.getrusage max RSS of the whole run: {maxrss_mib():,.0f} MiB; wall time {time.perf_counter() - start:,.0f} s; load average at the end {load_average()} "
        "(the lifetime peak includes this script's own reproduced ray arrays: 28 bytes a ray)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
