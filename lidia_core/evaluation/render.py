"""A small Embree ray tracer for the evaluation: what a camera would see under given lights.

Frames and units: world frame, metres; the camera is the pinhole :class:`~lidia_core.geometry.Camera` with
COLMAP pixels (pixel (i, j) spans ``[i, i+1] × [j, j+1]``, its centre at ``(i + 0.5, j + 0.5)``).

Per pixel: a primary ray through the pixel centre; the albedo of a procedural texture fixed in world coordinates
(multi-octave value noise, so that features repeat across views); Lambertian shading from each light with a
shadow ray (a spotlight adds its cone and an inverse-square falloff, 1 at 1 m); a small ambient term; then
exposure, Gaussian sensor noise and 8-bit quantisation. Surfaces are two-sided: the normal faces the camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lidia_core.geometry import Camera
from lidia_core.lights import Light, Spotlight, Sun, shadow_length
from lidia_core.raycast import Scene


@dataclass(frozen=True)
class RenderParams:
    """ambient: radiance of unlit surfaces (× albedo); exposure: 8-bit value of radiance 1; noise: σ in 8-bit
    units; texture_frequency: cycles per metre of the coarsest octave; texture_seed: the texture (the same for
    every image of a scene); seed: the sensor noise of one image."""

    ambient: float = 0.03
    exposure: float = 230.0
    noise: float = 1.5
    texture_frequency: float = 3.0
    texture_octaves: int = 4
    texture_seed: int = 0
    seed: int = 0


@dataclass(frozen=True, eq=False)
class Rendering:
    """image : (H, W) uint8; depth : (H, W) float64 z-depth in metres, inf on the background;
    face : (H, W) int64 face index or -1; radiance : (H, W) float64 before exposure and noise."""

    image: np.ndarray
    depth: np.ndarray
    face: np.ndarray
    radiance: np.ndarray


def _hash3(i: np.ndarray, j: np.ndarray, k: np.ndarray, salt: float) -> np.ndarray:
    """Deterministic pseudo-random values in [0, 1) on an integer lattice."""
    h = np.sin(i * 127.1 + j * 311.7 + k * 74.7 + salt * 19.19) * 43758.5453123
    return h - np.floor(h)


def value_noise(points: np.ndarray, frequency: float, salt: float) -> np.ndarray:
    """Trilinear value noise in [0, 1) at ``points (N, 3)`` (metres), lattice spacing 1/frequency."""
    p = points * frequency
    base = np.floor(p)
    f = p - base
    f = f * f * (3.0 - 2.0 * f)  # smoothstep
    i, j, k = base[:, 0], base[:, 1], base[:, 2]
    out = np.zeros(points.shape[0])
    for dx in (0, 1):
        wx = f[:, 0] if dx else 1.0 - f[:, 0]
        for dy in (0, 1):
            wy = f[:, 1] if dy else 1.0 - f[:, 1]
            for dz in (0, 1):
                wz = f[:, 2] if dz else 1.0 - f[:, 2]
                out += wx * wy * wz * _hash3(i + dx, j + dy, k + dz, salt)
    return out


def albedo(points: np.ndarray, params: RenderParams = RenderParams()) -> np.ndarray:
    """The texture's albedo at world points, ``(N, 3)`` → ``(N,)`` in [0.1, 0.95], contrast stretched."""
    total = np.zeros(points.shape[0])
    weight = 0.0
    for octave in range(params.texture_octaves):
        w = 0.6**octave
        total += w * value_noise(points, params.texture_frequency * 2.0**octave, params.texture_seed + octave)
        weight += w
    x = total / weight
    x = np.clip((x - 0.5) * 2.6 + 0.5, 0.0, 1.0)  # stretch the mid-tones: sharper blobs for the detector
    return 0.1 + 0.85 * x


def pixel_rays(camera: Camera, T_cw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre and directions (unit z in the camera frame, so hit distances are z-depths) of every pixel.

    returns : C (3,) float64; directions (H·W, 3) float64, row-major over the image
    """
    R_wc = T_cw[:3, :3].T
    C = -R_wc @ T_cw[:3, 3]
    u = (np.arange(camera.width) + 0.5 - camera.cx) / camera.fx
    v = (np.arange(camera.height) + 0.5 - camera.cy) / camera.fy
    uu, vv = np.meshgrid(u, v)
    d_cam = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], axis=1)
    return C, d_cam @ R_wc.T


def render(scene: Scene, camera: Camera, T_cw: np.ndarray, lights, params: RenderParams = RenderParams()) -> Rendering:
    """Render the scene from ``T_cw (4, 4)`` under ``lights`` (world-fixed or camera-mounted)."""
    T_cw = np.asarray(T_cw, dtype=np.float64)
    C, directions = pixel_rays(camera, T_cw)
    depth, face = scene.first_hits(np.broadcast_to(C, directions.shape), directions)
    hit = np.flatnonzero(face >= 0)
    P = C + directions[hit] * depth[hit, None]
    n = scene.face_normals[face[hit]]
    n = np.where((np.einsum("ij,ij->i", n, C - P) < 0)[:, None], -n, n)  # two-sided: face the camera
    offset = 10.0 * scene.surface_epsilon
    irradiance = np.zeros(hit.size)
    R_wc = T_cw[:3, :3].T
    length = shadow_length(P if P.size else C[None], scene)
    for light in lights:
        irradiance += _direct(scene, light, P, n, C, R_wc, offset, length)
    radiance = np.zeros(depth.size)
    radiance[hit] = albedo(P, params) * (params.ambient + irradiance)
    rng = np.random.default_rng(params.seed)
    noisy = radiance * params.exposure + rng.normal(0.0, params.noise, radiance.size)
    image = np.clip(np.round(noisy), 0, 255).astype(np.uint8)
    shape = (camera.height, camera.width)
    return Rendering(image.reshape(shape), depth.reshape(shape), face.reshape(shape), radiance.reshape(shape))


def _direct(scene: Scene, light: Light, P, n, C, R_wc, offset: float, length: float) -> np.ndarray:
    """Lambertian irradiance of one light at points P with normals n, shadows included; (N,)."""
    direction = R_wc @ light.direction if light.frame == "camera" else light.direction
    if isinstance(light, Sun):
        to_light = np.broadcast_to(-direction, P.shape)
        cos = np.einsum("ij,ij->i", n, to_light)
        falloff = np.ones(P.shape[0])
        lit = cos > 0
        idx = np.flatnonzero(lit)
        start = P[idx] + n[idx] * offset
        lit[idx] = ~scene.occluded_rays(start, to_light[idx], length)
    else:
        assert isinstance(light, Spotlight)
        position = (C + R_wc @ light.position) if light.frame == "camera" else light.position
        v = position - P
        r = np.linalg.norm(v, axis=1)
        to_light = v / np.maximum(r, 1e-12)[:, None]
        cos = np.einsum("ij,ij->i", n, to_light)
        in_cone = np.einsum("ij,j->i", -to_light, direction) >= light.cos_half_angle
        falloff = 1.0 / np.maximum(r, 1e-6) ** 2
        lit = (cos > 0) & in_cone
        idx = np.flatnonzero(lit)
        lit[idx] = ~scene.occluded_segments(P[idx] + n[idx] * offset, np.broadcast_to(position, (idx.size, 3)))
    return np.where(lit, light.intensity * cos * falloff, 0.0)
