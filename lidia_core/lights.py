"""Light sources and the directly illuminated sets of the paper, eq. (22)–(26).

Frames and units: a light lives in the world frame (``frame="world"``) or is mounted on the camera
(``frame="camera"``: its position and direction are given in the camera's optical frame, x right, y down,
z forward, and move with every query pose, like a robot's headlamp). Metres, radians; ``intensity`` is
unitless (1 by default) and does not change the binary LIDIA sets.

- :class:`Sun`: a directional light; ``direction`` is the way the light *travels* (ℓ_d). A landmark is lit when
  the segment from it towards -ℓ_d, as long as the scene's diameter, is free (eq. 25–26).
- :class:`Spotlight`: the paper's flashlight, a cone of half-angle θ ∈ (0, π] around ``direction`` from
  ``position``. A landmark is lit when it lies inside the cone (eq. 23) and the segment light → landmark is
  free (eq. 22); eq. (24) is their intersection.

Without a mesh (``scene is None``) nothing casts shadows: a sun lights every landmark, a spotlight every
landmark in its cone.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from lidia_core.errors import InvalidInput
from lidia_core.geometry import as_finite_array, camera_centers, frozen, unit_vector
from lidia_core.landmarks import LandmarkMap
from lidia_core.raycast import Scene

FRAMES = ("world", "camera")


def _check_frame(frame: str) -> str:
    if frame not in FRAMES:
        raise InvalidInput("light.frame", f"must be 'world' or 'camera', got {frame!r}")
    return frame


def _check_intensity(intensity) -> float:
    if isinstance(intensity, bool) or not isinstance(intensity, (int, float, np.floating, np.integer)):
        raise InvalidInput("light.intensity", f"not a number: {intensity!r}")
    if not (np.isfinite(intensity) and intensity >= 0):
        raise InvalidInput("light.intensity", f"must be a non-negative finite number, got {intensity}")
    return float(intensity)


def _canon(values) -> str:
    return ",".join(repr(float(v)) for v in np.ravel(values))


@dataclass(frozen=True, eq=False)
class Sun:
    """A directional light. direction : (3,) float64, unit after construction, the way the light travels."""

    direction: np.ndarray
    frame: str = "world"
    intensity: float = 1.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "direction", frozen(unit_vector(self.direction, "light.direction")))
        object.__setattr__(self, "frame", _check_frame(self.frame))
        object.__setattr__(self, "intensity", _check_intensity(self.intensity))

    @property
    def key(self) -> str:
        """Canonical text of the parameters that decide which landmarks it lights."""
        return f"sun|{self.frame}|{_canon(self.direction)}"


@dataclass(frozen=True, eq=False)
class Spotlight:
    """A conic spotlight (the paper's flashlight).

    position   : (3,) float64, metres
    direction  : (3,) float64, the cone's axis, unit after construction
    half_angle : radians in (0, π]; π lights every direction
    """

    position: np.ndarray
    direction: np.ndarray
    half_angle: float
    frame: str = "world"
    intensity: float = 1.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", frozen(as_finite_array(self.position, "light.position", (3,))))
        object.__setattr__(self, "direction", frozen(unit_vector(self.direction, "light.direction")))
        theta = self.half_angle
        if isinstance(theta, bool) or not isinstance(theta, (int, float, np.floating, np.integer)):
            raise InvalidInput("light.half_angle", f"not a number: {theta!r}")
        if not (np.isfinite(theta) and 0.0 < theta <= np.pi):
            raise InvalidInput("light.half_angle", f"must lie in (0, π] radians, got {theta}")
        object.__setattr__(self, "half_angle", float(theta))
        object.__setattr__(self, "frame", _check_frame(self.frame))
        object.__setattr__(self, "intensity", _check_intensity(self.intensity))

    @classmethod
    def from_degrees(
        cls, position, direction, half_angle_deg: float, frame: str = "world", intensity: float = 1.0
    ) -> Spotlight:
        if isinstance(half_angle_deg, bool) or not isinstance(half_angle_deg, (int, float, np.floating, np.integer)):
            raise InvalidInput("light.half_angle_deg", f"not a number: {half_angle_deg!r}")
        if not (np.isfinite(half_angle_deg) and 0.0 < half_angle_deg <= 180.0):
            raise InvalidInput("light.half_angle_deg", f"must lie in (0, 180] degrees, got {half_angle_deg}")
        return cls(position, direction, min(np.deg2rad(half_angle_deg), np.pi), frame, intensity)

    @property
    def cos_half_angle(self) -> float:
        return -1.0 if self.half_angle >= np.pi else float(np.cos(self.half_angle))

    @property
    def key(self) -> str:
        return f"spot|{self.frame}|{_canon(self.position)}|{_canon(self.direction)}|{self.half_angle!r}"


Light = Sun | Spotlight


def check_lights(lights) -> tuple[Light, ...]:
    """Validate a sequence of lights; returns a tuple."""
    if isinstance(lights, (Sun, Spotlight)):
        lights = (lights,)
    try:
        lights = tuple(lights)
    except TypeError:
        raise InvalidInput("lights", "expected a sequence of Sun / Spotlight") from None
    for i, light in enumerate(lights):
        if not isinstance(light, (Sun, Spotlight)):
            raise InvalidInput(f"lights[{i}]", f"not a Sun or Spotlight: {type(light).__name__}")
    return lights


def shadow_length(points: np.ndarray | LandmarkMap, scene: Scene | None) -> float:
    """D_X of eq. (25): the diagonal of the box holding the mesh and the landmarks, metres.

    points : (L, 3) float64, or a :class:`LandmarkMap` (the length is then computed once per (map, mesh))
    """
    if isinstance(points, LandmarkMap):
        key = ("shadow_length", None if scene is None else scene.checksum)
        return points.cached(key, lambda: _box_diagonal(*points.bounds, scene))
    lo, hi = points.min(axis=0), points.max(axis=0)
    return _box_diagonal(lo, hi, scene)


def _box_diagonal(lo: np.ndarray, hi: np.ndarray, scene: Scene | None) -> float:
    """The diagonal of the box holding ``[lo, hi]`` and the mesh, plus the surface epsilon, metres."""
    if scene is not None:
        b = scene.bounds
        lo, hi = np.minimum(lo, b[0]), np.maximum(hi, b[1])
    return float(np.linalg.norm(hi - lo)) + (scene.surface_epsilon if scene is not None else 0.0) + 1e-9


# ----------------------------------------------------------------------------------------------------------------
# The tests of eq. (22)–(26), on points paired with (possibly per-point) light placements
# ----------------------------------------------------------------------------------------------------------------
def sun_lit(
    points: np.ndarray, travel_directions: np.ndarray, scene: Scene | None, length: float, threads: int | None = None
) -> np.ndarray:
    """Eq. (25)–(26): points whose ray towards -ℓ_d is free over ``length``.

    points            : (P, 3) float64, world
    travel_directions : (P, 3) or (3,) float64, unit, world: the way the light travels at each point
    returns           : (P,) bool
    """
    if scene is None or points.shape[0] == 0:
        return np.ones(points.shape[0], dtype=bool)
    towards_sun = -np.broadcast_to(travel_directions, points.shape)
    return ~scene.occluded_rays(points, towards_sun, length, threads=threads)


def spot_cone(points: np.ndarray, positions: np.ndarray, axes: np.ndarray, cos_half_angle: float) -> np.ndarray:
    """Eq. (23): points within the cone; the angle between light → point and the axis is at most θ.

    points : (P, 3); positions, axes : (P, 3) or (3,), world; returns (P,) bool. A point at the light's
    position is outside.
    """
    v = points - positions
    norm = np.sqrt(np.einsum("ij,ij->i", v, v))
    if cos_half_angle <= -1.0:  # θ = π lights every direction (exactly antiparallel points would round either way)
        return norm > 0
    cos = np.einsum("ij,ij->i", v, np.broadcast_to(axes, v.shape))
    return (norm > 0) & (cos >= cos_half_angle * norm)


def spot_lit(
    points: np.ndarray,
    positions: np.ndarray,
    axes: np.ndarray,
    cos_half_angle: float,
    scene: Scene | None,
    threads: int | None = None,
) -> np.ndarray:
    """Eq. (24): in the cone (eq. 23) and unoccluded from the light (eq. 22). Shapes as :func:`spot_cone`."""
    inside = spot_cone(points, positions, axes, cos_half_angle)
    if scene is None:
        return inside
    idx = np.flatnonzero(inside)
    lit = np.zeros(points.shape[0], dtype=bool)
    ends = np.broadcast_to(positions, points.shape)[idx]
    lit[idx] = ~scene.occluded_segments(points[idx], ends, threads=threads)
    return lit


# ----------------------------------------------------------------------------------------------------------------
# World-fixed lights: masks over the whole map, cacheable
# ----------------------------------------------------------------------------------------------------------------
def illumination_cache_key(landmarks: LandmarkMap, scene: Scene | None, light: Light) -> str:
    """A stable key of the mask :func:`illumination_mask` returns: it depends on the points, the mesh and the light."""
    h = hashlib.sha256(b"lidia.illumination.v1|")
    h.update(landmarks.points_checksum.encode())
    h.update(b"|" + (scene.checksum if scene is not None else "no-mesh").encode())
    h.update(b"|" + light.key.encode())
    return h.hexdigest()


def normalized_points(landmarks: LandmarkMap, scene: Scene | None) -> np.ndarray | None:
    """The landmarks in the scene's normalised float32 frame (:meth:`Scene.normalized`), ``(L, 3)``, read-only;
    computed once per (map, mesh) and kept with the map. None without a mesh."""
    if scene is None:
        return None
    return landmarks.cached(("points32", scene.checksum), lambda: frozen(scene.normalized(landmarks.points)))


def _sun_lit_map(landmarks: LandmarkMap, scene: Scene, sun: Sun, threads: int | None) -> np.ndarray:
    """:func:`sun_lit` for every landmark under one sun, from the map's normalised points: the ray from X towards
    −ℓ_d over D_X, its first epsilon skipped, is ``(X − c)/D + (ε/D)·(−ℓ_d)`` along ``(D_X/D)·(−ℓ_d)`` for
    t ∈ [0, 1 − ε/D_X] (c, D: the scene's centre and diameter)."""
    points32 = normalized_points(landmarks, scene)
    length = shadow_length(landmarks, scene)
    towards = -sun.direction
    origins = points32 + (towards * (scene.surface_epsilon / scene.diameter)).astype(np.float32)
    directions = np.empty_like(points32)
    directions[:] = (towards * (length / scene.diameter)).astype(np.float32)
    tfar = np.full(points32.shape[0], max(1.0 - scene.surface_epsilon / length, 0.0), dtype=np.float32)
    return ~scene.run_normalized(origins, directions, tfar, threads=threads)


def illumination_mask(
    landmarks: LandmarkMap, scene: Scene | None, light: Light, threads: int | None = None
) -> np.ndarray:
    """P_illum(ℓ) of a world-fixed light as a mask over the map: eq. (26) for a sun, eq. (24) for a spotlight.

    returns : (L,) bool, read-only
    """
    lit = ordered_illumination_mask(landmarks, scene, light, threads)
    if landmarks.spatially_ordered is landmarks:
        mask = lit
    else:
        mask = np.empty_like(lit)
        mask[landmarks.spatial_order] = lit
    mask.setflags(write=False)
    return mask


def ordered_illumination_mask(
    landmarks: LandmarkMap, scene: Scene | None, light: Light, threads: int | None = None
) -> np.ndarray:
    """:func:`illumination_mask` over ``landmarks.spatially_ordered`` (the order :func:`lidia_core.score` works
    in), cast in that order: neighbouring landmarks one after another, coherent rays.

    returns : (L,) bool, entry k for landmark ``landmarks.spatial_order[k]``
    """
    if light.frame != "world":
        raise InvalidInput("light.frame", "a camera-mounted light has no pose-independent mask")
    ordered = landmarks.spatially_ordered
    points = ordered.points
    if isinstance(light, Sun) and scene is not None:
        return _sun_lit_map(ordered, scene, light, threads)
    if isinstance(light, Sun):
        return sun_lit(points, light.direction, scene, shadow_length(ordered, scene), threads=threads)
    return spot_lit(points, light.position, light.direction, light.cos_half_angle, scene, threads=threads)


def mounted_light_in_world(light: Light, T_cw: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Where a camera-mounted light is at each pose.

    T_cw    : (B, 4, 4) float64 world-to-camera poses
    returns : directions (B, 3) float64 unit, world; positions (B, 3) float64, world (None for a sun)
    """
    R_cw = T_cw[:, :3, :3]
    # R_wc · a = R_cwᵀ · a = a · R_cw (row vector times matrix), for every pose at once.
    directions = np.einsum("j,bji->bi", light.direction, R_cw)
    if isinstance(light, Sun):
        return directions, None
    return directions, camera_centers(T_cw) + np.einsum("j,bji->bi", light.position, R_cw)


def lit_by_mounted_light(
    points: np.ndarray,
    light: Light,
    directions: np.ndarray,
    positions: np.ndarray | None,
    scene: Scene | None,
    length: float,
    viewing_segment_free: bool = False,
    threads: int | None = None,
) -> tuple[np.ndarray, int]:
    """P_illum of a camera-mounted light, for points each paired with the light's placement at its pose
    (from :func:`mounted_light_in_world`, indexed by the point's pose).

    points               : (P, 3) float64, world
    directions           : (P, 3) float64, unit, world: the light's direction at each point's pose
    positions            : (P, 3) float64, world: the spotlight's position at each point's pose (None: a sun)
    viewing_segment_free : the caller knows camera ↔ point is unoccluded (a P_geo point): a spotlight at the
                           optical centre then needs no ray of its own
    returns              : (P,) bool, and the number of rays cast
    """
    if isinstance(light, Sun):
        return sun_lit(points, directions, scene, length, threads=threads), (points.shape[0] if scene else 0)
    inside = spot_cone(points, positions, directions, light.cos_half_angle)
    if scene is None or (viewing_segment_free and not np.any(light.position)):
        return inside, 0
    idx = np.flatnonzero(inside)
    inside[idx] = ~scene.occluded_segments(points[idx], positions[idx], threads=threads)
    return inside, int(idx.size)


# ----------------------------------------------------------------------------------------------------------------
# Which side of a surface a light reaches: the side-aware rule
# ----------------------------------------------------------------------------------------------------------------
#: ``"side"`` (default): a landmark is lit for a camera only where the light reaches the side of its surface that
#: the camera sees. ``"paper"``: the paper's literal eq. (22)–(26), a free segment to the light is enough.
LIGHTINGS = ("side", "paper")


def check_lighting(lighting) -> str:
    if lighting not in LIGHTINGS:
        raise InvalidInput("lighting", f"must be 'side' or 'paper', got {lighting!r}")
    return lighting


#: A light within this cosine of a surface's plane counts as in the plane (it grazes, and reaches both sides):
#: normals and directions carry rounding, and a sun parallel to a face gives ``n·ℓ`` of ±1e-17.
GRAZING_COS = 1e-12


def reaches_seen_side(facing: np.ndarray, reach=1.0) -> np.ndarray:
    """The side-aware rule, the one place it is decided: a light reaches the side of a landmark's surface that a
    camera sees when ``facing = n_seen · (towards the light) ≥ 0``, with ``n_seen`` the landmark's normal turned
    towards the camera (``n`` if ``n·(C − X) ≥ 0``, else ``−n``) and "towards the light" ``p − X`` for a spotlight
    at p, ``−ℓ_d`` for a sun. That is: the signs of ``n·(C − X)`` and ``n·(p − X)`` (or ``−n·ℓ_d``) agree; no
    orientation of the mesh is assumed. A light in the surface's plane (within :data:`GRAZING_COS`) reaches both
    sides, as in the paper; a headlamp (a spotlight at the optical centre) always reaches the side its camera sees.

    facing  : (P,) float64
    reach   : (P,) float64 or a number, the length of "towards the light" (1 for a sun's unit direction)
    returns : (P,) bool
    """
    return facing >= -GRAZING_COS * reach


def towards_light(light: Light, points: np.ndarray) -> np.ndarray:
    """Direction from each point towards a world-fixed light, unnormalised: ``−ℓ_d`` (broadcast) for a sun,
    ``p − X`` for a spotlight at p. points : (L, 3) float64; returns (L, 3) or (3,) float64."""
    if isinstance(light, Sun):
        return -light.direction
    return light.position - points


def world_lit_sides(
    lights, masks, points: np.ndarray, normals: np.ndarray | None, lighting: str = "side"
) -> np.ndarray:
    """⋃ P_illum of world-fixed lights for each side of each landmark's surface.

    lights  : world-fixed Suns and Spotlights; masks : their (L,) bool P_illum masks (free segment, cone)
    points  : (L, 3) float64; normals : (L, 3) float64 unit, or None (then both sides read the masks: the
              paper's rule, the only one that can apply)
    lighting: "side" (:func:`reaches_seen_side`) or "paper"
    returns : (L, 2) bool: column 0 for a camera that sees the side the stored normal points to
              (``n·(X − C) ≤ 0``), column 1 for one that sees the other side (the layout of
              :func:`lidia_core.photometry.world_irradiance_table`)
    """
    out = np.zeros((points.shape[0], 2), dtype=bool)
    for light, mask in zip(lights, masks):
        if normals is None or lighting == "paper":
            out |= mask[:, None]
            continue
        towards = np.broadcast_to(towards_light(light, points), points.shape)
        front = np.einsum("ij,ij->i", normals, towards)
        reach = 1.0 if isinstance(light, Sun) else np.sqrt(np.einsum("ij,ij->i", towards, towards))
        out[:, 0] |= mask & reaches_seen_side(front, reach)
        out[:, 1] |= mask & reaches_seen_side(-front, reach)
    return out
