"""best_view(): the sweep agrees with score(), casts one ray per landmark, and LIDIA looks where the light is."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from lidia_core import Camera, InvalidInput, Scene, Spotlight, Sun, best_view, score
from lidia_core.demo import demo_scene
from lidia_core.geometry import fibonacci_sphere, look_poses_T_cw
from tests.scenes import grid_on_face, lm


@pytest.fixture(scope="module")
def demo():
    return demo_scene(n_landmarks=1500)


@pytest.mark.parametrize("metric", ["trace", "logdet", "min_eig"])
def test_best_view_qualities_equal_score_of_every_orientation(demo, metric):
    position = np.array([9.0, -6.0, 3.0])
    lights = [Sun((-0.6, 0.5, -0.4)), Spotlight.from_degrees((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 15.0, frame="camera")]
    view = best_view(demo.landmarks, demo.scene, demo.camera, position, lights, n_directions=60, metric=metric)
    dirs = np.repeat(view.directions, len(view.rolls), axis=0)
    rolls = np.tile(view.rolls, len(view.directions))
    reference = score(
        demo.landmarks, demo.scene, demo.camera, look_poses_T_cw(position, dirs, rolls), lights, metric=metric
    )
    np.testing.assert_allclose(view.lidia.ravel(), reference.lidia, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(view.fif.ravel(), reference.fif, rtol=1e-9, atol=1e-12)
    for name in ("lidia", "fif"):
        best = view.best[name]
        assert best.quality == pytest.approx(np.max(getattr(reference, name)), rel=1e-9)
        again = score(demo.landmarks, demo.scene, demo.camera, best.T_cw, lights, metric=metric)
        assert getattr(again, name)[0] == pytest.approx(best.quality, rel=1e-9)
        np.testing.assert_allclose(best.T_cw[2, :3], best.direction, atol=1e-12)  # camera z looks along it


def test_best_view_casts_one_occlusion_ray_per_landmark(demo):
    view = best_view(
        demo.landmarks, demo.scene, demo.camera, [12.0, 0.0, 2.0], [Sun((1.0, 0.0, 0.0))], n_directions=500
    )
    assert view.n_rays == len(demo.landmarks)


def test_best_view_rolls_follow_the_image_shape(demo):
    wide = best_view(demo.landmarks, None, demo.camera, [12.0, 0.0, 2.0], [], n_directions=10)
    square = Camera(fx=300.0, fy=300.0, cx=240.0, cy=240.0, width=480, height=480)
    sq = best_view(demo.landmarks, None, square, [12.0, 0.0, 2.0], [], n_directions=10)
    np.testing.assert_allclose(wide.rolls, np.deg2rad([0.0, 45.0, 90.0, 135.0]))
    assert sq.rolls.tolist() == [0.0] and sq.fif.shape == (10, 1)


def test_lidia_looks_at_the_lit_wall_and_fif_at_the_near_dark_one(square_camera):
    # Two walls facing a camera at the origin: a near one at x = +2 (dark) and a far one at x = -6 (lit from behind
    # the camera by a sun travelling -x). FIF prefers the near wall (more information); LIDIA the lit one.
    near = trimesh.creation.box(extents=(0.1, 4.0, 4.0))
    near.apply_translation((2.05, 0.0, 0.0))
    far = trimesh.creation.box(extents=(0.1, 4.0, 4.0))
    far.apply_translation((-6.05, 0.0, 0.0))
    scene = Scene.from_trimesh(trimesh.util.concatenate([near, far]))
    points = np.vstack([grid_on_face(0, 2.0, n=7, half=1.5), grid_on_face(0, -6.0, n=7, half=1.5)])
    spot = Spotlight.from_degrees((-1.0, 0.0, 0.0), (-1.0, 0.0, 0.0), 60.0)  # lights only the far wall
    view = best_view(lm(points), scene, square_camera, [0.0, 0.0, 0.0], [spot], n_directions=400, perturbation="camera")
    assert view.best["fif"].direction[0] > 0.7
    assert view.best["lidia"].direction[0] < -0.7
    seen = score(lm(points), scene, square_camera, view.best["lidia"].T_cw, [spot], perturbation="camera")
    assert seen.n_lidia[0] == 49  # the whole lit wall


def test_best_view_accepts_explicit_directions(demo):
    dirs = fibonacci_sphere(7) * 3.0
    view = best_view(demo.landmarks, demo.scene, demo.camera, [12.0, 0.0, 2.0], [], directions=dirs, rolls=[0.0])
    np.testing.assert_allclose(np.linalg.norm(view.directions, axis=1), 1.0)
    assert view.lidia.shape == (7, 1) and np.all(view.lidia == 0.0)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"position": [0.0, np.nan, 0.0]}, "position"),
        ({"position": [0.0, 0.0]}, "position"),
        ({"n_directions": 0}, "n_directions"),
        ({"directions": np.zeros((2, 3))}, "directions"),
        ({"rolls": []}, "rolls"),
        ({"metric": "volume"}, "metric"),
    ],
)
def test_best_view_bad_input_raises_invalid_input(demo, kwargs, field):
    args = {"position": [12.0, 0.0, 2.0]}
    args.update(kwargs)
    with pytest.raises(InvalidInput) as err:
        best_view(demo.landmarks, demo.scene, demo.camera, args.pop("position"), [], **args)
    assert err.value.field == field


def test_tie_break_picks_the_direction_that_centres_the_landmarks(square_camera):
    # A small cluster far ahead: every direction within ~40° of it sees all of it and ties exactly.
    rng = np.random.default_rng(0)
    cluster = np.array([10.0, 2.0, 1.0]) + rng.normal(size=(40, 3)) * 0.15
    view = best_view(lm(cluster), None, square_camera, [0.0, 0.0, 0.0], [Sun((0.0, 0.0, -1.0))], n_directions=3000)
    q = view.fif.ravel()
    assert np.sum(q == q.max()) > 50  # many exact ties
    centroid = cluster.mean(axis=0) / np.linalg.norm(cluster.mean(axis=0))
    for name in ("fif", "lidia"):
        angle = np.degrees(np.arccos(np.clip(view.best[name].direction @ centroid, -1, 1)))
        assert angle < 3.0, (name, angle)  # the lattice is ~3.7° apart: the nearest direction to the centroid


@pytest.mark.parametrize("mounted", ["none", "headlamp", "spotlight off the centre, mounted sun"])
def test_best_view_graded_equals_score_of_every_orientation(mounted):
    from lidia_core.demo import demo_map

    stored = demo_map()
    position = np.array([10.0, 5.0, 2.0])
    lights = [Sun((-0.6, -0.5, -0.4), intensity=0.8)]
    if mounted == "headlamp":
        lights.append(Spotlight.from_degrees((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 20.0, frame="camera", intensity=40.0))
    elif mounted != "none":
        lights += [Spotlight.from_degrees((0.5, -0.3, 0.0), (0.1, 0.0, 1.0), 25.0, frame="camera", intensity=40.0),
                   Sun((0.2, 0.3, 1.0), frame="camera", intensity=0.5)]  # fmt: skip
    view = best_view(stored.landmarks, stored.scene, stored.camera, position, lights, n_directions=40,
                     normals=stored.normals)  # fmt: skip
    dirs = np.repeat(view.directions, len(view.rolls), axis=0)
    rolls = np.tile(view.rolls, len(view.directions))
    ref = score(stored.landmarks, stored.scene, stored.camera, look_poses_T_cw(position, dirs, rolls), lights,
                normals=stored.normals)  # fmt: skip
    np.testing.assert_allclose(view.graded.ravel(), ref.graded, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(view.lidia.ravel(), ref.lidia, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(view.fif.ravel(), ref.fif, rtol=1e-9, atol=1e-12)
    assert (ref.n_lidia < ref.n_geo).any() and ref.lidia.max() > 0  # the lights light some, not all
    best = view.best["graded"]
    again = score(stored.landmarks, stored.scene, stored.camera, best.T_cw, lights, normals=stored.normals)
    assert again.graded[0] == pytest.approx(best.quality, rel=1e-6)
    assert best.quality == pytest.approx(ref.graded.max(), rel=1e-6)


def test_best_view_logdet_is_unchanged_far_from_the_world_origin(demo):
    # logdet does not depend on where the world origin is; summed about the origin it was −inf from 1 km out.
    from lidia_core import LandmarkMap

    a = np.array([2.0e3, -1.5e3, 40.0])
    moved_map = LandmarkMap(demo.landmarks.points + a, sigma=demo.landmarks.sigma)
    moved_scene = Scene(demo.scene.vertices + a, demo.scene.faces)
    position = np.array([9.0, -6.0, 3.0])
    lights = [Sun((-0.6, 0.5, -0.4))]
    base = best_view(demo.landmarks, demo.scene, demo.camera, position, lights, n_directions=60, metric="logdet")
    moved = best_view(moved_map, moved_scene, demo.camera, position + a, lights, n_directions=60, metric="logdet")
    assert np.isfinite(base.lidia).sum() > 30
    np.testing.assert_allclose(moved.lidia, base.lidia, rtol=0, atol=1e-6)
    assert moved.best["lidia"].quality == pytest.approx(base.best["lidia"].quality, abs=1e-6)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [({"normals": "zeros"}, "normals"), ({"graded": "default"}, "graded")],
)
def test_best_view_graded_bad_input_raises_invalid_input(demo, kwargs, field):
    from lidia_core.photometry import GradedParams

    if kwargs.get("normals") == "zeros":
        kwargs = {"normals": np.zeros((len(demo.landmarks), 3))}
    if kwargs.get("graded") == "default":
        kwargs = {"graded": GradedParams()}
    with pytest.raises(InvalidInput) as err:
        best_view(demo.landmarks, demo.scene, demo.camera, [12.0, 0.0, 2.0], [Sun((0, 0, -1))], **kwargs)
    assert err.value.field == field
