"""The fast visibility mode: cull landmarks in bulk before any occlusion ray.

Frames and units: world frame, metres; the depth grid's values are z-depths in the camera frame, metres.

The exact mode casts one ray per landmark in the field of view; on a large open map (a city seen from the street)
almost all of those are hidden, and the cost grows with the map's area while the camera sees a few hundred
landmarks. The fast mode casts, per pose, a coarse grid of camera rays first (one every ``DEPTH_TEXEL_PX`` pixels,
1,271 for a 640 × 480 image), and samples again ``FINE_STEPS`` times finer the texels at a corner of which the
surface seen is not one plane (the inverse depth of a plane is affine in the image, so its second differences
vanish; at an edge, a gap, a crease or a curved surface they do not). It then walks a tree of boxes over the
landmarks (:class:`LandmarkTree`, built once per map):

- a box outside the field of view is dropped (exact: the four half-spaces of eq. 20);
- a box whose nearest depth lies beyond the farthest grid depth over its image footprint is dropped (read from a
  max pyramid of the grid at the finer resolution, so a large box costs as little as a small one);
- in the leaves, a landmark behind the surface of its grid cell (the largest depth at the cell's corners: over a
  plane, the depth lies between its corners') is dropped, except in cells where the surface bends;
- every landmark left gets its exact occlusion ray, as in the exact mode, in the same order.

So the fast mode's P_geo is the exact one except for a landmark seen only through a gap between grid points (of
the finer grid where the surface bends), or a box seen past an edge in its footprint that the grid points miss:
no feature detector would find a landmark in a gap of a few pixels either, but the exact mode counts it. It never
adds one. Where the culling is right the results are the exact mode's bit for bit: the same rays, summed in the
same order. ``bench/bench_city.py`` measures how often it is wrong.

Nothing can be culled where the whole object is in view (a spacecraft). Below ``FAST_MIN_LANDMARKS`` landmarks
the fast mode runs the exact one; above, :func:`lidia_core.quality.score` scores the first poses of a batch with
culling and the rest exactly if culling cast more than ``CULLING_PAYS`` of the exact mode's rays there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lidia_core import kernels
from lidia_core.errors import InvalidInput
from lidia_core.geometry import Camera, frozen
from lidia_core.landmarks import LandmarkMap
from lidia_core.raycast import Scene

#: The visibility modes of :func:`lidia_core.quality.score`, :func:`lidia_core.viewpoint.best_view` and the planners.
VISIBILITY_MODES = ("exact", "fast")

#: Spacing of the depth grid, image pixels.
DEPTH_TEXEL_PX = 16

#: Steps of the finer grid over a texel where the surface bends (its spacing is DEPTH_TEXEL_PX / FINE_STEPS).
FINE_STEPS = 3

#: Landmarks per leaf of the landmark tree.
LEAF_SIZE = 16

#: Maps with fewer landmarks are scored exactly in the fast mode (nothing to gain against the grid's rays).
FAST_MIN_LANDMARKS = 20_000

#: The poses of a batch scored first to learn whether culling pays …
PROBE_POSES = 8
#: … which it does when the rays it casts (depth grids and exact rays) are at most this share of the exact mode's.
CULLING_PAYS = 0.7

#: A landmark or box counts as behind the grid when its depth exceeds the grid's by this fraction …
DEPTH_MARGIN_REL = 1e-4
#: … plus this many surface epsilons of the scene.
DEPTH_MARGIN_EPSILONS = 2.0

#: Relative second difference of the inverse depth over three grid points above which the surface seen there is
#: not one plane (an edge, a gap or a curved surface may hide something between the grid points).
BEND_TOLERANCE = 1e-3


def check_visibility(visibility) -> str:
    """``visibility`` if it is one of :data:`VISIBILITY_MODES`, else :class:`InvalidInput`."""
    if visibility not in VISIBILITY_MODES:
        raise InvalidInput("visibility", f"must be one of {', '.join(VISIBILITY_MODES)}, got {visibility!r}")
    return visibility


@dataclass(frozen=True, eq=False)
class LandmarkTree:
    """Axis-aligned boxes of a complete binary tree over consecutive runs of a (spatially ordered) map.

    Leaf j holds landmarks ``j·leaf_size … (j + 1)·leaf_size − 1``; node n's children are 2n + 1 and 2n + 2.

    lo, hi   : (2P − 1, 3) float64, the boxes' corners (an empty box has lo = +inf, hi = −inf)
    n_levels : log2(P) + 1, P the number of leaves (a power of two)
    """

    lo: np.ndarray
    hi: np.ndarray
    leaf_size: int
    n_levels: int

    @property
    def nbytes(self) -> int:
        return int(self.lo.nbytes + self.hi.nbytes)


def build_tree(points: np.ndarray, leaf_size: int = LEAF_SIZE) -> LandmarkTree:
    """The :class:`LandmarkTree` of ``points (L, 3) float64`` in their given order (give a spatially ordered map's
    points: consecutive landmarks are then near one another and the boxes are tight)."""
    n = points.shape[0]
    n_leaves = max(1, -(-n // leaf_size))
    levels = max(1, math.ceil(math.log2(n_leaves))) + 1 if n_leaves > 1 else 1
    P = 1 << (levels - 1)
    padded = np.full((P * leaf_size, 3), np.nan)
    padded[:n] = points
    padded = padded.reshape(P, leaf_size, 3)
    lo = np.empty((2 * P - 1, 3))
    hi = np.empty((2 * P - 1, 3))
    empty = np.all(np.isnan(padded[:, :, 0]), axis=1)
    with np.errstate(invalid="ignore"):
        leaf_lo, leaf_hi = np.fmin.reduce(padded, axis=1), np.fmax.reduce(padded, axis=1)
    leaf_lo[empty], leaf_hi[empty] = np.inf, -np.inf
    lo[P - 1 :], hi[P - 1 :] = leaf_lo, leaf_hi
    for level in range(levels - 2, -1, -1):
        a, b = (1 << level) - 1, (1 << (level + 1)) - 1  # this level's nodes; their children from b
        lo[a:b] = np.minimum(lo[b : 2 * b + 1 : 2], lo[b + 1 : 2 * b + 2 : 2])
        hi[a:b] = np.maximum(hi[b : 2 * b + 1 : 2], hi[b + 1 : 2 * b + 2 : 2])
    return LandmarkTree(frozen(lo), frozen(hi), int(leaf_size), int(levels))


def landmark_tree(ordered: LandmarkMap) -> LandmarkTree:
    """The tree of a spatially ordered map, built once and kept with the map."""
    return ordered.cached("landmark tree", lambda: build_tree(ordered.points))


def depth_grid_shape(camera: Camera) -> tuple[int, int]:
    """(hs, ws): grid points of the depth grid, one every ``DEPTH_TEXEL_PX`` pixels, the image's corners included."""
    return (max(2, math.ceil(camera.height / DEPTH_TEXEL_PX) + 1), max(2, math.ceil(camera.width / DEPTH_TEXEL_PX) + 1))


