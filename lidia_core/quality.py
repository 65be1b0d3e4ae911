"""Localization-quality prediction for batches of poses: LIDIA (eq. 27–28) and its geometric baseline FIF.

Frames and units: poses are world-to-camera ``T_cw`` (B, 4, 4) float64; world frame, metres, radians.

For each pose the sets of the paper are built as masks over the map:

- P_FoV (eq. 20): positive depth and a projection inside the closed image domain ``[0, W] × [0, H]``; tested as
  four half-spaces ``n·(X − C) ≥ 0`` whose normals are rows of ``K·R_cw`` (no division, exact at the edges);
- P_¬occ (eq. 19): the segment camera ↔ landmark does not hit the mesh (one ray per FoV landmark and pose);
- P_geo = P_FoV ∩ P_¬occ (eq. 21), the set FIF sums over;
- P_LIDIA = P_geo ∩ ⋃ P_illum(ℓ) (eq. 27), with world-fixed masks computed once per light (cacheable) and
  camera-mounted lights tested only on the P_geo landmarks that no world light reaches (for the graded model, also
  on those whose camera-facing side faces the light, as it needs each light's own irradiance). A spotlight at
  the optical centre (a headlamp) needs no ray at all on P_geo: its segment is the viewing segment.

The quality is a scalar metric of the summed per-landmark FIM (eq. 14, 28). With the landmarks' normals, the
graded model of :mod:`lidia_core.photometry` weights each P_geo landmark's FIM as well; the world lights'
irradiance and its detectability are tabulated once per call for both sides of each landmark's surface, so a
pair only looks up the side its camera sees.

Work is done in chunks of pose–landmark pairs (bounded memory; a chunk spans whole poses, or part of one pose's
landmarks for a large map). No Python loop runs over landmarks or poses. Two paths compute the same:

- the compiled one (:mod:`lidia_core.kernels`), for world-fixed lights and headlamps under every metric: one
  kernel finds a chunk's field-of-view pairs and writes their rays, Embree casts them, a second kernel sums the
  information. None of it holds the interpreter, so each chunk is a task on the pool, one per core at a time;
- the NumPy one, for camera-mounted lights away from the optical centre (they cast rays of their own per pair):
  a pipeline in which Embree answers two chunks' rays on every core while the calling thread finishes the oldest
  chunk in NumPy.
"""

from __future__ import annotations

import itertools
import threading
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from lidia_core import culling, kernels
from lidia_core.errors import InvalidInput
from lidia_core.geometry import Camera, camera_centers, frozen, validate_poses_T_cw
from lidia_core.information import (
    check_metric,
    check_perturbation,
    fim_metric,
    summed_fim_by_pose,
    trace_from_offsets,
)
from lidia_core.landmarks import LandmarkMap
from lidia_core.lights import (
    Light,
    Spotlight,
    Sun,
    check_lighting,
    check_lights,
    illumination_mask,
    lit_by_mounted_light,
    mounted_light_in_world,
    normalized_points,
    ordered_illumination_mask,
    reaches_seen_side,
    shadow_length,
    world_lit_sides,
)
from lidia_core.photometry import (
    GradedParams,
    detect_coefficients,
    detectability,
    facing_light,
    graded_inputs,
    irradiance_from_facing,
    view_coefficients,
    view_weight,
    world_irradiance_table,
)
from lidia_core.raycast import Scene, thread_pool, worker_count

#: A function returning the (L,) bool illumination mask of a world-fixed light; the service passes a cached one.
MaskProvider = Callable[[Light], np.ndarray]

#: Default bound on (pose, landmark) pairs held at once per chunk.
CHUNK_PAIRS = 1 << 18

#: Chunks whose rays are queued for Embree while the calling thread finishes an older one.
PIPELINE_DEPTH = 2

#: Smallest chunk the planner cuts work into (pairs) when it splits a batch for the pipeline.
MIN_CHUNK_PAIRS = 1 << 15

#: Whether scoring takes the compiled path (:mod:`lidia_core.kernels`) where it applies; the NumPy path computes
#: the same and covers every case (tests compare the two).
USE_KERNELS = True

#: Cells of the bool block :func:`_ids_by_pose` marks each pose's landmarks in (about 4 MiB).
_ID_BLOCK = 1 << 22

#: Smallest chunk of the compiled path, which runs whole chunks as tasks on the pool (two per core).
MIN_TASK_PAIRS = 1 << 12


@dataclass(frozen=True, eq=False)
class ScoreResult:
    """Per-pose predictions, in request order.

    lidia, fif            : (B,) float64, Q(P_LIDIA) and Q(P_geo) under ``metric``
    graded                : (B,) float64, the graded photometric model, or None without normals
    n_fov, n_geo, n_lidia : (B,) int64, |P_FoV|, |P_geo|, |P_LIDIA|
    lidia_ids             : per pose, the (n_lidia,) int64 landmark ids of P_LIDIA, or None if not requested
    occlusion_modelled    : False when there was no mesh (no occlusion, no cast shadows)
    n_rays                : segment tests cast (occlusion plus camera-mounted lights)
    lighting              : the lighting rule applied: "side" (the side-aware rule of
                            :func:`lidia_core.lights.reaches_seen_side`) or "paper"; "paper" where "side" was asked
                            for but the landmarks have no normals (a map without a mesh): no side is known
    inside_mesh           : (B,) bool, whether each camera centre lies inside a closed part of the mesh
                            (:meth:`lidia_core.raycast.Scene.inside_closed`): such a pose sees the inside of a
                            body and its numbers mean nothing; all False without a mesh (None only when built
                            by hand)
    """

    lidia: np.ndarray
    fif: np.ndarray
    graded: np.ndarray | None
    n_fov: np.ndarray
    n_geo: np.ndarray
    n_lidia: np.ndarray
    lidia_ids: list[np.ndarray] | None
    metric: str
    perturbation: str
    occlusion_modelled: bool
    n_rays: int
    lighting: str = "paper"
    inside_mesh: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.lidia.shape[0])


def fov_normals(T_cw: np.ndarray, camera: Camera) -> np.ndarray:
    """Normals of the four half-spaces bounding each pose's field of view, in world axes.

    A world point X is in P_FoV exactly when ``n_k · (X − C) >= 0`` for k = 0…3 and X ≠ C: the rows are
    u >= 0, u <= W, v >= 0, v <= H (multiplied through by the depth z), and the first two imply z > 0 (W > 0).

    T_cw    : (B, 4, 4) float64
    returns : (B, 4, 3) float64
    """
    R = T_cw[:, :3, :3]
    r1, r2, r3 = R[:, 0], R[:, 1], R[:, 2]
    return np.stack(
        [
            camera.fx * r1 + camera.cx * r3,
            (camera.width - camera.cx) * r3 - camera.fx * r1,
            camera.fy * r2 + camera.cy * r3,
            (camera.height - camera.cy) * r3 - camera.fy * r2,
        ],
        axis=1,
    )


def _min_over_planes(S: np.ndarray) -> np.ndarray:
    """Element-wise minimum of ``S[0..3]``; S : (4, B, L) → (B, L)."""
    m = np.minimum(S[0], S[1])
    np.minimum(m, S[2], out=m)
    np.minimum(m, S[3], out=m)
    return m


def fov_mask(points: np.ndarray, T_cw: np.ndarray, camera: Camera) -> np.ndarray:
    """P_FoV of eq. (20) for each pose, in float64, with the very arithmetic :func:`score` uses
    (:func:`lidia_core.kernels.fov_mask`), so the two agree on points on the image border.

    points  : (L, 3) float64, world
    T_cw    : (B, 4, 4) float64
    returns : (B, L) bool; a landmark at the camera centre itself counts as inside (callers drop those with
              d² < ``kernels.MIN_SQ_DISTANCE``)
    """
    points = np.ascontiguousarray(points, dtype=np.float64)
    T_cw = np.ascontiguousarray(T_cw, dtype=np.float64)
    out = np.empty((T_cw.shape[0], points.shape[0]), dtype=bool)
    kernels.fov_mask(points, T_cw, camera.intrinsics, out)
    return out


