"""What the 3D view shows, computed without the viewer: landmark sets of one pose, graded weights, colour ramps,
sun angles, plan files.

Frames and units: world frame, metres; poses are world-to-camera ``T_cw`` (4, 4) or (B, 4, 4) float64; the sun's
``direction`` is the way its light travels; azimuth and elevation (degrees, ``_deg``) give where the sun *is*:
``towards_sun = (cos el·cos az, cos el·sin az, sin el)``.

The sets of a pose are :func:`lidia_core.score`'s own: P_LIDIA comes from its landmark ids, and P_geo is P_LIDIA
under an all-round headlamp (a spotlight at the optical centre with θ = π lights every visible landmark and casts
no ray of its own), so the view never disagrees with the numbers it shows.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lidia_core import InvalidInput, Spotlight, Sun, score
from lidia_core.fov import fov_mask
from lidia_core.geometry import camera_centers
from lidia_core.kernels import MIN_SQ_DISTANCE
from lidia_core.lights import lit_by_mounted_light, mounted_light_in_world, shadow_length
from lidia_core.photometry import (
    GradedParams,
    detectability,
    facing_light,
    irradiance_from_facing,
    unit_normals,
    view_weight,
)

#: Landmark classes for one pose, in the order of :data:`CLASS_NAMES`.
OUTSIDE, HIDDEN, DARK, LIT = 0, 1, 2, 3
CLASS_NAMES = ("outside the view", "hidden", "visible, dark", "visible, lit")
#: RGB 0–255 of each class: light grey, slate, dark blue, amber.
CLASS_COLORS = np.array([[200, 200, 200], [110, 110, 130], [40, 60, 170], [255, 170, 0]], dtype=np.uint8)

#: The quality ramp, dark purple → teal → yellow (viridis' anchors), and the colour of a −∞ (rank-deficient) value.
RAMP = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=np.float64)
NO_VALUE = (128, 128, 128)

_ALL_ROUND_LAMP = Spotlight((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), np.pi, frame="camera")


@dataclass(frozen=True)
class LandmarkSets:
    """The landmarks of one pose.

    classes : (L,) int8, :data:`OUTSIDE`, :data:`HIDDEN`, :data:`DARK` or :data:`LIT` per landmark, map order
    weights : (L,) float64, the graded model's weight d(E)·v(cos θ) on P_geo (0 elsewhere), or None without normals
    """

    classes: np.ndarray
    weights: np.ndarray | None

    def counts(self) -> dict[str, int]:
        n = np.bincount(self.classes, minlength=4)
        return {name: int(k) for name, k in zip(CLASS_NAMES, n)}


def _ids_to_mask(all_ids: np.ndarray, ids: np.ndarray) -> np.ndarray:
    return np.isin(all_ids, ids, assume_unique=True)


def landmark_sets(stored, T_cw, lights, light_masks=None, graded: GradedParams | None = None) -> LandmarkSets:
    """P_FoV, P_geo and P_LIDIA of one pose as classes over the map, and the graded weights.

    stored : a :class:`lidia_core.store.StoredMap`; T_cw : (4, 4) float64; lights : core Suns and Spotlights
    """
    T = np.asarray(T_cw, dtype=np.float64).reshape(1, 4, 4)
    points = stored.landmarks.points
    ids = stored.landmarks.ids
    centre = camera_centers(T)[0]
    offsets = points - centre
    fov = fov_mask(points, T, stored.camera)[0] & (np.einsum("ij,ij->i", offsets, offsets) >= MIN_SQ_DISTANCE)
    geo_ids = score(stored.landmarks, stored.scene, stored.camera, T, [_ALL_ROUND_LAMP],
                    include_landmark_ids=True).lidia_ids[0]  # fmt: skip
    normals = stored.normals if stored.scene is not None else None  # the side-aware rule, as the service scores
    lit_ids = score(stored.landmarks, stored.scene, stored.camera, T, lights, include_landmark_ids=True,
                    light_masks=light_masks, normals=normals).lidia_ids[0]  # fmt: skip
    geo = _ids_to_mask(ids, geo_ids)
    lit = _ids_to_mask(ids, lit_ids)
    classes = np.full(len(points), OUTSIDE, dtype=np.int8)
    classes[fov] = HIDDEN
    classes[geo] = DARK
    classes[lit] = LIT
    weights = None
    if stored.normals is not None and stored.scene is not None:
        weights = np.zeros(len(points))
        idx = np.flatnonzero(lit)
        weights[idx] = graded_weights(stored, T[0], lights, idx, light_masks, graded)
    return LandmarkSets(classes, weights)


def graded_weights(stored, T_cw, lights, idx: np.ndarray, light_masks=None, graded: GradedParams | None = None):
    """The graded model's weight ``d(E)·v(cos θ_view)`` of the landmarks ``idx`` (of P_LIDIA) seen from one pose,
    from :mod:`lidia_core.photometry`'s curves: the normal is turned towards the camera, E adds the irradiance of
    every light that reaches the landmark (world masks, camera-mounted lights cast here).

    T_cw : (4, 4) float64; idx : (K,) int64 map indices; returns (K,) float64 in [0, 1]
    """
    from lidia_core.lightmasks import world_masks

    params = graded or GradedParams()
    T = np.asarray(T_cw, dtype=np.float64).reshape(1, 4, 4)
    centre = camera_centers(T)[0]
    points = stored.landmarks.points[idx]
    normals = unit_normals(stored.normals, len(stored.landmarks))[idx]
    to_camera = centre - points
    distance = np.linalg.norm(to_camera, axis=1)
    facing = np.einsum("ij,ij->i", normals, to_camera)
    normals = np.where((facing < 0)[:, None], -normals, normals)  # the side the camera sees
    cos_view = np.abs(facing) / np.maximum(distance, 1e-300)
    irradiance = np.zeros(len(idx))
    length = shadow_length(stored.landmarks, stored.scene)
    for light in lights:
        if light.frame == "world":
            (mask,) = world_masks(stored.landmarks, stored.scene, [light], light_masks)  # in map order
            mask = mask[idx]
            direction, position = light.direction, None if isinstance(light, Sun) else light.position
        else:
            directions, positions = mounted_light_in_world(light, T)
            direction, position = directions[0], None if positions is None else positions[0]
            mask, _ = lit_by_mounted_light(points, light, np.broadcast_to(direction, points.shape).copy(),
                                           None if position is None else np.broadcast_to(position, points.shape).copy(),
                                           stored.scene, length, viewing_segment_free=True)  # fmt: skip
        irradiance += mask * irradiance_from_facing(light, facing_light(normals, points, direction, position), points,
                                                    position)  # fmt: skip
    return detectability(irradiance, params) * view_weight(cos_view, params)


# ----------------------------------------------------------------------------------------------------------------
# Colours
# ----------------------------------------------------------------------------------------------------------------
def ramp_colors(values, lo: float, hi: float) -> np.ndarray:
    """Colours of ``values`` on :data:`RAMP` over [lo, hi] (clipped); non-finite values get :data:`NO_VALUE`.

    values : (N,) float64; returns (N, 3) uint8
    """
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    span = hi - lo if hi > lo else 1.0
    t = np.clip((np.nan_to_num(values, nan=lo, neginf=lo, posinf=hi) - lo) / span, 0.0, 1.0)
    x = t * (len(RAMP) - 1)
    k = np.minimum(x.astype(int), len(RAMP) - 2)
    f = (x - k)[:, None]
    colors = np.rint(RAMP[k] * (1 - f) + RAMP[k + 1] * f).astype(np.uint8)
    colors[~np.isfinite(values)] = NO_VALUE
    return colors


def quality_scale(*series) -> tuple[float, float]:
    """The legend's range over every predictor's values: [min(0, smallest finite), largest finite]."""
    finite = np.concatenate([np.asarray(s, dtype=np.float64)[np.isfinite(s)] for s in series if s is not None])
    if finite.size == 0:
        return 0.0, 1.0
    lo, hi = min(0.0, float(finite.min())), float(finite.max())
    return (lo, hi) if hi > lo else (lo, lo + 1.0)


def landmark_colors(sets: LandmarkSets, mode: str = "sets") -> np.ndarray:
    """(L, 3) uint8: by class (``"sets"``), or the graded weight on the ramp for P_LIDIA (``"graded"``)."""
    colors = CLASS_COLORS[sets.classes]
    if mode == "graded" and sets.weights is not None:
        lit = sets.classes == LIT
        colors = colors.copy()
        colors[lit] = ramp_colors(sets.weights[lit], 0.0, 1.0)
    return colors


# ----------------------------------------------------------------------------------------------------------------
# The sun's angles
# ----------------------------------------------------------------------------------------------------------------
def sun_direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """The way the light of a sun at (azimuth, elevation) travels, ``(3,) float64`` unit."""
    az, el = np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)
    return -np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def sun_angles(direction) -> tuple[float, float]:
    """(azimuth_deg, elevation_deg) of the sun whose light travels along ``direction``."""
    s = -np.asarray(direction, dtype=np.float64)
    s = s / np.linalg.norm(s)
    return float(np.rad2deg(np.arctan2(s[1], s[0]))), float(np.rad2deg(np.arcsin(np.clip(s[2], -1.0, 1.0))))


# ----------------------------------------------------------------------------------------------------------------
# Plans
# ----------------------------------------------------------------------------------------------------------------
def read_plan(path: Path) -> list:
    """The poses of a plan file, as wire poses in path order: what ``lidia plan --json`` prints (``nodes``, each
    with a ``pose``) or a poses file (``poses``, in the wire format; ``camera_frame`` optical)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise InvalidInput(str(path), f"not a readable JSON plan ({exc})") from None
    if isinstance(doc, dict) and isinstance(doc.get("nodes"), list):
        poses = []
        for i, node in enumerate(doc["nodes"]):
            if not isinstance(node, dict) or not isinstance(node.get("pose"), dict):
                raise InvalidInput(f"{path}: nodes[{i}]", 'a plan node carries its "pose"')
            poses.append(node["pose"])
        return poses
    if isinstance(doc, dict) and isinstance(doc.get("poses"), list):
        if doc.get("camera_frame", "optical") != "optical":
            raise InvalidInput(f"{path}: camera_frame", "a plan's poses are optical-frame poses")
        return doc["poses"]
    raise InvalidInput(str(path), 'a plan is a JSON object with "nodes" (lidia plan --json) or "poses"')
