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
landmarks for a large map). No Python loop runs over landmarks or poses: one path, compiled
(:mod:`lidia_core.kernels`), for every light and metric. One kernel finds a chunk's field-of-view pairs and writes
their rays, Embree casts them, each camera-mounted light away from the optical centre then has its pending rays
written by a kernel and cast, and a last kernel sums the information. None of it holds the interpreter, so each
chunk is a task on the pool, one per core at a time. ``tests/reference.py`` computes the same in plain NumPy, the
reference the tests hold this path to.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from lidia_core import culling, kernels
from lidia_core.chunks import MIN_TASK_PAIRS, chunk_plan, culled_plan, run_chunks
from lidia_core.errors import InvalidInput
from lidia_core.geometry import Camera, camera_centers, frozen, read_only, validate_poses_T_cw
from lidia_core.information import (
    check_metric,
    check_perturbation,
    fim_metric,
)
from lidia_core.landmarks import LandmarkMap
from lidia_core.lightmasks import MaskProvider, ordered_world_masks
from lidia_core.lights import (
    GRAZING_COS,
    Light,
    Spotlight,
    Sun,
    check_lighting,
    check_lights,
    mounted_light_in_world,
    normalized_points,
    shadow_length,
    world_lit_sides,
)
from lidia_core.photometry import (
    GradedParams,
    detect_coefficients,
    detectability,
    graded_inputs,
    view_coefficients,
    world_irradiance_table,
)
from lidia_core.raycast import Scene, worker_count

#: Default bound on (pose, landmark) pairs held at once per chunk.
CHUNK_PAIRS = 1 << 18

#: Cells of the bool block :func:`_ids_by_pose` marks each pose's landmarks in (about 4 MiB).
_ID_BLOCK = 1 << 22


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

    @classmethod
    def concatenate(cls, parts: Sequence[ScoreResult]) -> ScoreResult:
        """One result of the poses of ``parts`` in order (batches scored in chunks, under the same options)."""
        if len(parts) == 1:
            return parts[0]

        def joined(name: str):
            values = [getattr(part, name) for part in parts]
            return None if values[0] is None else np.concatenate(values)

        first = parts[0]
        return cls(
            lidia=joined("lidia"), fif=joined("fif"), graded=joined("graded"), n_fov=joined("n_fov"),
            n_geo=joined("n_geo"), n_lidia=joined("n_lidia"),
            lidia_ids=None if first.lidia_ids is None else [ids for part in parts for ids in part.lidia_ids],
            metric=first.metric, perturbation=first.perturbation, occlusion_modelled=first.occlusion_modelled,
            n_rays=sum(part.n_rays for part in parts), lighting=first.lighting, inside_mesh=joined("inside_mesh"),
        )  # fmt: skip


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
    #: the headlamps among the mounted lights, with their half-angles' cosines and intensities
    lamps: tuple[Light, ...] = ()
    #: the other camera-mounted lights (each casts rays of its own, :func:`_mounted_lights`)
    spots: tuple[Light, ...] = ()
    #: the scene's surface epsilon, metres (0 without a mesh)
    surface_eps: float = 0.0
    #: the chunks' selected pairs are those of positive graded weight, not P_LIDIA (view selection's tie-break)
    select_weighted: bool = False
    #: whether the chunks cast occlusion rays (False: the landmarks are known to be unoccluded from every pose)
    occlusion: bool = True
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
    scene = job.scene if job.occlusion else None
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


_EMPTY_BOOL = np.zeros(0, dtype=bool)
_EMPTY = np.zeros(0)
# Absent inputs: read-only, as every input array of the kernels is (:func:`~lidia_core.geometry.read_only`).
_NONE_VECTORS = frozen(np.zeros((0, 3)))
_NONE = frozen(np.zeros(0))
_NO_FRAME = frozen(np.array([0.0, 0.0, 0.0, 1.0]))
_NO_CURVE = frozen(np.zeros(4))
_NO_FIMS = np.zeros((3, 0, 6, 6))