def fov_mask_relative32(offsets32: np.ndarray, T_cw: np.ndarray, camera: Camera) -> np.ndarray:
    """P_FoV for poses sharing one camera centre, in float32: the fast path of orientation sweeps.

    offsets32 : (L, 3) float32, X − C for the common centre C
    returns   : (B, L) bool; may differ from :func:`fov_mask` only within ~1e-6 rad of the image border
    """
    normals = np.ascontiguousarray(fov_normals(T_cw, camera).transpose(1, 0, 2), dtype=np.float32).reshape(-1, 3)
    S = (normals @ offsets32.T).reshape(4, T_cw.shape[0], offsets32.shape[0])
    return _min_over_planes(S) >= 0


@dataclass(eq=False, slots=True)
class _Job:
    points: np.ndarray
    ids: np.ndarray
    sigma: float
    scene: Scene | None
    camera: Camera
    points32: np.ndarray | None
    #: (2L,) bool: ⋃ P_illum of the world lights per landmark and side (``2l`` as stored, ``2l + 1`` flipped;
    #: both alike under the paper's rule), :func:`lidia_core.lights.world_lit_sides`
    lit_world: np.ndarray
    mounted: tuple[Light, ...]
    shadow_len: float
    metric: str
    perturbation: str
    include_ids: bool
    normals: np.ndarray | None = None
    graded: GradedParams | None = None
    #: (2L,) float64: world lights' irradiance per landmark and side (``2l`` as stored, ``2l + 1`` flipped)
    world_irradiance: np.ndarray | None = None
    #: (2L,) float64: d(E) of that, when no camera-mounted light adds to it
    world_detectability: np.ndarray | None = None
    #: (L,) float64: ‖X‖² of each landmark (the trace under the world perturbation)
    sq_norms: np.ndarray | None = None
    #: σ⁻² (infinite when σ² underflows)
    inv_sigma2: float = 1.0
    #: fx, fy, cx, cy, width, height of the camera, (6,) float64
    intrinsics: np.ndarray = field(default_factory=lambda: np.zeros(6))
    #: the scene's normalised frame (its centre and diameter), (4,) float64
    frame: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))
    #: the surface epsilon in the scene's normalised frame
    eps32: np.float32 = np.float32(0.0)
    #: whether :func:`_score_chunk_fused` applies (the camera-mounted lights are all headlamps)
    fused: bool = False
    #: the headlamps among the mounted lights, with their half-angles' cosines and intensities
    lamps: tuple[Light, ...] = ()
    lamp_cos: np.ndarray = field(default_factory=lambda: np.zeros(0))
    lamp_intensity: np.ndarray = field(default_factory=lambda: np.zeros(0))
    #: the lighting rule applied ("side" needs the normals)
    lighting: str = "paper"
    #: logistic_coefficients of the graded model's two curves
    detect_curve: np.ndarray = field(default_factory=lambda: np.zeros(0))
    view_curve: np.ndarray = field(default_factory=lambda: np.zeros(0))
    #: the fast visibility mode's landmark tree (:mod:`lidia_core.culling`), or None in the exact mode
    tree: culling.LandmarkTree | None = None
    #: the fast mode's margin behind the depth grid, metres
    depth_margin: float = 0.0


def _inv_square(sigma: float) -> float:
    """σ⁻² in floating point (finite: a map's σ is at least ``SIGMA_MIN``; inf past float64's range, as NumPy
    would give, should that ever change)."""
    sq = float(sigma) * float(sigma)  # inf on overflow (unlike ``**``), 0 on underflow
    return 1.0 / sq if sq > 0.0 else float("inf")


def _is_headlamp(light: Light) -> bool:
    """A camera-mounted spotlight at the optical centre: its segment to a P_geo landmark is the viewing one."""
    return isinstance(light, Spotlight) and light.frame == "camera" and not np.any(light.position)


_NO_RAYS = np.zeros((0, 3), dtype=np.float32)
_NO_POINTS32 = frozen(_NO_RAYS)  # read-only, as a map's normalised points are (one compiled signature)


def _prepare_chunk(job: _Job, T_cw: np.ndarray, l0: int, l1: int, here: bool = False):
    """The field-of-view pairs of a chunk (poses T_cw, landmarks l0:l1), their occlusion query already running
    on the pool (``here``: already answered, on this thread).

    Pairs come pose-major, as ``np.nonzero(fov_mask(...))`` gives them; a landmark at a camera centre is dropped.
    Returns the pairs' pose and landmark indices, |P_FoV| per pose, the camera centres, a function giving the
    occlusion answers (or None without a mesh), and the rays cast for the fast mode's depth grids.
    """
    if job.tree is not None:
        return _prepare_culled_chunk(job, T_cw, here)
    n = T_cw.shape[0]
    size = n * (l1 - l0)
    pose_idx, lm_idx = np.empty(size, np.int64), np.empty(size, np.int64)
    centers, n_fov = np.empty((n, 3)), np.empty(n, np.int64)
    scene = job.scene
    if scene is not None:
        origins, directions = np.empty((size, 3), np.float32), np.empty((size, 3), np.float32)
        tfar, points32 = np.empty(size, np.float32), job.points32
    else:
        origins = directions = _NO_RAYS
        tfar, points32 = _NO_RAYS[:, 0], _NO_POINTS32
    k = kernels.fov_pairs(job.points, l0, l1, T_cw, job.intrinsics, job.frame, points32, job.eps32,
                          scene is not None, centers, pose_idx, lm_idx, origins, directions, tfar, n_fov)  # fmt: skip
    occluded = _occlusion_query(scene, origins, directions, tfar, k, here)
    return pose_idx[:k], lm_idx[:k], n_fov, centers, occluded, 0


def _occlusion_query(scene: Scene | None, origins, directions, tfar, k: int, here: bool):
    """A function giving Embree's answers for the first ``k`` rays (None without a mesh): cast now on this thread
    (``here``), or started on the pool."""
    if scene is None:
        return None
    if here:
        hit = scene.run_normalized(origins[:k], directions[:k], tfar[:k], threads=1)
        return lambda: hit
    return scene.submit_normalized(origins[:k], directions[:k], tfar[:k])


_NO_DEPTH = np.zeros((1, 2, 2), dtype=np.float32)
_NO_TEXELS = np.full((1, 1, 1), -1, dtype=np.int64)
_NO_FINE = np.zeros((0, 2, 2), dtype=np.float32)  # one cell per texel

#: Pairs per pose first made room for in the fast mode (grown as needed).
_CULLED_PAIRS_PER_POSE = 4096


