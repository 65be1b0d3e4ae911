"""RRT* planning (eq. 31): LIDIA's path follows the light and FIF's does not; paths avoid the mesh; the cost is
eq. (31) of the returned poses; on a fixed seed more iterations never cost more."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from lidia_core import InvalidInput, Scene, Sun, score
from lidia_core.demo import demo_scene
from lidia_core.planning import path_cost, plan_in_box, plan_on_sphere
from tests.scenes import lm

CENTER = np.array([1.5, 0.0, 0.5])
RADIUS = 14.0


@pytest.fixture(scope="module")
def demo():
    return demo_scene(n_landmarks=1500)


def sphere_plan(demo, sun, model, iterations=300, seed=3):
    return plan_on_sphere(demo.landmarks, demo.scene, demo.camera, [Sun(sun)], CENTER, RADIUS,
                          CENTER + [0, RADIUS, 0], CENTER - [0, RADIUS, 0], model=model, iterations=iterations, seed=seed)  # fmt: skip


def test_lidia_path_passes_the_lit_side_and_fif_ignores_the_sun(demo):
    from_plus_x, from_minus_x = (-1.0, 0.0, 0.0), (1.0, 0.0, 0.0)
    lidia_a, lidia_b = sphere_plan(demo, from_plus_x, "lidia"), sphere_plan(demo, from_minus_x, "lidia")
    fif_a, fif_b = sphere_plan(demo, from_plus_x, "fif"), sphere_plan(demo, from_minus_x, "fif")
    assert all(r.found for r in (lidia_a, lidia_b, fif_a, fif_b))
    assert np.mean(lidia_a.positions[:, 0] - CENTER[0]) > 2.0  # the +x side, lit
    assert np.mean(lidia_b.positions[:, 0] - CENTER[0]) < -2.0  # the -x side, lit
    np.testing.assert_array_equal(fif_a.positions, fif_b.positions)  # FIF: the same samples, the same path
    assert fif_a.cost == fif_b.cost


def test_returned_cost_is_eq31_of_the_returned_poses(demo):
    result = sphere_plan(demo, (0.0, 0.0, -1.0), "lidia")
    p = result.positions - CENTER
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), RADIUS, rtol=1e-12)
    arcs = RADIUS * np.arccos(np.clip(np.einsum("ij,ij->i", p[:-1], p[1:]) / RADIUS**2, -1.0, 1.0))
    qualities = score(demo.landmarks, demo.scene, demo.camera, result.T_cw, [Sun((0.0, 0.0, -1.0))]).lidia
    expected = arcs.sum() / (result.epsilon + qualities.sum())
    assert result.cost == pytest.approx(expected, rel=1e-9)
    np.testing.assert_allclose(result.qualities, qualities, rtol=1e-12)
    np.testing.assert_allclose(result.positions[[0, -1]], [CENTER + [0, RADIUS, 0], CENTER - [0, RADIUS, 0]], atol=1e-9)
    # every pose looks at the centre
    forward = result.T_cw[:, 2, :3]
    np.testing.assert_allclose(np.einsum("ij,ij->i", forward, -p / RADIUS), 1.0, atol=1e-9)
    assert path_cost(arcs, qualities, result.epsilon) == pytest.approx(result.cost, rel=1e-9)


def test_more_iterations_never_cost_more_on_a_fixed_seed(demo):
    costs = [sphere_plan(demo, (0.0, -1.0, -1.0), "lidia", iterations=n, seed=11).cost for n in (60, 120, 240, 480)]
    assert all(b <= a for a, b in zip(costs, costs[1:]))
    assert np.isfinite(costs[-1])


@pytest.fixture(scope="module")
def walls():
    """A floor, a wall across the middle with a gap, landmarks on the wall: the path must go through the gap."""
    parts = []
    for y0, y1 in ((-10.0, -1.0), (1.0, 10.0)):
        w = trimesh.creation.box(extents=(0.4, y1 - y0, 6.0))
        w.apply_translation((0.0, (y0 + y1) / 2, 3.0))
        parts.append(w)
    mesh = trimesh.util.concatenate(parts)
    points, _ = trimesh.sample.sample_surface(mesh, 800, seed=2)
    return lm(points), Scene.from_trimesh(mesh)


def test_box_path_is_collision_free_with_the_robot_radius(walls, demo):
    landmarks, scene = walls
    start, goal = np.array([-5.0, 4.0, 3.0]), np.array([5.0, 4.0, 3.0])
    result = plan_in_box(landmarks, scene, demo.camera, [Sun((1.0, 0.2, -0.5))], [-8, -8, 0.5], [8, 8, 5.5], start, goal,
                         target=[0.0, 0.0, 3.0], robot_radius=0.3, iterations=600, step=1.5, seed=4)  # fmt: skip
    assert result.found
    p = result.positions
    np.testing.assert_allclose(p[[0, -1]], [start, goal])
    assert not scene.occluded_segments(p[:-1], p[1:]).any()
    crossing = [(a, b) for a, b in zip(p[:-1], p[1:]) if a[0] * b[0] <= 0]
    assert all(
        abs(a[1] + (b[1] - a[1]) * (-a[0]) / (b[0] - a[0] + 1e-12)) < 1.0 - 0.3 + 1e-6 for a, b in crossing
    )  # the gap
    assert np.all(p >= [-8, -8, 0.5]) and np.all(p <= [8, 8, 5.5])


def test_box_path_respects_a_quality_floor(walls, demo):
    landmarks, scene = walls
    sun = Sun((1.0, 0.0, 0.0))  # lights the walls' -x faces
    result = plan_in_box(landmarks, scene, demo.camera, [sun], [-8, -8, 0.5], [8, 8, 5.5], [-4, 0, 3], [-4, -6, 3],
                         target=[0.0, -3.0, 3.0], quality_floor=0.5, iterations=300, step=1.0, seed=1)  # fmt: skip
    assert result.found
    assert np.all(result.qualities >= 0.5)
    ts = np.linspace(0, 1, 9)[1:-1]
    mids = np.concatenate([a + ts[:, None] * (b - a) for a, b in zip(result.positions[:-1], result.positions[1:])])
    from lidia_core import look_at_T_cw

    q = score(landmarks, scene, demo.camera, look_at_T_cw(mids, [0.0, -3.0, 3.0]), [sun]).lidia
    assert np.all(q >= 0.5 * 0.8)  # sampled every step/4 when planning; between samples it may dip a little


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [({"model": "best"}, "model"), ({"iterations": 0}, "iterations"), ({"step": 0.0}, "step"), ({"radius": -1.0}, "radius"),
     ({"start": CENTER}, "start")],
)  # fmt: skip
def test_bad_plan_input_raises_invalid_input(demo, kwargs, field):
    args = {"center": CENTER, "radius": RADIUS, "start": CENTER + [0, RADIUS, 0], "goal": CENTER - [0, RADIUS, 0]}
    args.update(kwargs)
    with pytest.raises(InvalidInput) as err:
        plan_on_sphere(demo.landmarks, demo.scene, demo.camera, [], args.pop("center"), args.pop("radius"),
                       args.pop("start"), args.pop("goal"), **args)  # fmt: skip
    assert err.value.field == field


def test_graded_model_plans_and_its_cost_is_eq31():
    from lidia_core.demo import demo_map

    stored = demo_map()
    sun = Sun((0.0, 0.0, -1.0))
    result = plan_on_sphere(stored.landmarks, stored.scene, stored.camera, [sun], CENTER, RADIUS, CENTER + [0, RADIUS, 0],
                            CENTER - [0, RADIUS, 0], model="graded", iterations=300, seed=3, normals=stored.normals)  # fmt: skip
    assert result.found
    qualities = score(stored.landmarks, stored.scene, stored.camera, result.T_cw, [sun], normals=stored.normals).graded
    np.testing.assert_allclose(result.qualities, qualities, rtol=1e-12)
    with pytest.raises(InvalidInput):
        plan_on_sphere(stored.landmarks, stored.scene, stored.camera, [sun], CENTER, RADIUS, CENTER + [0, RADIUS, 0],
                       CENTER - [0, RADIUS, 0], model="graded")  # fmt: skip