def _chunk_task(job: _Job, T_cw: np.ndarray, l0: int, l1: int) -> dict:
    """One chunk, start to end, on the thread that runs it."""
    return _score_chunk(job, T_cw, _prepare_chunk(job, T_cw, l0, l1, here=True))


def _score_chunk(job: _Job, T_cw: np.ndarray, prepared) -> dict:
    """A chunk's sums (:func:`lidia_core.kernels.accumulate`) from its prepared pairs (:func:`_prepare_chunk`):
    every metric and light; camera-mounted lights away from the optical centre first cast their own rays
    (:func:`_mounted_lights`)."""
    n = T_cw.shape[0]
    pose_idx, lm_idx, n_fov, centers, occluded, n_depth_rays = prepared
    hit = _EMPTY_BOOL if occluded is None else occluded()
    k = int(lm_idx.size)
    lamp_axes = _lamp_axes(job, T_cw)
    graded = job.graded is not None
    extra_lit, extra_energy, n_light_rays = _mounted_lights(job, T_cw, prepared, hit, lamp_axes)
    full = job.metric != "trace"
    sums = np.zeros((3, n))
    fims = np.zeros((3, n, 6, 6)) if full else _NO_FIMS
    n_geo, n_lidia = np.zeros(n, np.int64), np.zeros(n, np.int64)
    selected = np.empty(k, dtype=bool)
    kernels.accumulate(
        k, hit, occluded is not None, pose_idx, lm_idx, job.points, centers, job.sq_norms,
        job.perturbation == "world", job.inv_sigma2, job.lit_world, lamp_axes, job.lamp_cos,
        job.lamp_intensity, graded, job.normals if graded else _NONE_VECTORS,
        job.world_irradiance if graded else _NONE, job.world_detectability if graded else _NONE,
        job.detect_curve, job.view_curve, bool(job.spots), extra_lit, extra_energy, job.select_weighted, full, sums,
        fims, n_geo, n_lidia, selected,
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
        "n_rays": (k if occluded is not None else 0) + n_depth_rays + n_light_rays,
    }


def _lamp_axes(job: _Job, T_cw: np.ndarray) -> np.ndarray:
    """The headlamps' axes at each pose, (B, H, 3) float64."""
    if not job.lamps:
        return np.zeros((T_cw.shape[0], 0, 3))
    return np.ascontiguousarray(np.stack([mounted_light_in_world(lamp, T_cw)[0] for lamp in job.lamps], 1))


def _mounted_lights(job: _Job, T_cw: np.ndarray, prepared, hit: np.ndarray, lamp_axes: np.ndarray) -> tuple:
    """What the camera-mounted lights away from the optical centre add to a chunk's P_geo pairs, one light after
    the other: a kernel writes the rays of the pairs it may light (:func:`lidia_core.kernels.mounted_light_rays`),
    Embree casts them on this thread, and the pairs whose ray is free are lit and receive its irradiance.

    returns : extra_lit (N,) bool, extra_energy (N,) float64 per pair (empty without such a light), rays cast
    """
    if not job.spots:
        return _EMPTY_BOOL, _EMPTY, 0
    pose_idx, lm_idx, _, centers, occluded, _ = prepared
    k = int(lm_idx.size)
    graded = job.graded is not None
    with_rays = job.scene is not None
    extra_lit, extra_energy = np.zeros(k, dtype=bool), np.zeros(k)
    pairs, gains = np.empty(k, np.int64), np.empty(k)
    rows = k if with_rays else 0
    origins, directions, tfar = np.empty((rows, 3), np.float32), np.empty((rows, 3), np.float32), np.empty(rows, np.float32)
    cast = 0
    for light in job.spots:
        axes, positions = mounted_light_in_world(light, T_cw)
        is_sun = positions is None
        c = kernels.mounted_light_rays(
            k, hit, occluded is not None, pose_idx, lm_idx, job.points, centers, job.lit_world, lamp_axes,
            job.lamp_cos, job.lamp_intensity, graded, job.lighting == "side",
            job.normals if graded else _NONE_VECTORS, GRAZING_COS, axes, axes if is_sun else positions, is_sun,
            -2.0 if is_sun else light.cos_half_angle, light.intensity, job.shadow_len, job.frame, job.surface_eps,
            with_rays, extra_lit, pairs, gains, origins, directions, tfar,
        )  # fmt: skip
        lit_pairs, gain = pairs[:c], gains[:c]
        if with_rays and c:
            free = ~job.scene.run_normalized(origins[:c], directions[:c], tfar[:c], threads=1)
            lit_pairs, gain = lit_pairs[free], gain[free]
            cast += c
        extra_lit[lit_pairs] = True
        if graded:
            extra_energy[lit_pairs] += gain  # each pair once per light
    return extra_lit, extra_energy, cast


