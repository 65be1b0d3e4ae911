"""The graded photometric model: how much of a visible landmark's information survives the pipeline.

Frames and units: world frame, metres; irradiance in units of a light's ``intensity`` (a sun of intensity 1 at
normal incidence gives 1; a spotlight of intensity 1 gives 1 at 1 m, normal incidence).

Each geometrically visible landmark's information is weighted by ``w = d(E) · v(cos θ_view)``:

- ``E``: the irradiance from the lights that reach it directly (those of P_illum): a sun gives
  ``intensity · max(0, n·(−ℓ_d))``, a spotlight ``intensity · max(0, cos θ_inc) / r²`` inside its cone; lights add;
- ``d``: a logistic detectability curve of E around ``irradiance_threshold`` with scale ``irradiance_width``,
  shifted and scaled so that ``d(0) = 0`` and ``d(∞) = 1``;
- ``v``: the same kind of curve of the cosine between the normal and the direction to the camera, around
  ``view_threshold`` with scale ``view_width``, with ``v(0) = 0`` and ``v(1) = 1``.

Normals come from the mesh at ingest (the nearest face) and are flipped at query time to face the camera, so
thin two-sided surfaces (a solar panel seen from behind) are handled. Both curves are at most 1, so the graded
quality is at most the binary LIDIA quality under ``trace``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lidia_core.errors import InvalidInput


@dataclass(frozen=True)
class GradedParams:
    """The curves' parameters. The defaults were chosen by ``bench/tune_graded.py``: a grid search maximising
    the mean Spearman correlation with the actual quality over both ranges of ``lidia eval`` on the demo scene,
    seed 0. They are reported on Hubble, which they were not tuned on."""

    irradiance_threshold: float = 0.25
    irradiance_width: float = 0.15
    view_threshold: float = 0.6
    view_width: float = 0.06

    def __post_init__(self) -> None:
        for name in ("irradiance_threshold", "irradiance_width", "view_threshold", "view_width"):
            value = getattr(self, name)
            number = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
            if not (number and np.isfinite(value)):
                raise InvalidInput(f"graded.{name}", f"must be a finite number, got {value!r}")
        if self.irradiance_width <= 0 or self.view_width <= 0:
            raise InvalidInput("graded", "widths must be positive")


def unit_normals(normals, n_landmarks: int) -> np.ndarray:
    """The landmarks' surface normals, checked and scaled to unit length.

    normals : (L, 3) float64, finite, none of length below 1e-12 (a zero normal has no side to face a light)
    returns : (L, 3) float64 unit; raises InvalidInput naming ``normals`` otherwise
    """
    from lidia_core.geometry import as_finite_array

    normals = as_finite_array(normals, "normals", (n_landmarks, 3))
    norms = np.linalg.norm(normals, axis=1)
    short = np.flatnonzero(~(norms >= 1e-12))
    if short.size:
        raise InvalidInput("normals", f"{short.size} normals of zero length (the first at index {short[0]})")
    return normals / norms[:, None]


def graded_inputs(normals, graded: GradedParams | None, n_landmarks: int, has_mesh: bool):
    """The checked arguments of the graded model, as :func:`lidia_core.score` and :func:`lidia_core.best_view`
    take them: the (L, 3) unit normals and the parameters (default :class:`GradedParams`), or (None, None) for
    no graded model. It needs the map's mesh, and ``graded`` without normals is refused (InvalidInput)."""
    if normals is None:
        if graded is not None:
            raise InvalidInput("graded", "the graded model needs the landmarks' normals (a map ingested with a mesh)")
        return None, None
    if not has_mesh:
        raise InvalidInput("normals", "the graded model needs the map's mesh")
    return unit_normals(normals, n_landmarks), graded or GradedParams()


def logistic_coefficients(centre: float, width: float, top: float | None) -> np.ndarray:
    """The normalised logistic's constants ``(centre, 1/(2·width), scale, offset)``: the curve is
    ``clip(scale·tanh((x − centre)/(2·width)) − offset, 0, 1)``, with ``scale`` and ``offset`` chosen so that
    it is 0 at x = 0 and 1 at ``top`` (at +∞ when None). ``(4,) float64``, read-only."""
    zero = np.tanh((0.0 - centre) / (2.0 * width))
    one = 1.0 if top is None else np.tanh((top - centre) / (2.0 * width))
    scale = 1.0 / (one - zero)  # (tanh − zero) / (one − zero) = scale·tanh − offset
    coefficients = np.array([centre, 1.0 / (2.0 * width), scale, zero * scale])
    coefficients.setflags(write=False)
    return coefficients