@dataclass(frozen=True, eq=False)
class DepthGrids:
    """The depth grids of a batch of poses (z-depths in metres, about 1e37 where a ray hits nothing).

    depth     : (B, hs, ws) float32, one grid point every ``DEPTH_TEXEL_PX`` pixels, the image's corners included
    texel_ref : (B, hs − 1, ws − 1) int64, the number of a texel sampled again finer (where the surface bends at
                one of its corners), or −1
    fine      : (n, r + 1, r + 1) float32, those texels' finer grids (``r = FINE_STEPS``), corners included
    n_rays    : rays cast for them
    """

    depth: np.ndarray
    texel_ref: np.ndarray
    fine: np.ndarray
    n_rays: int


def depth_grids(scene: Scene, T_cw: np.ndarray, camera: Camera, threads: int | None = 1) -> DepthGrids:
    """Cast the depth grids of poses ``T_cw (B, 4, 4) float64`` (:func:`lidia_core.kernels.depth_rays`), and a
    finer grid over each texel where the surface seen bends (:func:`lidia_core.kernels.bent_texels`)."""
    hs, ws = depth_grid_shape(camera)
    T_cw = np.ascontiguousarray(T_cw)
    B = T_cw.shape[0]
    n = B * hs * ws
    origins, directions = np.empty((n, 3), np.float32), np.empty((n, 3), np.float32)
    kernels.depth_rays(T_cw, camera.intrinsics, scene.frame, ws, hs, origins, directions)
    depth = scene.distances_normalized(origins, directions, threads=threads).reshape(B, hs, ws)
    texel_ref = np.empty((B, hs - 1, ws - 1), np.int64)
    n_fine = kernels.bent_texels(depth, ws, hs, BEND_TOLERANCE, texel_ref)
    r = FINE_STEPS
    slot = np.empty((B, (hs - 1) * r + 1, (ws - 1) * r + 1), np.int64)
    capacity = n_fine * ((r + 1) * (r + 1) - 4)
    origins, directions = np.empty((capacity, 3), np.float32), np.empty((capacity, 3), np.float32)
    m = kernels.fine_rays(T_cw, camera.intrinsics, scene.frame, ws, hs, texel_ref, r, slot, origins, directions)
    distances = scene.distances_normalized(origins[:m], directions[:m], threads=threads)
    fine = np.empty((n_fine, r + 1, r + 1), np.float32)
    kernels.gather_fine(depth, texel_ref, r, slot, distances, fine)
    return DepthGrids(depth, texel_ref, fine, n + m)


