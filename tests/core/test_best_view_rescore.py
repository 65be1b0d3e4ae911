"""One quality per pose: the quality best_view() reports for its chosen pose is score() of that pose, bit for bit,
over many random positions, meshes, lights and metrics."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from lidia_core import Camera, LandmarkMap, Scene, Spotlight, Sun, best_view, score
from lidia_core.demo import demo_map
from lidia_core.ingest import consistency

CAMERA = Camera(fx=250.0, fy=250.0, cx=160.0, cy=120.0, width=320, height=240)


def _boxes():
    a = trimesh.creation.box(extents=(2.0, 2.0, 3.0))
    b = trimesh.creation.box(extents=(4.0, 1.5, 0.05))  # a thin panel beside it
    b.apply_translation((3.2, 0.0, 0.0))
    return trimesh.util.concatenate([a, b])


def _terrain():
    g = np.linspace(-6.0, 6.0, 25)
    x, y = np.meshgrid(g, g, indexing="ij")
    z = 0.8 * np.sin(x) * np.cos(0.7 * y)
    idx = np.arange(25 * 25).reshape(25, 25)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    return trimesh.Trimesh(np.column_stack([x.ravel(), y.ravel(), z.ravel()]), faces, process=False)


def _sphere():
    return trimesh.creation.icosphere(subdivisions=2, radius=2.0)


def _mapped(mesh, n, seed):
    points, _ = trimesh.sample.sample_surface_even(mesh, n, seed=seed)
    _, normals = consistency(points, mesh, 1e-6)
    return LandmarkMap(points), Scene.from_trimesh(mesh), normals, CAMERA


def _demo():
    d = demo_map()
    return d.landmarks, d.scene, d.normals, d.camera


SCENES = {
    "boxes": lambda: _mapped(_boxes(), 700, 1),
    "terrain": lambda: _mapped(_terrain(), 700, 2),
    "sphere": lambda: _mapped(_sphere(), 500, 3),
    "demo": _demo,
}

LIGHTS = [
    [Sun((0.3, -0.6, -0.7))],
    [Sun((0.0, 0.2, 1.0)), Spotlight.from_degrees((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 35.0, frame="camera")],
    [Spotlight.from_degrees((0.3, -0.2, 0.5), (0.0, 0.1, 1.0), 60.0, frame="camera")],
    [Spotlight.from_degrees((5.0, 3.0, 4.0), (-1.0, -0.5, -0.8), 45.0)],
]


@pytest.mark.parametrize("name", list(SCENES))
def test_best_view_quality_is_score_of_its_pose_bit_for_bit(name):
    landmarks, scene, normals, camera = SCENES[name]()
    rng = np.random.default_rng(11)
    lo, hi = scene.bounds
    span = hi - lo
    checked = 0
    for trial in range(8):
        position = lo - 0.5 * span + rng.random(3) * 2.0 * span  # around the mesh, some close to its surface
        while scene.inside_closed(position[None])[0]:  # refused there (tests/core/test_inside_mesh.py)
            position = lo - 0.5 * span + rng.random(3) * 2.0 * span
        lights = LIGHTS[trial % len(LIGHTS)]
        metric = ("trace", "logdet")[trial % 2]
        use_normals = normals if trial % 3 else None
        view = best_view(landmarks, scene, camera, position, lights, n_directions=40, metric=metric,
                         normals=use_normals)  # fmt: skip
        for predictor, choice in view.best.items():
            again = score(landmarks, scene, camera, choice.T_cw, lights, metric=metric, normals=use_normals)
            value = getattr(again, predictor)[0]
            assert choice.quality == value or (np.isnan(value) and np.isnan(choice.quality)), (trial, predictor)
            checked += 1
    assert checked >= 8 * 2