def _prepare_culled_chunk(job: _Job, T_cw: np.ndarray, here: bool):
    """:func:`_prepare_chunk` in the fast visibility mode: the field-of-view pairs of poses ``T_cw`` over the whole
    map that the depth grid and the landmark tree do not rule out (:func:`lidia_core.kernels.culled_pairs`)."""
    n = T_cw.shape[0]
    scene, tree = job.scene, job.tree
    centers, n_fov = np.empty((n, 3)), np.zeros(n, np.int64)
    with_rays = scene is not None
    if with_rays:
        grids = culling.depth_grids(scene, T_cw, job.camera, threads=1)
        depth, texel_ref, fine, n_depth_rays = grids.depth, grids.texel_ref, grids.fine, grids.n_rays
        points32 = job.points32
    else:
        depth, texel_ref, fine, n_depth_rays = _NO_DEPTH, _NO_TEXELS, _NO_FINE, 0
        points32 = _NO_POINTS32
    hs, ws = depth.shape[1:]
    capacity = n * _CULLED_PAIRS_PER_POSE
    pose_idx, lm_idx = np.empty(capacity, np.int64), np.empty(capacity, np.int64)
    ray_rows = capacity if with_rays else 0
    origins, directions = np.empty((ray_rows, 3), np.float32), np.empty((ray_rows, 3), np.float32)
    tfar = np.empty(ray_rows, np.float32)
    b, k = 0, 0
    while True:
        b, k = kernels.culled_pairs(job.points, tree.lo, tree.hi, tree.leaf_size, tree.n_levels, T_cw, b,
                                    job.intrinsics, job.frame, points32, job.eps32, with_rays, with_rays, depth, ws, hs,
                                    texel_ref, fine, culling.BEND_TOLERANCE, culling.DEPTH_MARGIN_REL, job.depth_margin, centers, pose_idx, lm_idx, origins,
                                    directions, tfar, n_fov, k)  # fmt: skip
        if b == n:
            break
        capacity *= 2  # pose b did not fit: room for more, and on from it
        pose_idx, lm_idx = _grown(pose_idx, k, capacity), _grown(lm_idx, k, capacity)
        if with_rays:
            origins, directions, tfar = (_grown(a, k, capacity) for a in (origins, directions, tfar))
    occluded = _occlusion_query(scene if with_rays else None, origins, directions, tfar, k, here)
    return pose_idx[:k], lm_idx[:k], n_fov, centers, occluded, n_depth_rays


def _grown(array: np.ndarray, keep: int, rows: int) -> np.ndarray:
    """A larger array with ``rows`` rows that starts with the first ``keep`` rows of ``array``."""
    out = np.empty((rows, *array.shape[1:]), dtype=array.dtype)
    out[:keep] = array[:keep]
    return out


