"""View selection (paper §VI): the best viewing direction from a fixed camera position.

Frames and units: world frame, metres, radians. Candidate orientations are cameras looking along the
directions of a Fibonacci lattice (:func:`lidia_core.geometry.fibonacci_sphere`), with the roll convention of
:func:`lidia_core.geometry.look_rotations` (image up towards world +z). A non-square image is also tried at
rolls of 45°, 90° and 135° unless ``rolls`` says otherwise.

The information of a landmark depends only on the camera position and the landmark (see
:mod:`lidia_core.information`), and so does its occlusion: one ray per landmark serves every orientation.
Each orientation then costs four half-space tests per unoccluded landmark and one matrix product.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from lidia_core import culling
from lidia_core.errors import InvalidInput
from lidia_core.fov import fov_mask_relative32
from lidia_core.geometry import Camera, as_finite_array, fibonacci_sphere, look_poses_T_cw
from lidia_core.information import check_metric, check_perturbation, fim_metric, pair_fim, pair_trace
from lidia_core.kernels import MIN_SQ_DISTANCE
from lidia_core.landmarks import LandmarkMap
from lidia_core.lightmasks import MaskProvider, world_masks
from lidia_core.lights import (
    Light,
    check_lighting,
    check_lights,
    lit_by_mounted_light,
    mounted_light_in_world,
    reaches_seen_side,
    shadow_length,
    world_lit_sides,
)
from lidia_core.photometry import (
    GradedParams,
    detectability,
    facing_light,
    graded_inputs,
    irradiance_from_facing,
    view_weight,
    world_irradiance_table,
)
from lidia_core.quality import score
from lidia_core.raycast import Scene, blas_single_threaded, thread_pool, worker_count

PREDICTORS = ("lidia", "fif")

_ORIENTATION_CHUNK_PAIRS = 1 << 21


@dataclass(frozen=True, eq=False)
class ViewChoice:
    """The best orientation under one predictor: its pose ``T_cw (4, 4) float64``, direction (3,), roll (rad)."""

    T_cw: np.ndarray
    direction: np.ndarray
    roll: float
    quality: float
    index: int


@dataclass(frozen=True, eq=False)
class BestViewResult:
    """Qualities of every candidate orientation and the best one per predictor.

    directions : (N, 3) float64 unit; rolls : (R,) float64 radians
    lidia, fif : (N, R) float64 qualities; graded : (N, R) or None without normals
    best       : {"lidia": ViewChoice, "fif": ViewChoice} (and "graded" with normals)
    n_rays     : the selection's occlusion and light rays (not those of :func:`lidia_core.score` re-scoring the
                 winners for their reported quality)
    lighting   : the lighting rule applied ("paper" where "side" was asked for without normals)
    """

    position: np.ndarray
    directions: np.ndarray
    rolls: np.ndarray
    lidia: np.ndarray
    fif: np.ndarray
    graded: np.ndarray | None
    best: dict[str, ViewChoice]
    metric: str
    perturbation: str
    n_rays: int
    lighting: str = "paper"


def _may_see(directions: np.ndarray, offsets32: np.ndarray, camera: Camera) -> np.ndarray:
    """(N,) bool: False for directions whose field of view cannot contain any of the landmarks.

    The landmarks' bearings lie in a cone (axis a, half-angle β); the image's corners lie within γ of the
    optical axis. A direction further than β + γ from a sees none of them (a small margin absorbs rounding).
    """
    if offsets32.shape[0] == 0:
        return np.zeros(directions.shape[0], dtype=bool)
    bearings = offsets32.astype(np.float64)
    bearings /= np.linalg.norm(bearings, axis=1, keepdims=True)
    axis = bearings.sum(axis=0)
    norm = np.linalg.norm(axis)
    if norm < 1e-9:
        return np.ones(directions.shape[0], dtype=bool)
    axis /= norm
    beta = float(np.arccos(np.clip(bearings @ axis, -1.0, 1.0)).max())
    gamma = float(np.arctan(np.hypot(max(camera.cx, camera.width - camera.cx) / camera.fx,
                                     max(camera.cy, camera.height - camera.cy) / camera.fy)))  # fmt: skip
    limit = beta + gamma + 1e-6
    if limit >= np.pi:
        return np.ones(directions.shape[0], dtype=bool)
    return directions @ axis >= np.cos(limit)


#: Orientations whose quality is within this relative distance of the best one tie.
TIE_TOLERANCE = 1e-9


def _tie_break(q: np.ndarray, T_all: np.ndarray, offsets32: np.ndarray, camera: Camera, lit_in_view, stop=None) -> int:
    """The best orientation; among those within a relative 1e-9 of the best, the one that centres its chosen
    landmarks: whose optical axis is nearest the mean bearing of the landmarks it counts. Remaining ties go to
    the first in lattice order.

    The information depends on the camera position and on which landmarks are seen, not otherwise on the
    rotation, so many orientations at one position tie exactly (the whole object in view, say). The tied
    orientations are taken in chunks of at most ``_ORIENTATION_CHUNK_PAIRS`` (orientation, landmark) pairs, so
    memory stays bounded however many tie; ``stop()`` is called between chunks.
    """
    top = float(np.max(q))
    if not np.isfinite(top):
        ties = np.flatnonzero(q == top)
    else:
        ties = np.flatnonzero(q >= top - TIE_TOLERANCE * max(abs(top), 1e-300))
    if ties.size <= 1:
        return int(np.argmax(q))
    bearings = offsets32 / np.linalg.norm(offsets32, axis=1, keepdims=True)
    per_chunk = max(1, _ORIENTATION_CHUNK_PAIRS // max(1, offsets32.shape[0]))
    centring = np.empty(ties.size)
    for a in range(0, ties.size, per_chunk):
        if stop is not None:
            stop()
        T = T_all[ties[a : a + per_chunk]]
        mask = fov_mask_relative32(offsets32, T, camera)
        if lit_in_view is not None:
            mask, _ = lit_in_view(T, mask)
        mean_bearing = mask.astype(np.float32) @ bearings  # (M, 3): one product for the chunk's orientations
        norm = np.linalg.norm(mean_bearing, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            centring[a : a + per_chunk] = np.where(
                norm > 0, np.einsum("mi,mi->m", T[:, 2, :3], mean_bearing) / norm, -np.inf
            )
    return int(ties[int(np.argmax(centring))])


def default_rolls(camera: Camera) -> np.ndarray:
    """Rolls tried per direction: 0 for a square image, else 0°, 45°, 90°, 135° (radians)."""
    if camera.width == camera.height:
        return np.zeros(1)
    return np.deg2rad([0.0, 45.0, 90.0, 135.0])


@blas_single_threaded
def best_view(
    landmarks: LandmarkMap,
    scene: Scene | None,
    camera: Camera,
    position,
    lights: Sequence[Light] = (),
    *,
    n_directions: int = 1000,
    directions=None,
    rolls=None,
    metric: str = "trace",
    perturbation: str = "camera",
    light_masks: MaskProvider | None = None,
    normals=None,
    graded: GradedParams | None = None,
    lighting: str = "side",
    visibility: str = "exact",
    stop: Callable[[], None] | None = None,
) -> BestViewResult:
    """Score every lattice direction (× roll) at one position and pick the best under LIDIA and under FIF.

    position   : (3,) float64, world; refused (InvalidInput) inside a closed part of the mesh
    directions : (N, 3) float64 to use instead of the Fibonacci lattice of ``n_directions``
    rolls      : (R,) float64 radians, default :func:`default_rolls`
    normals    : (L, 3) float64 landmark normals: adds the graded model as a third predictor
    perturbation, lighting : as :func:`lidia_core.score` (defaults "camera" and "side")
    visibility : "exact" (one occlusion ray per landmark) or "fast" (landmarks culled in bulk first by the depth
                 grids of a cube map at the position, :func:`lidia_core.culling.panorama_candidates`)
    Each best view's ``quality`` is :func:`lidia_core.score` of its pose, computed by it (the same rays, the
    same sums): re-scoring the returned pose gives the same number, bit for bit.
    Ties (within a relative 1e-9 of the best) go to the orientation whose optical axis is nearest the mean
    bearing of the landmarks it counts (it centres them in the image), then to the first in lattice order
    (direction-major, then roll).
    stop       : called between chunks of orientations; it raises (e.g. :class:`lidia_core.errors.Cancelled`)
                 to end the work early. Memory is bounded by the chunks plus O(N · R) for the poses and qualities.
    """
    if not isinstance(landmarks, LandmarkMap):
        raise InvalidInput("landmarks", "expected a LandmarkMap")
    if not isinstance(camera, Camera):
        raise InvalidInput("camera", "expected a Camera")
    C = as_finite_array(position, "position", (3,))
    if scene is not None and scene.inside_closed(C[None])[0]:
        raise InvalidInput("position", "lies inside a closed part of the mesh: a camera there sees only its inside")
    lights = check_lights(lights)
    metric = check_metric(metric)
    perturbation = check_perturbation(perturbation)
    lighting = check_lighting(lighting)
    if directions is None:
        dirs = fibonacci_sphere(n_directions)
    else:
        dirs = as_finite_array(directions, "directions", (None, 3))
        norms = np.linalg.norm(dirs, axis=1)
        if dirs.shape[0] == 0 or np.any(norms < 1e-12):
            raise InvalidInput("directions", "need at least one non-zero direction")
        dirs = dirs / norms[:, None]
    roll_list = default_rolls(camera) if rolls is None else as_finite_array(rolls, "rolls", (None,))
    if roll_list.shape[0] == 0:
        raise InvalidInput("rolls", "need at least one roll")
    normals, graded = graded_inputs(normals, graded, len(landmarks), scene is not None)
    culled = culling.applies(culling.check_visibility(visibility), landmarks) and scene is not None
    applied = lighting if normals is not None else "paper"

    points = landmarks.points
    v = points - C
    candidate = np.einsum("ij,ij->i", v, v) >= MIN_SQ_DISTANCE  # not at the camera centre
    n_rays = 0
    if culled:
        may_see, n_rays = culling.panorama_candidates(landmarks, scene, C, camera)
        candidate &= may_see
    if scene is not None:
        idx = np.flatnonzero(candidate)
        candidate[idx] = ~scene.occluded_segments(points[idx], np.broadcast_to(C, (idx.size, 3)))
        n_rays += int(idx.size)
    g = np.flatnonzero(candidate)
    Xg = points[g]
    world = [li for li in lights if li.frame == "world"]
    masks_g = [mask[g] for mask in world_masks(landmarks, scene, world, light_masks)]
    # At one position each landmark shows the camera one side of its surface: the lights that reach that side.
    lit_sides = world_lit_sides(world, masks_g, Xg, None if normals is None else normals[g], applied)
    seen_back = np.zeros(g.size, dtype=np.intp)
    if normals is not None:
        seen_back = (np.einsum("ij,ij->i", normals[g], Xg - C) > 0).astype(np.intp)
    lit_g = lit_sides[np.arange(g.size), seen_back]
    mounted = tuple(light for light in lights if light.frame == "camera")
    if metric == "trace":
        info = pair_trace(Xg, C, landmarks.sigma, perturbation)[:, None]
    else:
        # About the position (lever arms X − C), well conditioned wherever the world origin is; to_metric
        # takes the world perturbation's back to the origin (see lidia_core.information).
        info = pair_fim(Xg, C, landmarks.sigma, "camera").reshape(-1, 36)
    length = shadow_length(landmarks, scene)
    offsets = Xg - C  # (G, 3) float64, camera → landmark
    use_graded = normals is not None
    if use_graded:
        # At one position the world lights' irradiance and the view angle of each landmark are fixed.
        n_g = normals[g]
        nv = np.einsum("ij,ij->i", n_g, offsets)  # > 0: the camera sees the back of the surface
        back = nv > 0
        view_g = view_weight(np.abs(nv) / np.linalg.norm(offsets, axis=1), graded)
        n_face = np.where(back[:, None], -n_g, n_g)  # normals turned towards the camera
        table = world_irradiance_table(world, masks_g, Xg, n_g)
        e_world = table[np.arange(g.size), back.astype(np.intp)]

    def in_view(T: np.ndarray, mask: np.ndarray, want_graded: bool):
        """Given the FoV mask (M, G) of poses T (M, 4, 4): the (M, G) bool mask of landmarks in view and lit by
        some light, the (M, G) float64 graded weights (0 out of view) when ``want_graded``, and the rays cast.
        Each camera-mounted light casts once for both models."""
        lit = mask & lit_g
        E = np.broadcast_to(e_world, mask.shape).copy() if want_graded else None
        cast = 0
        for light in mounted:
            directions, positions = mounted_light_in_world(light, T)
            o_idx, l_idx = np.nonzero(mask if want_graded else mask & ~lit)
            if want_graded or (use_graded and applied == "side"):
                normal_facing = facing_light(
                    n_face[l_idx], Xg[l_idx], directions[o_idx], None if positions is None else positions[o_idx]
                )
                if applied == "side":  # it lights nothing unless it reaches the side the camera sees
                    reach = 1.0 if positions is None else np.linalg.norm(positions[o_idx] - Xg[l_idx], axis=1)
                    keep = np.flatnonzero(reaches_seen_side(normal_facing, reach))
                else:
                    keep = np.flatnonzero(~lit[o_idx, l_idx] | (normal_facing > 0))
                o_idx, l_idx, normal_facing = o_idx[keep], l_idx[keep], normal_facing[keep]
            if o_idx.size == 0:
                continue
            got, k = lit_by_mounted_light(
                Xg[l_idx], light, directions[o_idx], None if positions is None else positions[o_idx], scene,
                length, viewing_segment_free=True, threads=1,
            )  # fmt: skip
            cast += k
            o, lm = o_idx[got], l_idx[got]
            lit[o, lm] = True
            if want_graded:  # each (orientation, landmark) pair appears once per light
                E[o, lm] += irradiance_from_facing(
                    light, normal_facing[got], Xg[lm], None if positions is None else positions[o]
                )
        weights = np.where(mask, detectability(E, graded) * view_g, 0.0) if want_graded else None
        return lit, weights, cast

    n_rolls = roll_list.shape[0]
    n_orient = dirs.shape[0] * n_rolls
    T_all = look_poses_T_cw(C, np.repeat(dirs, n_rolls, axis=0), np.tile(roll_list, dirs.shape[0]))
    offsets32 = np.ascontiguousarray(offsets, dtype=np.float32)
    # Without camera-mounted lights one product gives every predictor: [info, info · lit, info · w] (G, 2k or 3k).
    both = None
    if not mounted:
        columns = [info, info * lit_g[:, None]]
        if use_graded:
            columns.append(info * (detectability(e_world, graded) * view_g)[:, None])
        both = np.concatenate(columns, axis=1)

    k_info = info.shape[1]
    about = C if perturbation == "world" else None

    def to_metric(raw):
        return raw[:, 0] if metric == "trace" else fim_metric(raw.reshape(-1, 6, 6), metric, about)

    def run(idx: np.ndarray):
        if stop is not None:
            stop()
        fif_part, lidia_part, graded_part, cast = run_raw(idx)
        # Each chunk's 6 × 6 sums are reduced to their metric at once: O(N · R) floats are kept, not 36 × that.
        return to_metric(fif_part), to_metric(lidia_part), (to_metric(graded_part) if use_graded else None), cast

    def run_raw(idx: np.ndarray):
        T = T_all[idx]
        mask = fov_mask_relative32(offsets32, T, camera)
        if both is not None:
            q = mask.astype(np.float64) @ both
            return q[:, :k_info], q[:, k_info : 2 * k_info], (q[:, 2 * k_info :] if use_graded else None), 0
        lit, weights, cast = in_view(T, mask, use_graded)
        graded_q = weights @ info if use_graded else None
        return mask.astype(np.float64) @ info, lit.astype(np.float64) @ info, graded_q, cast

    # Orientations that cannot see a single unoccluded landmark are skipped: their set is empty.
    candidates = np.flatnonzero(np.repeat(_may_see(dirs, offsets32, camera), n_rolls))
    per_chunk = max(1, _ORIENTATION_CHUNK_PAIRS // max(1, g.size))
    spans = [candidates[a : a + per_chunk] for a in range(0, candidates.size, per_chunk)]
    if len(spans) > 1 and worker_count() > 1:
        parts = list(thread_pool().map(run, spans))
    else:
        parts = [run(span) for span in spans]
    # An orientation that sees nothing has empty sums: its metric is that of the zero matrix.
    empty = to_metric(np.zeros((1, k_info)))[0]
    fif_q = np.full(n_orient, empty)
    lidia_q = np.full(n_orient, empty)
    graded_q = np.full(n_orient, empty) if use_graded else None
    for span, (fif_part, lidia_part, graded_part, cast) in zip(spans, parts):
        fif_q[span], lidia_q[span] = fif_part, lidia_part
        if use_graded:
            graded_q[span] = graded_part
        n_rays += cast

    counted = {
        "fif": None,
        "lidia": lambda T, mask: (in_view(T, mask, False)[0], 0),
        "graded": lambda T, mask: (in_view(T, mask, True)[1] > 0, 0),
    }
    best = {}
    rescored: dict[int, object] = {}
    for name, q in (("lidia", lidia_q), ("fif", fif_q), ("graded", graded_q)):
        if q is None:
            continue
        k = _tie_break(q, T_all, offsets32, camera, counted[name], stop)
        # Report the winner's quality as score() gives it for that pose alone: one implementation of the rays and
        # the sums, so a user who re-scores the returned pose reads the same number.
        if k not in rescored:
            rescored[k] = score(
                landmarks, scene, camera, T_all[k : k + 1], lights, metric=metric, perturbation=perturbation,
                light_masks=light_masks, normals=normals, graded=graded, lighting=lighting, visibility=visibility,
            )  # fmt: skip
        quality = float(getattr(rescored[k], name)[0])
        best[name] = ViewChoice(
            T_cw=T_all[k],
            direction=dirs[k // roll_list.shape[0]],
            roll=float(roll_list[k % roll_list.shape[0]]),
            quality=quality,
            index=k,
        )
    shape = (dirs.shape[0], roll_list.shape[0])
    return BestViewResult(
        position=C,
        directions=dirs,
        rolls=roll_list,
        lidia=lidia_q.reshape(shape),
        fif=fif_q.reshape(shape),
        graded=graded_q.reshape(shape) if use_graded else None,
        best=best,
        metric=metric,
        perturbation=perturbation,
        n_rays=n_rays,
        lighting=applied,
    )
