"""A small scene with real occlusion and cast shadows for the sweep tests: boxes on a floor, landmarks with the
normals of the faces they lie on, cameras around, and a series of suns."""

from __future__ import annotations

import numpy as np
import trimesh

from lidia_core import Camera, LandmarkMap, Scene, Sun, fibonacci_sphere, look_at_T_cw
from lidia_core.store import MapBundle, StoredMap


def sweep_mesh() -> trimesh.Trimesh:
    parts = [trimesh.creation.box(extents=(8.0, 8.0, 0.2))]
    parts[0].apply_translation((0.0, 0.0, -0.1))
    for center in ((-1.2, 0.3, 0.75), (1.4, -0.6, 0.5), (0.2, 1.8, 1.0)):
        box = trimesh.creation.box(extents=(1.2, 1.5, 2 * center[2]))
        box.apply_translation(center)
        parts.append(box)
    return trimesh.util.concatenate(parts)


def sweep_map(n_landmarks: int = 600, name: str = "boxes", seed: int = 4) -> StoredMap:
    mesh = sweep_mesh()
    points, faces = trimesh.sample.sample_surface(mesh, n_landmarks, seed=seed)
    normals = np.asarray(mesh.face_normals[faces], dtype=np.float64)
    landmarks = LandmarkMap(points=np.asarray(points, dtype=np.float64), sigma=0.01)
    camera = Camera(fx=300.0, fy=300.0, cx=160.0, cy=120.0, width=320, height=240)
    manifest = {"name": name, "map_checksum": landmarks.checksum}
    return StoredMap(name, landmarks, camera, Scene.from_trimesh(mesh), normals, manifest)


def sweep_bundle(stored: StoredMap) -> MapBundle:
    return MapBundle(stored.landmarks, stored.camera, stored.scene, stored.normals, {"sources": {"kind": "test"}})


def sweep_poses(n: int, seed: int = 5) -> np.ndarray:
    """(n, 4, 4) T_cw: cameras on a ring 5–7 m out, 0.5–3 m up, looking near the boxes."""
    rng = np.random.default_rng(seed)
    angles = rng.uniform(0, 2 * np.pi, n)
    radii = rng.uniform(5.0, 7.0, n)
    positions = np.stack([radii * np.cos(angles), radii * np.sin(angles), rng.uniform(0.5, 3.0, n)], axis=1)
    targets = rng.normal(scale=0.5, size=(n, 3)) + (0.0, 0.0, 0.5)
    return look_at_T_cw(positions, targets)


def sweep_suns(k: int) -> list[list[Sun]]:
    """k light sets of one sun each, from directions above the horizon spread over the sky."""
    directions = fibonacci_sphere(2 * k)
    down = directions[directions[:, 2] < -0.05][:k]
    return [[Sun(tuple(d))] for d in down]