def _culled_plan(n_poses: int, n_landmarks: int, workers: int) -> list[tuple[int, int, int, int]]:
    """Chunks of whole poses for the fast mode (each pose's pairs are few): at least two per core, at most 32
    poses each."""
    per = max(1, min(32, -(-n_poses // (2 * workers))))
    return [(a, min(a + per, n_poses), 0, n_landmarks) for a in range(0, n_poses, per)]


def _chunk_plan(
    n_poses: int, n_landmarks: int, chunk_pairs: int, min_pairs: int = MIN_CHUNK_PAIRS, parts: int = 4
) -> list[tuple[int, int, int, int]]:
    """Chunks ``(pose a, pose b, landmark l0, landmark l1)`` of at most ``chunk_pairs`` pairs each.

    Work of ``k · min_pairs`` pairs or more is cut into at least ``min(k, parts)`` chunks, so that the pipeline
    (or the pool) has something to overlap even for one pose against a large map; chunks span whole poses when
    a pose fits. A pose split over several chunks gives each a contiguous range of the spatially ordered map: a
    region of the object. The ranges may differ in how much of them is in view, but each core then walks only
    its region's part of Embree's tree, and that is faster (measured) than balanced, interleaved ranges.
    """
    total = n_poses * n_landmarks
    if n_poses and total < 2 * min_pairs and total <= chunk_pairs:  # one chunk (the general rule's answer too)
        return [(0, n_poses, 0, n_landmarks)]
    n_chunks = max(1, -(-total // max(1, int(chunk_pairs))), min(parts, total // min_pairs))
    size = max(1, -(-total // n_chunks))  # chunks of equal size, so that the pool's threads finish together
    if size >= n_landmarks:
        per = size // n_landmarks
        return [(a, min(a + per, n_poses), 0, n_landmarks) for a in range(0, n_poses, per)]
    return [(b, b + 1, l0, min(l0 + size, n_landmarks)) for b in range(n_poses) for l0 in range(0, n_landmarks, size)]


def _in_cone(along: np.ndarray, d: np.ndarray, cos_half_angle: float) -> np.ndarray:
    """Eq. (23) from ``along = (X − P)·a`` and ``d = ‖X − P‖``: ``along ≥ cos θ · d``; every point when θ = π."""
    if cos_half_angle <= -1.0:
        return np.ones(along.shape, dtype=bool)
    return along >= cos_half_angle * d


def _score_chunk(job: _Job, T_cw: np.ndarray, prepared) -> dict:
    if job.fused:
        return _score_chunk_fused(job, T_cw, prepared)
    n = T_cw.shape[0]
    pose_idx, lm_idx, n_fov, centers, occluded, n_depth_rays = prepared
    n_rays = n_depth_rays
    if occluded is not None:
        n_rays += int(lm_idx.size)
        visible = np.flatnonzero(~occluded())
        geo_lm, geo_pose = np.take(lm_idx, visible), np.take(pose_idx, visible)
    else:
        geo_lm, geo_pose = lm_idx, pose_idx
    X = np.take(job.points, geo_lm, axis=0)
    v = X - np.take(centers, geo_pose, axis=0)  # X − C, pair by pair
    d2 = np.einsum("ij,ij->i", v, v)  # >= MIN_SQ_DISTANCE: _prepare_chunk dropped those at a camera centre
    graded_weights = None
    side = 2 * geo_lm
    if job.graded is not None:
        nv = np.einsum("ij,ij->i", np.take(job.normals, geo_lm, axis=0), v)  # n·(X − C) > 0: seen from behind
        back = nv > 0
        cos_view = np.abs(nv)
        cos_view /= np.sqrt(d2)
        side += back
    lit = np.take(job.lit_world, side)
    if job.graded is not None:
        if not job.mounted:
            detect = np.take(job.world_detectability, side)
        else:
            irradiance = np.take(job.world_irradiance, side)
    for light in job.mounted:
        directions, positions = mounted_light_in_world(light, T_cw)
        if _is_headlamp(light):
            # A lamp at the optical centre: light → landmark is the viewing segment (free on P_geo), r = d, and
            # the face turned to the camera is turned to the lamp (cos θ_inc = cos θ_view). No ray, no temporaries.
            if job.graded is None:  # binary LIDIA needs only the pairs no light reaches yet
                pending = np.flatnonzero(~lit)
                along = np.einsum("ij,ij->i", v[pending], np.take(directions, geo_pose[pending], axis=0))
                lit[pending[_in_cone(along, np.sqrt(d2[pending]), light.cos_half_angle)]] = True
            else:
                along = np.einsum("ij,ij->i", v, np.take(directions, geo_pose, axis=0))
                inside = _in_cone(along, np.sqrt(d2), light.cos_half_angle)
                lit |= inside
                irradiance += np.where(inside, light.intensity * cos_view / d2, 0.0)
            continue
        directions = np.take(directions, geo_pose, axis=0)
        positions = None if positions is None else np.take(positions, geo_pose, axis=0)
        if job.graded is None:
            # Binary LIDIA needs only the pairs no light reaches yet.
            pending = np.flatnonzero(~lit)
        else:
            # The graded model also needs this light's irradiance wherever it falls on the visible face (the
            # stored normal turned towards the camera).
            sign = np.where(back, -1.0, 1.0)
            normal_facing = sign * facing_light(np.take(job.normals, geo_lm, axis=0), X, directions, positions)
            if job.lighting == "side":  # it lights nothing unless it reaches the side the camera sees
                reach = 1.0 if positions is None else np.linalg.norm(positions - X, axis=1)
                pending = np.flatnonzero(reaches_seen_side(normal_facing, reach))
            else:
                pending = np.flatnonzero(~lit | (normal_facing > 0))
        if pending.size == 0:
            continue
        got, cast = lit_by_mounted_light(
            X[pending], light, directions[pending], None if positions is None else positions[pending],
            job.scene, job.shadow_len, viewing_segment_free=True,
        )  # fmt: skip
        hit = pending[got]
        lit[hit] = True
        n_rays += cast
        if job.graded is not None:
            irradiance[hit] += irradiance_from_facing(
                light, normal_facing[hit], X[hit], None if positions is None else positions[hit]
            )
    if job.graded is not None:
        if job.mounted:
            detect = detectability(irradiance, job.graded)
        graded_weights = detect * view_weight(cos_view, job.graded)
    lidia_sel = np.flatnonzero(lit)

    n_geo = np.bincount(geo_pose, minlength=n)
    n_lidia = np.bincount(geo_pose[lidia_sel], minlength=n)
    # Sums per pose: of the FIM's trace under "trace" (additive), else of the 6 × 6 FIMs (the metric comes last).
    graded = None
    if job.metric == "trace":
        info = trace_from_offsets(X, v, d2, job.sigma, job.perturbation, np.take(job.sq_norms, geo_lm), positive=True)
        fif = np.bincount(geo_pose, weights=info, minlength=n)
        lidia = np.bincount(geo_pose[lidia_sel], weights=info[lidia_sel], minlength=n)
        if graded_weights is not None:
            graded = np.bincount(geo_pose, weights=info * graded_weights, minlength=n)
    else:
        # Summed about each camera centre (lever arms X − C; see lidia_core.information), both perturbations.
        C = X - v
        fif = summed_fim_by_pose(X, C, geo_pose, n, job.sigma, "camera")
        lidia = summed_fim_by_pose(X[lidia_sel], C[lidia_sel], geo_pose[lidia_sel], n, job.sigma, "camera")
        if graded_weights is not None:
            graded = summed_fim_by_pose(X, C, geo_pose, n, job.sigma, "camera", graded_weights)
    index = geo_lm[lidia_sel] if job.include_ids else None  # P_LIDIA, pose-major, indices into job.points
    return {
        "lidia": lidia,
        "fif": fif,
        "graded": graded,
        "n_fov": n_fov,
        "n_geo": n_geo,
        "n_lidia": n_lidia,
        "index": index,
        "n_rays": n_rays,
    }


_EMPTY_BOOL = np.zeros(0, dtype=bool)
_EMPTY_VECTORS = np.zeros((0, 3))
_EMPTY = np.zeros(0)
_NO_FRAME = frozen(np.array([0.0, 0.0, 0.0, 1.0]))
_NO_CURVE = frozen(np.zeros(4))
_NO_FIMS = np.zeros((3, 0, 6, 6))


def _run_chunks(job: _Job, T: np.ndarray, plan: list, workers: int, task: Callable | None = None) -> list[dict]:
    """:func:`_fused_task` (or ``task``, called alike) for every chunk of ``plan``, on the calling thread and
    ``workers − 1`` pool threads, each taking the next chunk not yet taken; results in plan order."""
    run = task or _fused_task
    if len(plan) == 1 or workers == 1:
        return [run(job, T[a:b], l0, l1) for a, b, l0, l1 in plan]
    results: list[dict | None] = [None] * len(plan)
    taken = itertools.count()  # next() on it is atomic under the GIL
    failed = []  # set by the first chunk that raises: the others stop taking work

    def work() -> None:
        for i in iter(taken.__next__, None):
            if i >= len(plan) or failed:
                return
            a, b, l0, l1 = plan[i]
            try:
                results[i] = run(job, T[a:b], l0, l1)
            except BaseException:
                failed.append(i)
                raise

    helpers = [thread_pool().submit(work) for _ in range(min(workers, len(plan)) - 1)]
    try:
        work()
    finally:
        for helper in helpers:
            if not helper.cancel():  # one that has not started has nothing left to take
                helper.result()
    return results


def _fused_task(job: _Job, T_cw: np.ndarray, l0: int, l1: int) -> dict:
    """One chunk of the fused path, start to end, on the thread that runs it."""
    return _score_chunk_fused(job, T_cw, _prepare_chunk(job, T_cw, l0, l1, here=True))


def _score_chunk_fused(job: _Job, T_cw: np.ndarray, prepared) -> dict:
    """:func:`_score_chunk` in one compiled pass (:func:`lidia_core.kernels.accumulate`): every metric, with
    world-fixed lights and headlamps (other camera-mounted lights take the NumPy path)."""
    n = T_cw.shape[0]
    pose_idx, lm_idx, n_fov, centers, occluded, n_depth_rays = prepared
    hit = _EMPTY_BOOL if occluded is None else occluded()
    k = int(lm_idx.size)
    if job.lamps:
        lamp_axes = np.ascontiguousarray(np.stack([mounted_light_in_world(lamp, T_cw)[0] for lamp in job.lamps], 1))
    else:
        lamp_axes = np.zeros((n, 0, 3))
    full = job.metric != "trace"
    sums = np.zeros((3, n))
    fims = np.zeros((3, n, 6, 6)) if full else _NO_FIMS
    n_geo, n_lidia = np.zeros(n, np.int64), np.zeros(n, np.int64)
    selected = np.empty(k, dtype=bool)
    graded = job.graded is not None
    kernels.accumulate(
        k, hit, occluded is not None, pose_idx, lm_idx, job.points, centers, job.sq_norms,
        job.perturbation == "world", job.inv_sigma2, job.lit_world, lamp_axes, job.lamp_cos,
        job.lamp_intensity, graded, job.normals if graded else _EMPTY_VECTORS,
        job.world_irradiance if graded else _EMPTY, job.world_detectability if graded else _EMPTY,
        job.detect_curve, job.view_curve, full, sums, fims, n_geo, n_lidia, selected,
    )  # fmt: skip
    if full:
        sums = fims
    index = lm_idx[selected] if job.include_ids else None  # P_LIDIA, pose-major, indices into job.points
    return {
        "fif": sums[0],
        "lidia": sums[1],
        "graded": sums[2] if graded else None,
        "n_fov": n_fov,
        "n_geo": n_geo,
        "n_lidia": n_lidia,
        "index": index,
        "n_rays": (k if occluded is not None else 0) + n_depth_rays,
    }


def _world_masks(
    landmarks: LandmarkMap, scene: Scene | None, lights, masks: MaskProvider | None, ordered: bool = False
) -> tuple:
    """P_illum of each world-fixed light as an ``(L,) bool`` mask; ``masks`` supplies cached ones (in map order).

    ordered : give the masks over ``landmarks.spatially_ordered`` instead of in map order
    """
    out = []
    permute = ordered and landmarks.spatially_ordered is not landmarks
    for light in lights:
        if light.frame == "world":
            if masks is None:
                make = ordered_illumination_mask if ordered else illumination_mask
                out.append(make(landmarks, scene, light))
                continue
            mask = masks(light)
            if not isinstance(mask, np.ndarray) or mask.dtype != bool:
                kind = f"dtype {mask.dtype}" if isinstance(mask, np.ndarray) else type(mask).__name__
                raise InvalidInput("light_masks", f"a mask must be a numpy bool array, got {kind}")
            if mask.shape != (len(landmarks),):
                raise InvalidInput("light_masks", f"mask of shape {mask.shape} for a map of {len(landmarks)} landmarks")
            out.append(mask[landmarks.spatial_order] if permute else mask)
    return tuple(out)


#: Light sets whose ordered masks and union a map keeps (:func:`_ordered_world_masks`).
_LIGHT_SETS_KEPT = 4
_LIGHT_SETS_LOCK = threading.Lock()


def _ordered_world_masks(landmarks: LandmarkMap, scene: Scene | None, lights, masks: MaskProvider | None):
    """The world lights' masks over ``landmarks.spatially_ordered``, ``(L,) bool`` each, and their union for both
    sides of each surface, ``(2L,) bool`` (:func:`_union`).

    Masks from a provider come in map order and are permuted: O(L) work that a caller scoring one pose at a time
    (a planner) would pay on every call. The result is kept with the map for the last few light sets, keyed by
    the lights and the very mask arrays the provider returned (a provider that returns new arrays is recomputed).
    """
    if masks is None or not lights:
        ordered_masks = _world_masks(landmarks, scene, lights, masks, ordered=True)
        return ordered_masks, _union(ordered_masks, len(landmarks))
    given = tuple(masks(light) for light in lights)
    key = tuple((light.key, id(mask)) for light, mask in zip(lights, given))
    kept = landmarks.cached("ordered light sets", dict)
    with _LIGHT_SETS_LOCK:
        hit = kept.get(key)
    if hit is not None and all(a is b for a, b in zip(hit[0], given)):
        return hit[1], hit[2]
    served = iter(given)
    ordered_masks = _world_masks(landmarks, scene, lights, lambda light: next(served), ordered=True)
    union = _union(ordered_masks, len(landmarks))
    with _LIGHT_SETS_LOCK:
        while len(kept) >= _LIGHT_SETS_KEPT:
            kept.pop(next(iter(kept)))
        kept[key] = (given, ordered_masks, union)  # the given arrays are kept alive with their key
    return ordered_masks, union


def kept_nbytes(landmarks: LandmarkMap) -> int:
    """Memory that scoring may keep with a map beyond :attr:`LandmarkMap.nbytes`: the fast visibility mode's
    landmark tree (up to 12 bytes a landmark, on maps it applies to) and the ordered masks and union of the last
    ``_LIGHT_SETS_KEPT`` light sets (3 bytes a landmark each, for sets of one light)."""
    tree = 12 * len(landmarks) if len(landmarks) >= culling.FAST_MIN_LANDMARKS else 0
    return tree + 3 * _LIGHT_SETS_KEPT * len(landmarks)


def _union(masks, n: int) -> np.ndarray:
    """⋃ of the masks for both sides of each landmark's surface (the paper's rule): ``(2L,) bool``, entry ``2l``
    and ``2l + 1`` for landmark l, the layout of :func:`lidia_core.lights.world_lit_sides`."""
    union = np.zeros(n, dtype=bool)
    for mask in masks:
        union |= mask
    both = np.repeat(union, 2)
    both.setflags(write=False)
    return both


def _run_poses(job: _Job, T: np.ndarray, chunk_pairs: int, culled: bool) -> list[tuple[int, int, dict]]:
    """Score poses ``T (B, 4, 4)`` chunk by chunk: ``(pose a, pose b, the chunk's results)`` in chunk order."""
    B, n_landmarks = T.shape[0], job.points.shape[0]
    parts = []
    if job.fused:
        # Every stage of a chunk is compiled code or Embree, none holds the interpreter: this thread and the pool's
        # other threads take chunks in turn, start to end. Results are added in chunk order, so they do not depend
        # on timing.
        workers = worker_count()
        if culled:
            plan = _culled_plan(B, n_landmarks, workers)
        else:
            plan = _chunk_plan(B, n_landmarks, chunk_pairs, MIN_TASK_PAIRS, 2 * workers)
        results = _run_chunks(job, T, plan, workers)
        return [(a, b, part) for (a, b, *_), part in zip(plan, results)]
    # A pipeline: Embree answers the rays of the chunks in flight on every core while this thread prepares the
    # next chunk and then finishes the oldest one. With PIPELINE_DEPTH chunks queued, the pool still has rays to
    # cast while this thread works. NumPy work stays on one thread (no contention for the interpreter).
    in_flight = deque()

    def finish(a: int, b: int, T_chunk: np.ndarray, prepared) -> None:
        parts.append((a, b, _score_chunk(job, T_chunk, prepared)))

    plan = _culled_plan(B, n_landmarks, 1) if culled else _chunk_plan(B, n_landmarks, chunk_pairs)
    for a, b, l0, l1 in plan:
        in_flight.append((a, b, T[a:b], _prepare_chunk(job, T[a:b], l0, l1)))
        if len(in_flight) > PIPELINE_DEPTH:
            finish(*in_flight.popleft())
    while in_flight:
        finish(*in_flight.popleft())
    return parts


def score(
    landmarks: LandmarkMap,
    scene: Scene | None,
    camera: Camera,
    T_cw,
    lights: Sequence[Light] = (),
    *,
    metric: str = "trace",
    perturbation: str = "camera",
    include_landmark_ids: bool = False,
    light_masks: MaskProvider | None = None,
    chunk_pairs: int = CHUNK_PAIRS,
    normals: np.ndarray | None = None,
    graded: GradedParams | None = None,
    lighting: str = "side",
    visibility: str = "exact",
) -> ScoreResult:
    """Predict the localization quality of each pose under LIDIA and FIF.

    landmarks : the map; scene : its mesh, or None (then nothing occludes and nothing casts shadows)
    camera    : intrinsics; T_cw : (B, 4, 4) or (4, 4) float64 world-to-camera poses
    lights    : Suns and Spotlights, world-fixed or camera-mounted; no light leaves P_LIDIA empty
    metric    : "trace" (the paper's), "logdet" or "min_eig"
    perturbation : "camera" (default: about the camera centre, independent of where the map's origin is) or
                "world" (the paper's: the trace then grows with ‖X‖², the ranking depends on the origin)
    lighting  : "side" (default): a light lights a landmark only on the side of its surface the camera sees
                (:func:`lidia_core.lights.reaches_seen_side`; needs ``normals``, else the paper's rule applies
                and ``ScoreResult.lighting`` says "paper"); "paper": eq. (22)–(26) as written
    normals   : (L, 3) float64 unit surface normals of the landmarks (from ingest): adds the graded model
                (:mod:`lidia_core.photometry`) with ``graded`` parameters (default :class:`GradedParams`)
    chunk_pairs : the most (pose, landmark) pairs a chunk holds, one chunk per core in flight (a memory bound;
                  results depend on it only through the order of floating-point sums)
    visibility : "exact" (one occlusion ray per landmark in view) or "fast" (landmarks culled in bulk first, by
                 a landmark tree and a coarse depth grid per pose; see :mod:`lidia_core.culling` for what it may
                 get wrong). In the fast mode ``n_fov`` leaves out hidden boxes across the image border, and
                 ``n_rays`` counts the depth grid's rays too.
    returns   : :class:`ScoreResult`, poses in input order
    """
    _check_map_arguments(landmarks, scene, camera)
    T = validate_poses_T_cw(T_cw)
    lights = check_lights(lights)
    metric = check_metric(metric)
    perturbation = check_perturbation(perturbation)
    lighting = check_lighting(lighting)
    if isinstance(chunk_pairs, bool) or not isinstance(chunk_pairs, (int, np.integer)) or chunk_pairs < 1:
        raise InvalidInput("chunk_pairs", f"must be a positive integer, got {chunk_pairs!r}")
    culled = culling.applies(culling.check_visibility(visibility), landmarks)
    normals, graded = _ordered_normals(landmarks, scene, normals, graded)
    job, order = _score_job(landmarks, scene, camera, lights, metric, perturbation, include_landmark_ids,
                            light_masks, normals, graded, lighting, culled)  # fmt: skip
    B = T.shape[0]
    if culled and scene is not None and B > culling.PROBE_POSES:
        # The first poses tell whether culling pays on this map and view (it does not where the whole object is in
        # view): if it left most of the field of view to rays, the rest are scored exactly.
        probe = T[: culling.PROBE_POSES]
        parts = _run_poses(job, probe, chunk_pairs, True)
        rays = sum(part["n_rays"] for _, _, part in parts)
        pays = rays <= culling.CULLING_PAYS * culling.fov_counts(landmarks.spatially_ordered, probe, camera).sum()
        job.tree = job.tree if pays else None
        rest = _run_poses(job, T[culling.PROBE_POSES :], chunk_pairs, pays)
        parts += [(a + culling.PROBE_POSES, b + culling.PROBE_POSES, part) for a, b, part in rest]
    else:
        parts = _run_poses(job, T, chunk_pairs, culled)
    return _score_result(landmarks, T, job, order, parts)


def _check_map_arguments(landmarks, scene, camera) -> None:
    """InvalidInput unless ``landmarks`` is a LandmarkMap, ``scene`` a Scene or None and ``camera`` a Camera."""
    if not isinstance(landmarks, LandmarkMap):
        raise InvalidInput("landmarks", "expected a LandmarkMap")
    if scene is not None and not isinstance(scene, Scene):
        raise InvalidInput("scene", "expected a Scene or None")
    if not isinstance(camera, Camera):
        raise InvalidInput("camera", "expected a Camera")


def _score_job(
    landmarks: LandmarkMap,
    scene: Scene | None,
    camera: Camera,
    lights: tuple[Light, ...],
    metric: str,
    perturbation: str,
    include_landmark_ids: bool,
    light_masks: MaskProvider | None,
    normals: np.ndarray | None,
    graded: GradedParams | None,
    lighting: str = "side",
    culled: bool = False,
) -> tuple[_Job, np.ndarray | None]:
    """What :func:`score` computes once per call from its (checked) inputs, the normals already checked and in
    the map's spatial order (:func:`_ordered_normals`): the job every chunk reads, and the spatial order of the
    map (None when the map is already ordered). ``culled``: the fast visibility mode's tree goes with the job."""
    world_lights = tuple(light for light in lights if light.frame == "world")
    mounted = tuple(light for light in lights if light.frame == "camera")
    lamps = tuple(light for light in mounted if _is_headlamp(light))
    # The work runs over the landmarks in spatial order (coherent rays: Embree answers them faster); masks
    # from a cache are in map order, and are permuted alike.
    ordered = landmarks.spatially_ordered
    order = None if ordered is landmarks else landmarks.spatial_order
    world_masks, lit_both_sides = _ordered_world_masks(landmarks, scene, world_lights, light_masks)
    applied = lighting if normals is not None else "paper"
    if applied == "paper":  # both sides read the union (kept with the map for the last light sets)
        lit_world = lit_both_sides
    else:
        lit_world = world_lit_sides(world_lights, world_masks, ordered.points, normals, applied).ravel()
    table = world_irradiance_table(world_lights, world_masks, ordered.points, normals) if normals is not None else None
    points32, shadow_len, frame, eps32 = _scene_constants(ordered, scene)
    job = _Job(
        points=ordered.points,
        ids=ordered.ids,
        sigma=landmarks.sigma,
        scene=scene,
        camera=camera,
        points32=points32,
        lit_world=lit_world,
        mounted=mounted,
        shadow_len=shadow_len,
        metric=metric,
        perturbation=perturbation,
        include_ids=include_landmark_ids,
        normals=normals,
        graded=graded if normals is not None else None,
        world_irradiance=table.ravel() if table is not None else None,
        # d(E) of the world lights alone; with camera-mounted lights E is only known per pair
        world_detectability=detectability(table, graded).ravel() if table is not None and not mounted else _EMPTY,
        sq_norms=ordered.sq_norms,
        inv_sigma2=_inv_square(landmarks.sigma),
        intrinsics=camera.intrinsics,
        frame=frame,
        eps32=eps32,
        fused=USE_KERNELS and len(lamps) == len(mounted),
        lamps=lamps,
        lamp_cos=np.array([light.cos_half_angle for light in lamps], dtype=np.float64) if lamps else _EMPTY,
        lamp_intensity=np.array([light.intensity for light in lamps], dtype=np.float64) if lamps else _EMPTY,
        detect_curve=detect_coefficients(graded) if normals is not None else _NO_CURVE,
        view_curve=view_coefficients(graded) if normals is not None else _NO_CURVE,
        lighting=applied,
        tree=culling.landmark_tree(ordered) if culled else None,
        depth_margin=culling.DEPTH_MARGIN_EPSILONS * scene.surface_epsilon if scene is not None else 0.0,
    )
    return job, order


def _ordered_normals(
    landmarks: LandmarkMap, scene: Scene | None, normals: np.ndarray | None, graded: GradedParams | None
) -> tuple[np.ndarray | None, GradedParams | None]:
    """The graded model's inputs checked (:func:`~lidia_core.photometry.graded_inputs`), the normals permuted into
    the map's spatial order, in which the work runs."""
    normals, graded = graded_inputs(normals, graded, len(landmarks), scene is not None)
    ordered = landmarks.spatially_ordered
    if normals is not None and ordered is not landmarks:
        normals = normals[landmarks.spatial_order]
    return normals, graded


def _score_result(
    landmarks: LandmarkMap, T: np.ndarray, job: _Job, order: np.ndarray | None, parts: list
) -> ScoreResult:
    """The :class:`ScoreResult` of :func:`score` from its chunks' results ``(pose a, pose b, sums)``, in chunk order."""
    B, metric, perturbation, scene = T.shape[0], job.metric, job.perturbation, job.scene
    include_landmark_ids = job.include_ids
    keys = ("fif", "lidia", "graded", "n_fov", "n_geo", "n_lidia")
    if len(parts) == 1:  # one chunk holds every pose and landmark: its sums are the results
        sums = parts[0][2]
    else:
        shape = (B,) if metric == "trace" else (B, 6, 6)
        sums = {key: np.zeros(shape) if key[0] != "n" else np.zeros(B, dtype=np.int64) for key in keys}
        for a, b, part in parts:
            for key in keys:
                if part[key] is not None:
                    sums[key][a:b] += part[key]
    n_rays = sum(part["n_rays"] for _, _, part in parts)
    lidia_ids = _ids_by_pose(landmarks, order, parts, sums["n_lidia"]) if include_landmark_ids else None

    # The 6 × 6 sums are about each camera centre; the world perturbation's are about the world origin.
    about = camera_centers(T) if metric != "trace" and perturbation == "world" else None

    def quality(key: str) -> np.ndarray:
        return sums[key] if metric == "trace" else fim_metric(sums[key], metric, about)

    return ScoreResult(
        lidia=quality("lidia"),
        fif=quality("fif"),
        graded=quality("graded") if job.graded is not None else None,
        n_fov=sums["n_fov"],
        n_geo=sums["n_geo"],
        n_lidia=sums["n_lidia"],
        lidia_ids=lidia_ids,
        metric=metric,
        perturbation=perturbation,
        occlusion_modelled=scene is not None,
        n_rays=int(n_rays),
        lighting=job.lighting,
        inside_mesh=scene.inside_closed(camera_centers(T)) if scene is not None else np.zeros(B, dtype=bool),
    )


@dataclass(frozen=True, eq=False)
class PreparedLightSets:
    """What :func:`score_light_sets` derives from a map and its light sets, whatever the poses: each set's lit
    union, irradiance and detectability tables (:func:`prepare_light_sets`). Built once, it scores any number
    of batches of poses (:func:`score_prepared`): a sweep prepares a block of light sets once for all its poses.

    nbytes : the memory its tables hold (about 17 bytes per landmark and light set of world-fixed lights)
    """

    landmarks: LandmarkMap
    scene: Scene | None
    camera: Camera
    n_sets: int
    jobs: tuple
    order: np.ndarray | None
    shared: _SharedSets | None
    fused: tuple[int, ...]
    other: tuple[int, ...]
    nbytes: int

    def __len__(self) -> int:
        return self.n_sets


def prepare_light_sets(
    landmarks: LandmarkMap,
    scene: Scene | None,
    camera: Camera,
    light_sets: Sequence[Sequence[Light]],
    *,
    metric: str = "trace",
    perturbation: str = "camera",
    light_masks: MaskProvider | None = None,
    normals: np.ndarray | None = None,
    graded: GradedParams | None = None,
    lighting: str = "side",
) -> PreparedLightSets:
    """The pose-independent part of :func:`score_light_sets` (arguments as there)."""
    _check_map_arguments(landmarks, scene, camera)
    sets = check_light_sets(light_sets)
    metric = check_metric(metric)
    perturbation = check_perturbation(perturbation)
    lighting = check_lighting(lighting)
    normals, graded = _ordered_normals(landmarks, scene, normals, graded)
    made = [_score_job(landmarks, scene, camera, lights, metric, perturbation, False, light_masks, normals, graded,
                       lighting) for lights in sets]  # fmt: skip
    jobs = tuple(job for job, _ in made)
    fused = tuple(k for k, job in enumerate(jobs) if job.fused)
    other = tuple(k for k, job in enumerate(jobs) if not job.fused)
    shared = _SharedSets([jobs[k] for k in fused]) if fused else None
    nbytes = sum(job.lit_world.nbytes for job in jobs) + (shared.nbytes if shared is not None else 0)
    nbytes += sum(0 if job.world_irradiance is None else job.world_irradiance.nbytes + job.world_detectability.nbytes
                  for job in (jobs[k] for k in other))  # fmt: skip
    order = made[0][1] if made else None
    return PreparedLightSets(landmarks, scene, camera, len(jobs), jobs, order, shared, fused, other, nbytes)


def score_light_sets(
    landmarks: LandmarkMap,
    scene: Scene | None,
    camera: Camera,
    T_cw,
    light_sets: Sequence[Sequence[Light]],
    *,
    metric: str = "trace",
    perturbation: str = "camera",
    light_masks: MaskProvider | None = None,
    chunk_pairs: int = CHUNK_PAIRS,
    normals: np.ndarray | None = None,
    graded: GradedParams | None = None,
    lighting: str = "side",
) -> list[ScoreResult]:
    """:func:`score` of the same poses under each of several light sets, sharing the camera's visibility.

    P_FoV and P_geo do not depend on the light: each chunk's field-of-view pairs are found and their occlusion
    rays cast once, and every light set's P_LIDIA, graded weights and sums are evaluated on them (the sets of
    world-fixed lights in one compiled pass, :func:`lidia_core.kernels.accumulate_sets`). Each result equals
    ``score(landmarks, scene, camera, T_cw, light_sets[k], ...)`` bit for bit: the same chunks, the same
    additions in the same order (sets whose camera-mounted lights take the NumPy path share their rays among
    themselves, on that path's chunks). ``n_rays`` of each result counts the rays :func:`score` would cast for
    that set; the occlusion rays among them were cast once for all sets.

    T_cw       : (B, 4, 4) or (4, 4) float64 world-to-camera poses
    light_sets : K sequences of Suns and Spotlights; other arguments as for :func:`score` (no landmark ids)
    returns    : K :class:`ScoreResult`, in the order of ``light_sets``
    """
    prepared = prepare_light_sets(landmarks, scene, camera, light_sets, metric=metric, perturbation=perturbation,
                                  light_masks=light_masks, normals=normals, graded=graded, lighting=lighting)  # fmt: skip
    return score_prepared(prepared, T_cw, chunk_pairs=chunk_pairs)


def score_prepared(prepared: PreparedLightSets, T_cw, *, chunk_pairs: int = CHUNK_PAIRS) -> list[ScoreResult]:
    """:func:`score_light_sets` of poses ``T_cw`` (B, 4, 4) under light sets prepared by :func:`prepare_light_sets`."""
    if not isinstance(prepared, PreparedLightSets):
        raise InvalidInput("prepared", "expected the result of prepare_light_sets()")
    T = validate_poses_T_cw(T_cw)
    if isinstance(chunk_pairs, bool) or not isinstance(chunk_pairs, (int, np.integer)) or chunk_pairs < 1:
        raise InvalidInput("chunk_pairs", f"must be a positive integer, got {chunk_pairs!r}")
    landmarks, jobs, fused, other = prepared.landmarks, prepared.jobs, prepared.fused, prepared.other
    B, n_landmarks = T.shape[0], len(landmarks)
    parts: list[list] = [[] for _ in jobs]
    if fused:
        workers = worker_count()
        plan = _chunk_plan(B, n_landmarks, chunk_pairs, MIN_TASK_PAIRS, 2 * workers)
        results = _run_chunks(prepared.shared, T, plan, workers, task=_shared_fused_task)
        for (a, b, *_), per_set in zip(plan, results):
            for k, part in zip(fused, per_set):
                parts[k].append((a, b, part))
    if other:
        in_flight = deque()

        def finish(a: int, b: int, T_chunk: np.ndarray, ready) -> None:
            for k in other:
                parts[k].append((a, b, _score_chunk(jobs[k], T_chunk, ready)))

        for a, b, l0, l1 in _chunk_plan(B, n_landmarks, chunk_pairs):
            in_flight.append((a, b, T[a:b], _prepare_chunk(jobs[other[0]], T[a:b], l0, l1)))
            if len(in_flight) > PIPELINE_DEPTH:
                finish(*in_flight.popleft())
        while in_flight:
            finish(*in_flight.popleft())
    return [_score_result(landmarks, T, job, prepared.order, part) for job, part in zip(jobs, parts)]


def check_light_sets(light_sets) -> list[tuple[Light, ...]]:
    """Validate a sequence of light sets (each a sequence of Suns and Spotlights); returns a list of tuples."""
    if isinstance(light_sets, (Sun, Spotlight, str, bytes)) or not isinstance(light_sets, Sequence):
        raise InvalidInput("light_sets", "expected a sequence of light sets (sequences of Sun / Spotlight)")
    out = []
    for k, lights in enumerate(light_sets):
        try:
            out.append(check_lights(lights))
        except InvalidInput as exc:
            raise InvalidInput(f"light_sets[{k}].{exc.field}", str(exc).split(": ", 1)[1]) from None
    return out


class _SharedSets:
    """The fused-path jobs of :func:`score_light_sets`; those with world-fixed lights only are summed together by
    :func:`lidia_core.kernels.accumulate_sets` (their lit masks and detectability tables stacked)."""

    def __init__(self, jobs: list[_Job]):
        self.jobs = jobs
        self.world_only = [i for i, job in enumerate(jobs) if not job.lamps]
        self.with_lamps = [i for i, job in enumerate(jobs) if job.lamps]
        group = [jobs[i] for i in self.world_only]
        # landmark-major (2L, K), both sides of each landmark: a pair reads every set's values from one row
        self.lit_sets = np.stack([job.lit_world for job in group], axis=1) if group else None
        graded = bool(group) and group[0].graded is not None
        self.detect_sets = np.stack([job.world_detectability for job in group], axis=1) if graded else np.zeros((0, 0))
        for job in group:  # read from the stacks only: their own copies would double the memory
            job.world_irradiance = job.world_detectability = None
        self.nbytes = self.detect_sets.nbytes + (self.lit_sets.nbytes if group else 0)
        self.nbytes += sum(jobs[i].world_irradiance.nbytes + jobs[i].world_detectability.nbytes
                           for i in self.with_lamps if jobs[i].world_irradiance is not None)  # fmt: skip


def _shared_fused_task(shared: _SharedSets, T_cw: np.ndarray, l0: int, l1: int) -> list[dict]:
    """One chunk of the fused path for several light sets: its pairs and occlusion rays once (the rays do not
    depend on the light), then every set's sums on them: the world-lit sets in one pass, the others one by one."""
    jobs = shared.jobs
    prepared = _prepare_chunk(jobs[0], T_cw, l0, l1, here=True)
    out: list[dict | None] = [None] * len(jobs)
    for i in shared.with_lamps:
        out[i] = _score_chunk_fused(jobs[i], T_cw, prepared)
    if shared.world_only:
        for i, part in zip(shared.world_only, _world_sets_chunk(shared, T_cw, prepared)):
            out[i] = part
    return out


def _world_sets_chunk(shared: _SharedSets, T_cw: np.ndarray, prepared) -> list[dict]:
    """:func:`_score_chunk_fused` of each world-lit set of ``shared``, in one compiled pass over the pairs."""
    job = shared.jobs[shared.world_only[0]]
    n, n_sets = T_cw.shape[0], len(shared.world_only)
    pose_idx, lm_idx, n_fov, centers, occluded, _ = prepared  # no depth grids: the exact visibility
    hit = _EMPTY_BOOL if occluded is None else occluded()
    k = int(lm_idx.size)
    full = job.metric != "trace"
    graded = job.graded is not None
    sums = np.zeros((n_sets, 3, n)) if not full else np.zeros((0, 3, 0))
    fims = np.zeros((n_sets, 3, n, 6, 6)) if full else np.zeros((0, 3, 0, 6, 6))
    n_geo, n_lidia = np.zeros(n, np.int64), np.zeros((n_sets, n), np.int64)
    kernels.accumulate_sets(
        k, hit, occluded is not None, pose_idx, lm_idx, job.points, centers, job.sq_norms,
        job.perturbation == "world", job.inv_sigma2, shared.lit_sets, graded,
        job.normals if graded else _EMPTY_VECTORS, shared.detect_sets, job.view_curve, full, sums, fims, n_geo,
        n_lidia,
    )  # fmt: skip
    totals = fims if full else sums
    return [
        {
            "fif": totals[0, 0].copy(),  # summed once, the same for every set
            "lidia": totals[s, 1],
            "graded": totals[s, 2] if graded else None,
            "n_fov": n_fov.copy(),
            "n_geo": n_geo.copy(),
            "n_lidia": n_lidia[s],
            "index": None,
            "n_rays": k if occluded is not None else 0,
        }
        for s in range(n_sets)
    ]


def prepare_map(landmarks: LandmarkMap, scene: Scene | None) -> None:
    """Compute now what :func:`score` derives from a map and its mesh on first use (the map's spatial order and
    ordered copy, its points in the mesh's float32 frame, the shadow length), and build the mesh's Embree scene
    and its closed parts' ray tests (:meth:`Scene.inside_closed`):
    a server calls this when it loads a map, so no request pays for it."""
    if scene is not None:
        scene.warm()
        scene.inside_closed(scene.center[None])  # the closed parts and their ray tests, for ScoreResult.inside_mesh
    ordered = landmarks.spatially_ordered
    _scene_constants(ordered, scene)
    _ = ordered.sq_norms, landmarks.points_checksum  # the trace's ‖X‖²; the masks' cache key
    if len(landmarks) >= culling.FAST_MIN_LANDMARKS:
        culling.landmark_tree(ordered)  # the fast visibility mode's


def _scene_constants(ordered: LandmarkMap, scene: Scene | None) -> tuple:
    """What :func:`score` needs of a (spatially ordered) map and its mesh, computed once and kept with the map:
    the points in the mesh's float32 frame, the shadow length D_X, the frame and the epsilon in it."""
    if scene is None:
        return None, shadow_length(ordered, None), _NO_FRAME, np.float32(0.0)
    return ordered.cached(
        ("score constants", scene.checksum),
        lambda: (normalized_points(ordered, scene), shadow_length(ordered, scene), scene.frame,
                 np.float32(scene.surface_epsilon / scene.diameter)),
    )  # fmt: skip


def _ids_by_pose(landmarks: LandmarkMap, order: np.ndarray | None, parts: list, n_lidia: np.ndarray) -> list:
    """The ids of each pose's P_LIDIA in map order, from the chunks' indices into the spatially ordered map
    (pose-major within each chunk).

    order   : (L,) int64, the map index of each ordered landmark, or None when the map is already ordered
    n_lidia : (B,) int64, |P_LIDIA| per pose
    returns : B arrays of int64 ids
    """
    if not parts:  # no poses
        return []
    index = np.concatenate([part["index"] for _, _, part in parts])  # pose-major: chunks come in pose order
    if order is not None:
        # Back to map order within each pose, without a sort: mark each pose's landmarks in a row of a (poses, L)
        # bool block and read the rows back in order (a block holds at most _ID_BLOCK cells).
        n_landmarks = len(landmarks)
        starts = np.concatenate([[0], np.cumsum(n_lidia)])
        per_block = max(1, _ID_BLOCK // n_landmarks)
        for b0 in range(0, n_lidia.shape[0], per_block):
            b1 = min(b0 + per_block, n_lidia.shape[0])
            lo, hi = starts[b0], starts[b1]
            rows = np.repeat(np.arange(b1 - b0), n_lidia[b0:b1])
            marks = np.zeros((b1 - b0, n_landmarks), dtype=bool)
            marks[rows, order[index[lo:hi]]] = True
            index[lo:hi] = np.flatnonzero(marks) % n_landmarks
    return np.split(landmarks.ids[index], np.cumsum(n_lidia)[:-1])


def compile_kernels() -> None:
    """Compile :mod:`lidia_core.kernels` for the argument types :func:`score` passes them (or load them from
    numba's disk cache), on a four-landmark scene: a server calls this at start so that its first request does
    not wait a few seconds for the compiler."""
    from lidia_core.geometry import look_at_T_cw

    scene = Scene(np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0]]),
                  np.array([[0, 1, 2], [0, 2, 3]]))  # fmt: skip
    landmarks = LandmarkMap(np.array([[0.0, 0.0, 0.0], [0.5, 0.5, 0.0], [-0.5, 0.2, 0.0], [0.0, 0.0, -1.0]]))
    normals = np.tile([0.0, 0.0, 1.0], (4, 1))
    camera = Camera(100.0, 100.0, 50.0, 50.0, 100, 100)
    T = look_at_T_cw([[0.3, 0.2, 4.0]], [0.0, 0.0, 0.0])
    lights = [Sun((0.0, 0.2, -1.0)), Spotlight.from_degrees((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 40.0, frame="camera")]
    for metric in ("trace", "logdet"):
        score(landmarks, scene, camera, T, lights, metric=metric, include_landmark_ids=True)
        score(landmarks, scene, camera, T, lights, metric=metric, normals=normals)
        score(landmarks, None, camera, T, lights[:1], metric=metric)
    # The fast visibility mode's kernels, on a map large enough for it to apply.
    grid = np.random.default_rng(0).uniform(-1.0, 1.0, (culling.FAST_MIN_LANDMARKS, 3)) * [1.0, 1.0, 0.0]
    large = LandmarkMap(grid)
    score(large, scene, camera, T, lights[:1], visibility="fast")
    score(large, None, camera, T, lights[:1], visibility="fast")
    from lidia_core.viewpoint import best_view

    best_view(large, scene, camera, [0.3, 0.2, 4.0], lights[:1], n_directions=4, visibility="fast")
