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
from lidia_core.chunks import run_chunks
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
    world_lit_sides,
)
from lidia_core.photometry import (
    GradedParams,
    detectability,
    graded_inputs,
    view_weight,
    world_irradiance_table,
)
from lidia_core.quality import score, score_from_position
from lidia_core.raycast import Scene, blas_single_threaded, worker_count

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


def _tie_break(q: np.ndarray, T_all: np.ndarray, offsets32: np.ndarray, counted, stop=None) -> int:
    """The best orientation; among those within a relative 1e-9 of the best, the one that centres its chosen
    landmarks: whose optical axis is nearest the mean bearing of the landmarks it counts. Remaining ties go to
    the first in lattice order.

    The information depends on the camera position and on which landmarks are seen, not otherwise on the
    rotation, so many orientations at one position tie exactly (the whole object in view, say). The tied
    orientations are taken in chunks of at most ``_ORIENTATION_CHUNK_PAIRS`` (orientation, landmark) pairs, so
    memory stays bounded however many tie; ``stop()`` is called between chunks. ``counted(T)`` gives the
    (M, G) bool mask of the landmarks orientations T (M, 4, 4) count.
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
        mask = counted(T)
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
    C, dirs, roll_list = _view_inputs(landmarks, scene, camera, position, n_directions, directions, rolls)
    lights = check_lights(lights)
    metric = check_metric(metric)
    perturbation = check_perturbation(perturbation)
    lighting = check_lighting(lighting)
    normals, graded = graded_inputs(normals, graded, len(landmarks), scene is not None)
    culled = culling.applies(culling.check_visibility(visibility), landmarks) and scene is not None

    g, n_rays = _unoccluded_from(landmarks, scene, camera, C, culled)
    n_rolls = roll_list.shape[0]
    n_orient = dirs.shape[0] * n_rolls
    T_all = look_poses_T_cw(C, np.repeat(dirs, n_rolls, axis=0), np.tile(roll_list, dirs.shape[0]))
    at = _Orientations(landmarks, scene, camera, C, g, lights, metric, perturbation, light_masks, normals, graded,
                       lighting)  # fmt: skip
    # Orientations that cannot see a single unoccluded landmark are skipped: their set is empty.
    candidates = np.flatnonzero(np.repeat(_may_see(dirs, at.offsets32, camera), n_rolls))
    qualities, cast = at.qualities(T_all, candidates, n_orient, stop)
    n_rays += cast

    best = {}
    rescored: dict[int, object] = {}
    for name, q in qualities.items():
        k = _tie_break(q, T_all, at.offsets32, lambda T, name=name: at.counted(name, T), stop)
        # Report the winner's quality as score() gives it for that pose alone: one implementation of the rays and
        # the sums, so a user who re-scores the returned pose reads the same number.
        if k not in rescored:
            rescored[k] = score(
                landmarks, scene, camera, T_all[k : k + 1], lights, metric=metric, perturbation=perturbation,
                light_masks=light_masks, normals=normals, graded=graded, lighting=lighting, visibility=visibility,
            )  # fmt: skip
        best[name] = ViewChoice(
            T_cw=T_all[k],
            direction=dirs[k // n_rolls],
            roll=float(roll_list[k % n_rolls]),
            quality=float(getattr(rescored[k], name)[0]),
            index=k,
        )
    shape = (dirs.shape[0], n_rolls)
    return BestViewResult(
        position=C,
        directions=dirs,
        rolls=roll_list,
        lidia=qualities["lidia"].reshape(shape),
        fif=qualities["fif"].reshape(shape),
        graded=qualities["graded"].reshape(shape) if "graded" in qualities else None,
        best=best,
        metric=metric,
        perturbation=perturbation,
        n_rays=n_rays,
        lighting=at.lighting,
    )


def _view_inputs(landmarks, scene, camera, position, n_directions, directions, rolls) -> tuple:
    """best_view's map, position and candidate directions checked: the position C (3,), the unit directions
    (N, 3) and the rolls (R,) float64."""
    if not isinstance(landmarks, LandmarkMap):
        raise InvalidInput("landmarks", "expected a LandmarkMap")
    if not isinstance(camera, Camera):
        raise InvalidInput("camera", "expected a Camera")
    C = as_finite_array(position, "position", (3,))
    if scene is not None and scene.inside_closed(C[None])[0]:
        raise InvalidInput("position", "lies inside a closed part of the mesh: a camera there sees only its inside")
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
    return C, dirs, roll_list


def _unoccluded_from(landmarks: LandmarkMap, scene: Scene | None, camera: Camera, C: np.ndarray, culled: bool):
    """The landmarks a camera at C may see in some orientation: not at C, and unoccluded from it (one ray each;
    in the fast mode, only those the cube map's depth grids leave). Returns their indices (G,) int64 and the rays
    cast."""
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
    return np.flatnonzero(candidate), n_rays


class _Orientations:
    """The predictors of the orientations at one position, over the G landmarks unoccluded from it.

    The information of a landmark depends only on the position, and so does what the world-fixed lights give it:
    without camera-mounted lights each orientation's sums are one product of its field-of-view mask with the
    landmarks' columns ``[info, info · lit, info · w]``. Camera-mounted lights depend on the orientation: the
    orientations are then scored by :func:`lidia_core.quality.score_from_position`, the chunks and kernels of
    :func:`lidia_core.score` without the occlusion rays.
    """

    def __init__(self, landmarks, scene, camera, C, g, lights, metric, perturbation, light_masks, normals, graded,
                 lighting):  # fmt: skip
        self.scene, self.camera, self.metric, self.lights = scene, camera, metric, lights
        self.perturbation, self.lighting_asked = perturbation, lighting
        self.lighting = lighting if normals is not None else "paper"
        self.graded = graded if normals is not None else None
        self.about = C if perturbation == "world" else None
        Xg = landmarks.points[g]
        offsets = Xg - C  # (G, 3) float64, camera → landmark
        self.offsets32 = np.ascontiguousarray(offsets, dtype=np.float32)
        world = [light for light in lights if light.frame == "world"]
        masks_g = [mask[g] for mask in world_masks(landmarks, scene, world, light_masks)]
        normals_g = None if normals is None else normals[g]
        self.mounted = any(light.frame == "camera" for light in lights)
        if self.mounted:
            by_key = {light.key: mask for light, mask in zip(world, masks_g)}
            self.visible = LandmarkMap(Xg, np.arange(g.size), landmarks.sigma)
            self.masks = lambda light: by_key[light.key]
            self.normals_g = normals_g
            return
        # At one position each landmark shows the camera one side of its surface: the lights that reach that side.
        lit_sides = world_lit_sides(world, masks_g, Xg, normals_g, self.lighting)
        seen_back = np.zeros(g.size, dtype=np.intp)
        if normals_g is not None:
            nv = np.einsum("ij,ij->i", normals_g, offsets)  # > 0: the camera sees the back of the surface
            seen_back = (nv > 0).astype(np.intp)
        self.lit_g = lit_sides[np.arange(g.size), seen_back]
        if metric == "trace":
            info = pair_trace(Xg, C, landmarks.sigma, perturbation)[:, None]
        else:
            # About the position (lever arms X − C), well conditioned wherever the world origin is; _metric takes
            # the world perturbation's back to the origin (see lidia_core.information).
            info = pair_fim(Xg, C, landmarks.sigma, "camera").reshape(-1, 36)
        self.k_info = info.shape[1]
        columns = [info, info * self.lit_g[:, None]]
        self.weights_g = None
        if normals_g is not None:
            # The world lights' irradiance and the view angle of each landmark are fixed at one position.
            e_world = world_irradiance_table(world, masks_g, Xg, normals_g)[np.arange(g.size), seen_back]
            view = view_weight(np.abs(nv) / np.linalg.norm(offsets, axis=1), graded)
            self.weights_g = detectability(e_world, graded) * view
            columns.append(info * self.weights_g[:, None])
        self.columns = np.concatenate(columns, axis=1)

    @property
    def names(self) -> tuple[str, ...]:
        return ("lidia", "fif") + (("graded",) if self.graded is not None else ())

    def _metric(self, raw: np.ndarray) -> np.ndarray:
        return raw[:, 0] if self.metric == "trace" else fim_metric(raw.reshape(-1, 6, 6), self.metric, self.about)

    def _scored(self, T: np.ndarray, ids: bool = False, select_weighted: bool = False):
        return score_from_position(
            self.visible, self.scene, self.camera, T, self.lights, metric=self.metric,
            perturbation=self.perturbation, light_masks=self.masks, normals=self.normals_g, graded=self.graded,
            lighting=self.lighting_asked, include_landmark_ids=ids, select_weighted=select_weighted,
        )  # fmt: skip

    def _chunk(self, T: np.ndarray, stop) -> tuple[dict, int]:
        """The predictors of orientations T (M, 4, 4) and the rays they cast."""
        if stop is not None:
            stop()
        if self.mounted:
            r = self._scored(T)
            return {name: getattr(r, name) for name in self.names}, r.n_rays
        q = fov_mask_relative32(self.offsets32, T, self.camera).astype(np.float64) @ self.columns
        k = self.k_info
        # Each chunk's 6 × 6 sums are reduced to their metric at once: O(N · R) floats are kept, not 36 × that.
        raw = {"fif": q[:, :k], "lidia": q[:, k : 2 * k], "graded": q[:, 2 * k :]}
        return {name: self._metric(raw[name]) for name in self.names}, 0

    def qualities(self, T_all: np.ndarray, candidates: np.ndarray, n_orient: int, stop) -> tuple[dict, int]:
        """Every predictor's quality of each of the ``n_orient`` orientations (N · R,) float64 (the candidates
        scored, the others seeing nothing), in chunks of at most ``_ORIENTATION_CHUNK_PAIRS`` pairs on the pool;
        and the rays cast."""
        per_chunk = max(1, _ORIENTATION_CHUNK_PAIRS // max(1, self.offsets32.shape[0]))
        plan = [(a, min(a + per_chunk, candidates.size), 0, 0) for a in range(0, candidates.size, per_chunk)]
        # Camera-mounted lights score each chunk on the pool themselves.
        workers = 1 if self.mounted else worker_count()
        parts = run_chunks(lambda _, T, l0, l1: self._chunk(T, stop), None, T_all[candidates], plan, workers)
        # An orientation that sees nothing has empty sums: its metric is that of the zero matrix.
        empty = self._metric(np.zeros((1, 1 if self.metric == "trace" else 36)))[0]
        out = {name: np.full(n_orient, empty) for name in self.names}
        for (a, b, *_), (part, _) in zip(plan, parts):
            for name in self.names:
                out[name][candidates[a:b]] = part[name]
        return out, sum(cast for _, cast in parts)

    def counted(self, name: str, T: np.ndarray) -> np.ndarray:
        """(M, G) bool: the landmarks each orientation T (M, 4, 4) counts under a predictor (in view; for LIDIA
        also lit, for the graded model of positive weight), for the tie-break."""
        if not self.mounted or name == "fif":
            mask = fov_mask_relative32(self.offsets32, T, self.camera)
            if name == "fif":
                return mask
            return mask & (self.lit_g if name == "lidia" else self.weights_g > 0)[None]
        r = self._scored(T, ids=True, select_weighted=name == "graded")
        mask = np.zeros((T.shape[0], self.offsets32.shape[0]), dtype=bool)
        for row, ids in enumerate(r.lidia_ids):
            mask[row, ids] = True
        return mask