def detect_coefficients(params: GradedParams) -> np.ndarray:
    """:func:`logistic_coefficients` of d(E)."""
    return logistic_coefficients(params.irradiance_threshold, params.irradiance_width, None)


def view_coefficients(params: GradedParams) -> np.ndarray:
    """:func:`logistic_coefficients` of v(cos θ_view)."""
    return logistic_coefficients(params.view_threshold, params.view_width, 1.0)


def _normalized_logistic(x: np.ndarray, coefficients: np.ndarray) -> np.ndarray:
    """The logistic s((x − c)/w) = ½ + ½·tanh((x − c)/2w), shifted and scaled by :func:`logistic_coefficients`,
    clipped to [0, 1]; evaluated in place on one temporary."""
    centre, inv_2w, scale, offset = coefficients
    t = np.subtract(x, centre, dtype=np.float64)
    t *= inv_2w
    np.tanh(t, out=t)
    t *= scale
    t -= offset
    return np.clip(t, 0.0, 1.0, out=t)


def detectability(irradiance: np.ndarray, params: GradedParams = GradedParams()) -> np.ndarray:
    """d(E): 0 in the dark, 1 in bright light, smooth around the threshold; ``(N,)`` → ``(N,)``."""
    return _normalized_logistic(np.asarray(irradiance, dtype=np.float64), detect_coefficients(params))


def view_weight(cos_view: np.ndarray, params: GradedParams = GradedParams()) -> np.ndarray:
    """v(cos θ_view): 0 at grazing view, 1 seen face-on; ``(N,)`` → ``(N,)``."""
    return _normalized_logistic(np.clip(cos_view, 0.0, 1.0), view_coefficients(params))


def facing_light(normals: np.ndarray, points: np.ndarray, directions: np.ndarray, positions) -> np.ndarray:
    """n·(towards the light) at each point: ``n·(−ℓ_d)`` for a sun (``positions`` None), ``n·(P − X)`` for a
    spotlight at P, which is r·cos θ_inc.

    normals, points : (P, 3) float64 (normals unit); directions, positions : (P, 3) or (3,) float64, world
    returns         : (P,) float64
    """
    towards = -np.broadcast_to(directions, points.shape) if positions is None else positions - points
    return np.einsum("ij,ij->i", normals, towards)


def irradiance_from_facing(light, normal_facing: np.ndarray, points: np.ndarray, positions) -> np.ndarray:
    """A light's irradiance from :func:`facing_light`'s value: ``intensity · max(0, cos θ_inc)`` for a sun,
    ``intensity · max(0, cos θ_inc) / r²`` for a spotlight (its cone is the caller's test).

    normal_facing : (P,) float64; points : (P, 3); positions : (P, 3) or (3,), None for a sun; returns (P,)
    """
    gain = np.maximum(normal_facing, 0.0) * light.intensity
    if positions is not None:  # normal_facing = r·cos θ_inc, so E = I · normal_facing / r³
        to_light = positions - points
        gain /= np.maximum(np.einsum("ij,ij->i", to_light, to_light), 1e-300) ** 1.5
    return gain


def world_irradiance_table(lights, masks, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Irradiance of world-fixed lights at each landmark, for both sides of its surface.

    lights  : world-fixed Suns and Spotlights; masks : their (L,) bool P_illum masks (0 where a light does not
              reach); points, normals : (L, 3) float64, normals unit
    returns : (L, 2) float64: column 0 for the normal as stored, column 1 for the flipped one; a pair whose
              camera sees the back of the surface (n·(X − C) > 0) reads column 1
    """
    from lidia_core.lights import Sun

    table = np.zeros((points.shape[0], 2))
    for light, mask in zip(lights, masks):
        position = None if isinstance(light, Sun) else light.position
        front = facing_light(normals, points, light.direction, position)
        table[:, 0] += mask * irradiance_from_facing(light, front, points, position)
        table[:, 1] += mask * irradiance_from_facing(light, -front, points, position)
    return table
