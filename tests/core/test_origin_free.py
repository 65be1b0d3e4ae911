"""The product's default perturbation ("camera") does not depend on where the map's origin is: a map moved by
1e6 m gives the same per-pose values, the same best view and the same plan (the paper's "world" one does not)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from lidia_core import Camera, LandmarkMap, Scene, Spotlight, Sun, best_view, look_at_T_cw, score
from lidia_core.ingest import consistency
from lidia_core.planning import plan_on_sphere

CAMERA = Camera(fx=300.0, fy=300.0, cx=320.0, cy=240.0, width=640, height=480)
SHIFT = np.array([1.0e6, -1.0e6, 0.6e6])


def scene_at(offset: np.ndarray):
    """Two boxes (one on the other's side), 600 landmarks on their surfaces, their normals; moved by offset."""
    a = trimesh.creation.box(extents=(2.0, 2.0, 3.0))
    b = trimesh.creation.box(extents=(3.0, 1.0, 0.2))
    b.apply_translation((2.4, 0.0, 0.5))
    mesh = trimesh.util.concatenate([a, b])
    points, _ = trimesh.sample.sample_surface_even(mesh, 600, seed=5)
    _, normals = consistency(points, mesh, 1e-6)
    mesh.apply_translation(offset)
    return LandmarkMap(points + offset), Scene.from_trimesh(mesh), normals


def poses_at(offset: np.ndarray, n: int = 40) -> np.ndarray:
    rng = np.random.default_rng(7)
    eye = rng.normal(size=(n, 3))
    eye = rng.uniform(5.0, 12.0, (n, 1)) * eye / np.linalg.norm(eye, axis=1, keepdims=True)
    return look_at_T_cw(eye + offset, rng.normal(scale=0.3, size=3) + offset)


def lights_at(offset: np.ndarray):
    return [Sun((0.4, -0.3, -0.8)), Spotlight.from_degrees(np.array([5.0, 2.0, 4.0]) + offset, (-1.0, -0.4, -0.8), 50.0)]


@pytest.mark.parametrize("metric", ["trace", "logdet", "min_eig"])
def test_moved_map_gives_the_same_per_pose_values_under_the_default(metric):
    here, there = scene_at(np.zeros(3)), scene_at(SHIFT)
    a = score(here[0], here[1], CAMERA, poses_at(np.zeros(3)), lights_at(np.zeros(3)), metric=metric, normals=here[2])
    b = score(there[0], there[1], CAMERA, poses_at(SHIFT), lights_at(SHIFT), metric=metric, normals=there[2])
    assert a.perturbation == "camera"
    assert a.n_geo.tolist() == b.n_geo.tolist() and a.n_lidia.tolist() == b.n_lidia.tolist()
    assert 0 < a.n_lidia.sum() < a.n_geo.sum()
    # log-det's error is absolute (it is the determinant's relative error): 1e-9 on it is 1e-9 relative on det N
    atol = 1e-9 if metric == "logdet" else 0.0
    for key in ("lidia", "fif", "graded"):
        np.testing.assert_allclose(getattr(b, key), getattr(a, key), rtol=1e-9, atol=atol)
    if metric == "trace":  # the paper's world perturbation does depend on the origin
        w = score(there[0], there[1], CAMERA, poses_at(SHIFT), lights_at(SHIFT), perturbation="world")
        assert not np.allclose(w.fif, a.fif, rtol=1e-3)


def test_moved_map_gives_the_same_best_view_and_plan():
    results = []
    for offset in (np.zeros(3), SHIFT):
        landmarks, scene, normals = scene_at(offset)
        lights = lights_at(offset)
        view = best_view(landmarks, scene, CAMERA, np.array([7.0, -3.0, 2.0]) + offset, lights, n_directions=300,
                         normals=normals)  # fmt: skip
        plan = plan_on_sphere(landmarks, scene, CAMERA, lights, offset, 9.0, offset + [0.0, 9.0, 0.0],
                              offset + [0.0, -9.0, 0.0], iterations=300, normals=normals)  # fmt: skip
        results.append((view, plan))
    (v0, p0), (v1, p1) = results
    for name in ("lidia", "fif", "graded"):
        assert v0.best[name].index == v1.best[name].index
        assert v1.best[name].quality == pytest.approx(v0.best[name].quality, rel=1e-9)
    np.testing.assert_allclose(v1.lidia, v0.lidia, rtol=1e-9)
    assert p0.found and p1.found and p0.tree_size == p1.tree_size
    np.testing.assert_allclose(p1.positions - SHIFT, p0.positions, atol=1e-6)
    np.testing.assert_allclose(p1.qualities, p0.qualities, rtol=1e-9)
    assert p1.cost == pytest.approx(p0.cost, rel=1e-9)