def fov_counts(ordered: LandmarkMap, T_cw: np.ndarray, camera: Camera) -> np.ndarray:
    """|P_FoV| of each pose over a spatially ordered map, counted through its tree (the exact mode's count, at a
    fraction of its cost): ``(B,) int64``."""
    tree = landmark_tree(ordered)
    out = np.empty(T_cw.shape[0], np.int64)
    kernels.fov_count(ordered.points, tree.lo, tree.hi, tree.leaf_size, tree.n_levels, np.ascontiguousarray(T_cw),
                      camera.intrinsics, out)  # fmt: skip
    return out


def applies(visibility: str, landmarks: LandmarkMap) -> bool:
    """Whether ``visibility`` asks for culling that can pay on this map (see :data:`FAST_MIN_LANDMARKS`)."""
    return visibility == "fast" and len(landmarks) >= FAST_MIN_LANDMARKS


def _cube_faces() -> np.ndarray:
    """World-to-camera rotations of the six faces of a cube map (looking along ±x, ±y, ±z): ``(6, 3, 3)``."""
    rotations = []
    for axis in range(3):
        for sign in (1.0, -1.0):
            z = np.zeros(3)
            z[axis] = sign
            up = np.array([0.0, 0.0, 1.0]) if axis != 2 else np.array([1.0, 0.0, 0.0])
            x = np.cross(up, z)
            x /= np.linalg.norm(x)
            rotations.append(np.stack([x, np.cross(z, x), z]))
    return np.array(rotations)


def panorama_candidates(landmarks: LandmarkMap, scene: Scene, position: np.ndarray, camera: Camera):
    """The landmarks that may be visible from ``position`` in some direction: the fast mode's culling
    (:func:`lidia_core.kernels.culled_pairs`) for the six 90° faces of a cube map at the position, whose depth
    grids have the angular spacing of ``camera``'s at its centre. What it keeps still needs its exact ray.

    position : (3,) float64, world
    returns  : (L,) bool in map order (True: not ruled out), and the depth-grid rays cast
    """
    ordered = landmarks.spatially_ordered
    tree = landmark_tree(ordered)
    f = float(max(camera.fx, camera.fy))
    face = Camera(fx=f, fy=f, cx=f, cy=f, width=int(math.ceil(2 * f)), height=int(math.ceil(2 * f)))
    R = _cube_faces()
    T = np.zeros((6, 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = -R @ position
    T[:, 3, 3] = 1.0
    grids = depth_grids(scene, T, face)
    hs, ws = grids.depth.shape[1:]
    keep = np.zeros(len(landmarks), dtype=bool)
    capacity = max(4096, len(landmarks) // 8)
    # The arguments have the types score() passes (one compiled signature); no rays are written.
    no_points = frozen(np.zeros((0, 3), np.float32))
    no_rays, no_tfar = np.zeros((0, 3), np.float32), np.zeros(0, np.float32)
    while True:
        pose_idx, lm_idx = np.empty(capacity, np.int64), np.empty(capacity, np.int64)
        b, k = kernels.culled_pairs(ordered.points, tree.lo, tree.hi, tree.leaf_size, tree.n_levels, T, 0,
                                    face.intrinsics, scene.frame, no_points, np.float32(0.0), True, False,
                                    grids.depth, ws, hs, grids.texel_ref, grids.fine, BEND_TOLERANCE,
                                    DEPTH_MARGIN_REL, DEPTH_MARGIN_EPSILONS * scene.surface_epsilon,
                                    np.empty((6, 3)), pose_idx, lm_idx, no_rays, no_rays, no_tfar,
                                    np.zeros(6, np.int64), 0)  # fmt: skip
        if b == 6:
            break
        capacity *= 4
    keep[ordered_to_map(landmarks, lm_idx[:k])] = True
    return keep, grids.n_rays


def ordered_to_map(landmarks: LandmarkMap, index: np.ndarray) -> np.ndarray:
    """Indices into ``landmarks.spatially_ordered`` as indices into ``landmarks``."""
    return index if landmarks.spatially_ordered is landmarks else landmarks.spatial_order[index]