def _run_poses(job: _Job, T: np.ndarray, chunk_pairs: int, culled: bool) -> list[tuple[int, int, dict]]:
    """Score poses ``T (B, 4, 4)`` chunk by chunk: ``(pose a, pose b, the chunk's results)`` in chunk order.

    Every stage of a chunk is compiled code or Embree, none holds the interpreter: this thread and the pool's other
    threads take chunks in turn, start to end. Results are added in chunk order, so they do not depend on timing.
    """
    B, n_landmarks = T.shape[0], job.points.shape[0]
    workers = worker_count()
    if culled:
        plan = culled_plan(B, n_landmarks, workers)
    else:
        plan = chunk_plan(B, n_landmarks, chunk_pairs, MIN_TASK_PAIRS, 2 * workers)
    results = run_chunks(_chunk_task, job, T, plan, workers)
    return [(a, b, part) for (a, b, *_), part in zip(plan, results)]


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
    world_masks, lit_both_sides = ordered_world_masks(landmarks, scene, world_lights, light_masks)
    applied = lighting if normals is not None else "paper"
    lit_world, table, world_detect = _world_tables(ordered, world_lights, world_masks, lit_both_sides, normals,
                                                   graded, applied, bool(mounted), kept=light_masks is not None)  # fmt: skip
    points32, shadow_len, frame, eps32 = scene_constants(ordered, scene)
    job = _Job(
        points=ordered.points,
        ids=ordered.ids,
        sigma=landmarks.sigma,
        scene=scene,
        camera=camera,
        points32=points32,
        lit_world=read_only(lit_world),
        mounted=mounted,
        shadow_len=shadow_len,
        metric=metric,
        perturbation=perturbation,
        include_ids=include_landmark_ids,
        normals=read_only(normals),
        graded=graded if normals is not None else None,
        world_irradiance=read_only(table),
        world_detectability=read_only(world_detect),
        sq_norms=ordered.sq_norms,
        inv_sigma2=_inv_square(landmarks.sigma),
        intrinsics=camera.intrinsics,
        frame=frame,
        eps32=eps32,
        lamps=lamps,
        spots=tuple(light for light in mounted if not _is_headlamp(light)),
        surface_eps=scene.surface_epsilon if scene is not None else 0.0,
        lamp_cos=frozen([light.cos_half_angle for light in lamps]) if lamps else _NONE,
        lamp_intensity=frozen([light.intensity for light in lamps]) if lamps else _NONE,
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
    the map's spatial order, in which the work runs. Read-only normals (a stored map's) are checked and permuted
    once and kept with the map, keyed by the very array: O(L) work a caller scoring one pose at a time would pay
    on every call."""
    def derive():
        checked, params = graded_inputs(normals, graded, len(landmarks), scene is not None)
        if checked is not None and landmarks.spatially_ordered is not landmarks:
            checked = checked[landmarks.spatial_order]
        return checked, params

    if isinstance(normals, np.ndarray) and not normals.flags.writeable and scene is not None:
        checked, _ = landmarks.kept("ordered normals", id(normals), (normals,), derive, keep=2)
        return checked, graded or GradedParams()  # the normals kept; this call's curves
    return derive()


#: Light sets whose tables (:func:`_world_tables`) a map keeps.
_TABLES_KEPT = 4


def _world_tables(ordered: LandmarkMap, lights, masks, union, normals, graded, lighting: str, mounted: bool,
                  kept: bool):  # fmt: skip
    """What the world-fixed lights give each landmark, whatever the pose, over the spatially ordered map:

    lit_world  : (2L,) bool, ⋃ P_illum per landmark and side (:func:`lidia_core.lights.world_lit_sides`)
    irradiance : (2L,) float64 per landmark and side, or None without normals
    detect     : (2L,) float64, d(E) of that irradiance when no camera-mounted light adds to it, else empty

    O(L) work per light set; with ``kept`` (the masks come from a cache, the same arrays each call) the tables are
    kept with the map for the last few light sets, keyed by those arrays, the normals, the rule and the curves.
    """
    def derive():
        if lighting == "paper":  # both sides read the union (kept with the map for the last light sets)
            lit_world = union
        else:
            lit_world = world_lit_sides(lights, masks, ordered.points, normals, lighting).ravel()
        irradiance = detect = None
        if normals is not None:
            irradiance = world_irradiance_table(lights, masks, ordered.points, normals).ravel()
            # d(E) of the world lights alone; with camera-mounted lights E is only known per pair
            detect = detectability(irradiance, graded) if not mounted else _EMPTY
        return lit_world, irradiance, detect if detect is not None else _EMPTY

    if not kept:
        return derive()
    key = (tuple(id(m) for m in masks), id(normals), lighting, graded, mounted)
    return ordered.kept("world tables", key, (*masks, normals), derive, _TABLES_KEPT)


def score_from_position(
    visible: LandmarkMap,
    scene: Scene | None,
    camera: Camera,
    T_cw: np.ndarray,
    lights: tuple[Light, ...],
    *,
    metric: str,
    perturbation: str,
    light_masks: MaskProvider | None,
    normals: np.ndarray | None,
    graded: GradedParams | None,
    lighting: str,
    include_landmark_ids: bool = False,
    select_weighted: bool = False,
) -> ScoreResult:
    """:func:`score` of poses that share one camera centre, over the landmarks known to be unoccluded from it
    (view selection: every orientation at a position sees the same unoccluded landmarks, whose occlusion rays the
    caller casts once). The same chunks and kernels as :func:`score`, without the occlusion rays.

    visible  : the map of those landmarks; T_cw : (B, 4, 4) float64, every pose with the same camera centre
    lights, metric, perturbation, lighting : already checked; light_masks : masks over ``visible``
    normals  : (V, 3) float64 unit normals of ``visible``, or None
    select_weighted : ``lidia_ids`` lists the landmarks of positive graded weight instead of P_LIDIA
    returns  : :class:`ScoreResult` (``n_rays``: the camera-mounted lights' rays; ``inside_mesh`` all False:
               the caller checks its one position)
    """
    T = validate_poses_T_cw(T_cw)
    normals, graded = _ordered_normals(visible, scene, normals, graded)
    job, order = _score_job(visible, scene, camera, lights, metric, perturbation, include_landmark_ids,
                            light_masks, normals, graded, lighting)  # fmt: skip
    job.occlusion, job.select_weighted = False, select_weighted
    parts = _run_poses(job, T, CHUNK_PAIRS, False)
    return _score_result(visible, T, job, order, parts, inside=np.zeros(T.shape[0], dtype=bool))


def _score_result(
    landmarks: LandmarkMap, T: np.ndarray, job: _Job, order: np.ndarray | None, parts: list, inside=None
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
        inside_mesh=inside if inside is not None else _inside_mesh(scene, T),
    )


def _inside_mesh(scene: Scene | None, T: np.ndarray) -> np.ndarray:
    """(B,) bool: whether each pose's camera centre lies inside a closed part of the mesh."""
    return scene.inside_closed(camera_centers(T)) if scene is not None else np.zeros(T.shape[0], dtype=bool)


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
    shared = _SharedSets(list(jobs)) if jobs else None
    nbytes = sum(job.lit_world.nbytes for job in jobs) + (shared.nbytes if shared is not None else 0)
    order = made[0][1] if made else None
    return PreparedLightSets(landmarks, scene, camera, len(jobs), jobs, order, shared, nbytes)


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
    additions in the same order. ``n_rays`` of each result counts the rays :func:`score` would cast for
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
    landmarks, jobs = prepared.landmarks, prepared.jobs
    B, n_landmarks = T.shape[0], len(landmarks)
    parts: list[list] = [[] for _ in jobs]
    if jobs:
        workers = worker_count()
        plan = chunk_plan(B, n_landmarks, chunk_pairs, MIN_TASK_PAIRS, 2 * workers)
        results = run_chunks(_shared_chunk_task, prepared.shared, T, plan, workers)
        for (a, b, *_), per_set in zip(plan, results):
            for k, part in enumerate(per_set):
                parts[k].append((a, b, part))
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
    """The jobs of :func:`score_light_sets`; those with world-fixed lights only are summed together by
    :func:`lidia_core.kernels.accumulate_sets` (their lit masks and detectability tables stacked), the others
    (with camera-mounted lights) one by one on the same pairs."""

    def __init__(self, jobs: list[_Job]):
        self.jobs = jobs
        self.world_only = [i for i, job in enumerate(jobs) if not job.mounted]
        self.with_mounted = [i for i, job in enumerate(jobs) if job.mounted]
        group = [jobs[i] for i in self.world_only]
        # landmark-major (2L, K), both sides of each landmark: a pair reads every set's values from one row
        self.lit_sets = np.stack([job.lit_world for job in group], axis=1) if group else None
        graded = bool(group) and group[0].graded is not None
        self.detect_sets = np.stack([job.world_detectability for job in group], axis=1) if graded else np.zeros((0, 0))
        for job in group:  # read from the stacks only: their own copies would double the memory
            job.world_irradiance = job.world_detectability = None
        self.nbytes = self.detect_sets.nbytes + (self.lit_sets.nbytes if group else 0)
        self.nbytes += sum(jobs[i].world_irradiance.nbytes + jobs[i].world_detectability.nbytes
                           for i in self.with_mounted if jobs[i].world_irradiance is not None)  # fmt: skip


def _shared_chunk_task(shared: _SharedSets, T_cw: np.ndarray, l0: int, l1: int) -> list[dict]:
    """One chunk for several light sets: its pairs and occlusion rays once (the rays do not
    depend on the light), then every set's sums on them: the world-lit sets in one pass, the others one by one."""
    jobs = shared.jobs
    prepared = _prepare_chunk(jobs[0], T_cw, l0, l1, here=True)
    out: list[dict | None] = [None] * len(jobs)
    for i in shared.with_mounted:
        out[i] = _score_chunk(jobs[i], T_cw, prepared)
    if shared.world_only:
        for i, part in zip(shared.world_only, _world_sets_chunk(shared, T_cw, prepared)):
            out[i] = part
    return out


def _world_sets_chunk(shared: _SharedSets, T_cw: np.ndarray, prepared) -> list[dict]:
    """:func:`_score_chunk` of each world-lit set of ``shared``, in one compiled pass over the pairs."""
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
        job.normals if graded else _NONE_VECTORS, shared.detect_sets, job.view_curve, full, sums, fims, n_geo,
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


def scene_constants(ordered: LandmarkMap, scene: Scene | None) -> tuple:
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


