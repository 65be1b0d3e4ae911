"""A generated city: a ground plane with box buildings in blocks along a street grid, landmarks on every surface,
and cameras at street level. The scene of the city-scale benchmark (``bench/bench_city.py``) and tests.

Frames and units: world frame, metres; z up, the ground at z = 0, the city centred on the origin.

Streets run along x and y every ``BLOCK_M + STREET_M`` metres; each block holds a few buildings of random
footprint and height (seeded). Surfaces are tiled into triangles of about ``tile_m`` metres, so the mesh's face
count grows with the area like a photogrammetric mesh's would. Landmarks are sampled uniformly over the area of
every surface (ground, walls, roofs), with the surface's normal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lidia_core.geometry import Camera, look_rotations, pose_matrix
from lidia_core.landmarks import LandmarkMap
from lidia_core.raycast import Scene

#: Side of a block and width of a street, metres.
BLOCK_M = 40.0
STREET_M = 14.0

#: Height of the cameras above the ground, metres.
EYE_HEIGHT_M = 1.6


@dataclass(frozen=True, eq=False)
class City:
    """A generated city.

    landmarks : the map; normals : (L, 3) float64 unit normals of the landmarks' surfaces; scene : the mesh
    streets   : (S,) float64, the coordinates of the street centrelines (along x and along y alike)
    open_segments : (2, S, S − 1) bool, whether the segment ``seg`` of the street ``line`` along x (axis 0, at
                y = streets[line]) or along y (axis 1) is open, not closed by a building across it
    """

    landmarks: LandmarkMap
    normals: np.ndarray
    scene: Scene
    streets: np.ndarray
    open_segments: np.ndarray
    size_m: float


def _tiled_quad(origin: np.ndarray, a: np.ndarray, b: np.ndarray, tile_m: float):
    """Triangles tiling the parallelogram origin + s·a + t·b (s, t in [0, 1]) in tiles of about ``tile_m``."""
    na = max(1, int(round(np.linalg.norm(a) / tile_m)))
    nb = max(1, int(round(np.linalg.norm(b) / tile_m)))
    s, t = np.meshgrid(np.linspace(0, 1, na + 1), np.linspace(0, 1, nb + 1), indexing="ij")
    vertices = origin + s.reshape(-1, 1) * a + t.reshape(-1, 1) * b
    i, j = np.meshgrid(np.arange(na), np.arange(nb), indexing="ij")
    v00 = (i * (nb + 1) + j).ravel()
    v10, v01, v11 = v00 + nb + 1, v00 + 1, v00 + nb + 2
    faces = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])
    return vertices, faces


def _box_quads(x0, y0, x1, y1, h):
    """The four walls and the roof of a box building, as (origin, a, b) parallelograms."""
    return [
        (np.array([x0, y0, 0.0]), np.array([x1 - x0, 0, 0]), np.array([0, 0, h])),
        (np.array([x1, y0, 0.0]), np.array([0, y1 - y0, 0]), np.array([0, 0, h])),
        (np.array([x1, y1, 0.0]), np.array([x0 - x1, 0, 0]), np.array([0, 0, h])),
        (np.array([x0, y1, 0.0]), np.array([0, y0 - y1, 0]), np.array([0, 0, h])),
        (np.array([x0, y0, h]), np.array([x1 - x0, 0, 0]), np.array([0, y1 - y0, 0])),
    ]


#: Chance that a street segment (between two crossings) is closed by a building across it: sightlines end
#: after a few blocks, as in most cities (a grid of open streets would see to the city's edge).
CLOSED_STREET_P = 0.35


def generate_city(size_m: float, n_landmarks: int, *, seed: int = 0, tile_m: float = 3.0, sigma: float = 1e-3) -> City:
    """A city of about ``size_m × size_m`` metres with ``n_landmarks`` landmarks (seeded, deterministic)."""
    rng = np.random.default_rng(seed)
    pitch = BLOCK_M + STREET_M
    n_blocks = max(1, int(round(size_m / pitch)))
    half = n_blocks * pitch / 2.0
    streets = -half + np.arange(n_blocks + 1) * pitch
    quads = [(np.array([-half, -half, 0.0]), np.array([2 * half, 0, 0]), np.array([0, 2 * half, 0]))]
    for bx in range(n_blocks):
        for by in range(n_blocks):
            x0 = -half + bx * pitch + STREET_M / 2
            y0 = -half + by * pitch + STREET_M / 2
            # Split the block into 2 × 2 lots, each with a building of random footprint and height.
            for lx in range(2):
                for ly in range(2):
                    lot = BLOCK_M / 2
                    w, d = rng.uniform(0.6, 0.95, 2) * lot
                    ox, oy = rng.uniform(0, lot - w), rng.uniform(0, lot - d)
                    ax, ay = x0 + lx * lot + ox, y0 + ly * lot + oy
                    quads += _box_quads(ax, ay, ax + w, ay + d, float(rng.uniform(6.0, 40.0)))
    # Buildings across some street segments: open[axis, line, segment] (axis 0: a street along x at y = line).
    open_segments = rng.random((2, n_blocks + 1, n_blocks)) >= CLOSED_STREET_P
    for axis, line, seg in zip(*np.nonzero(~open_segments)):
        a0 = streets[seg] + STREET_M / 2 + BLOCK_M / 4
        c0 = streets[line] - STREET_M / 2
        lo, hi = (a0, c0), (a0 + BLOCK_M / 2, c0 + STREET_M)
        if axis == 1:
            lo, hi = lo[::-1], hi[::-1]
        quads += _box_quads(lo[0], lo[1], hi[0], hi[1], float(rng.uniform(6.0, 40.0)))
    vertices, faces, offset = [], [], 0
    for origin, a, b in quads:
        v, f = _tiled_quad(origin, a, b, tile_m)
        vertices.append(v)
        faces.append(f + offset)
        offset += v.shape[0]
    vertices, faces = np.concatenate(vertices), np.concatenate(faces)
    # Landmarks uniformly over the area, with their face's normal (also on the ground under the buildings, which
    # nothing sees: it keeps the sampling simple).
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(cross, axis=1)
    face = rng.choice(faces.shape[0], size=n_landmarks, p=area / area.sum())
    r1, r2 = rng.random(n_landmarks), rng.random(n_landmarks)
    s = np.sqrt(r1)
    w0, w1, w2 = 1 - s, s * (1 - r2), s * r2
    points = w0[:, None] * tri[face, 0] + w1[:, None] * tri[face, 1] + w2[:, None] * tri[face, 2]
    normals = cross[face] / area[face, None]
    return City(LandmarkMap(points, sigma=sigma), normals, Scene(vertices, faces), streets, open_segments,
                float(2 * half))  # fmt: skip


def street_poses(city: City, n_poses: int, *, seed: int = 1) -> np.ndarray:
    """Cameras ``EYE_HEIGHT_M`` above the centreline of an open street segment, looking along it (± 20° of yaw,
    ± 5° of pitch).

    returns : (n_poses, 4, 4) float64 ``T_cw``
    """
    rng = np.random.default_rng(seed)
    axis, line, seg = (a[rng.integers(0, a.size, n_poses)] for a in np.nonzero(city.open_segments))
    along = city.streets[seg] + rng.uniform(STREET_M / 2, STREET_M / 2 + BLOCK_M, n_poses)
    across = city.streets[line] + rng.uniform(-STREET_M / 4, STREET_M / 4, n_poses)
    on_x = axis == 0
    eyes = np.stack([np.where(on_x, along, across), np.where(on_x, across, along), np.full(n_poses, EYE_HEIGHT_M)], 1)
    heading = np.where(on_x, 0.0, np.pi / 2) + np.where(rng.random(n_poses) < 0.5, 0.0, np.pi)
    heading += np.deg2rad(rng.uniform(-20, 20, n_poses))
    pitch = np.deg2rad(rng.uniform(-5, 5, n_poses))
    forward = np.stack([np.cos(heading) * np.cos(pitch), np.sin(heading) * np.cos(pitch), np.sin(pitch)], 1)
    R = look_rotations(forward)
    return pose_matrix(R, -np.einsum("bij,bj->bi", R, eyes))


def city_camera() -> Camera:
    """640 × 480, f = 500 px: the demo's camera."""
    return Camera(fx=500.0, fy=500.0, cx=320.0, cy=240.0, width=640, height=480)
