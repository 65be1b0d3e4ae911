"""The renderer on scenes known by hand: the cosine law, shadows, the spotlight's falloff, depth."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from lidia_core import Camera, Scene, Spotlight, Sun, look_poses_T_cw
from lidia_core.evaluation.render import RenderParams, albedo, pixel_rays, render

CAM = Camera(fx=80.0, fy=80.0, cx=40.0, cy=30.0, width=80, height=60)
NO_AMBIENT = RenderParams(ambient=0.0, noise=0.0)


@pytest.fixture(scope="module")
def floor():
    box = trimesh.creation.box(extents=(40.0, 40.0, 0.2))
    box.apply_translation((0.0, 0.0, -0.1))
    return Scene.from_trimesh(box)


def looking_down(height: float = 5.0) -> np.ndarray:
    return look_poses_T_cw([0.0, 0.0, height], [[0.0, 0.0, -1.0]])[0]


def test_lit_plane_follows_the_cosine_law(floor):
    T = looking_down()
    shots = {a: render(floor, CAM, T, [Sun((np.sin(a), 0.0, -np.cos(a)))], NO_AMBIENT) for a in (0.0, 0.6, 1.2)}
    base = shots[0.0].radiance
    assert np.all(base > 0)
    for a in (0.6, 1.2):
        np.testing.assert_allclose(shots[a].radiance / base, np.cos(a), rtol=1e-9)
    # and the radiance at normal incidence is the albedo itself
    C, dirs = pixel_rays(CAM, T)
    points = C + dirs * shots[0.0].depth.reshape(-1, 1)
    np.testing.assert_allclose(base.ravel(), albedo(points), rtol=1e-5)  # hit points come from float32 distances


def test_depth_is_the_z_distance_to_the_surface(floor):
    shot = render(floor, CAM, looking_down(5.0), [Sun((0.0, 0.0, -1.0))])
    np.testing.assert_allclose(shot.depth, 5.0, rtol=1e-6)
    tilted = look_poses_T_cw([0.0, 0.0, 5.0], [[0.3, 0.0, -1.0]])[0]
    shot = render(floor, CAM, tilted, [Sun((0.0, 0.0, -1.0))])
    C, dirs = pixel_rays(CAM, tilted)
    points = C + dirs * shot.depth.reshape(-1, 1)
    np.testing.assert_allclose(points[:, 2], 0.0, atol=1e-5)  # every hit lies on the floor's top face
    # the ray caster agrees: just short of each hit the segment is free, just past it blocked
    before = C + dirs * (shot.depth.reshape(-1, 1) * 0.999)
    after = C + dirs * (shot.depth.reshape(-1, 1) * 1.001 + 0.05)
    starts = np.broadcast_to(C, before.shape)
    assert not floor.occluded_segments(before, starts).any()
    assert floor.occluded_segments(after, starts).all()


def test_shadowed_region_is_dark_and_the_rest_lit():
    floor = trimesh.creation.box(extents=(20.0, 20.0, 0.2))
    floor.apply_translation((0.0, 0.0, -0.1))
    plate = trimesh.creation.box(extents=(2.0, 2.0, 0.05))
    plate.apply_translation((0.0, 0.0, 1.0))
    scene = Scene.from_trimesh(trimesh.util.concatenate([floor, plate]))
    T = look_poses_T_cw([6.0, 0.0, 0.8], [[-1.0, 0.0, -0.08]])[0]  # low, from the side: the floor under the plate shows
    params = RenderParams(ambient=0.05, noise=0.0)
    shot = render(scene, CAM, T, [Sun((0.0, 0.0, -1.0))], params)
    C, dirs = pixel_rays(CAM, T)
    points = C + dirs * shot.depth.reshape(-1, 1)
    on_floor = np.isfinite(shot.depth.ravel()) & (np.abs(points[:, 2]) < 1e-3)
    under = on_floor & (np.abs(points[:, 0]) < 0.9) & (np.abs(points[:, 1]) < 0.9)
    open_floor = on_floor & (np.abs(points[:, 0]) > 1.2)
    assert under.sum() > 10 and open_floor.sum() > 10
    np.testing.assert_allclose(shot.radiance.ravel()[under], 0.05 * albedo(points[under]), rtol=1e-5)
    np.testing.assert_allclose(shot.radiance.ravel()[open_floor], 1.05 * albedo(points[open_floor]), rtol=1e-5)


def test_spotlight_cone_and_inverse_square_falloff(floor):
    T = looking_down(5.0)
    for h in (2.0, 4.0):
        spot = Spotlight.from_degrees((0.0, 0.0, h), (0.0, 0.0, -1.0), 20.0)
        shot = render(floor, CAM, T, [spot], NO_AMBIENT)
        C, dirs = pixel_rays(CAM, T)
        points = C + dirs * shot.depth.reshape(-1, 1)
        r = np.hypot(points[:, 0], points[:, 1])
        inside, outside = r < 0.9 * h * np.tan(np.deg2rad(20.0)), r > 1.1 * h * np.tan(np.deg2rad(20.0))
        d2 = r**2 + h**2
        expected = albedo(points) * (h / np.sqrt(d2)) / d2  # cos of incidence × 1/r²
        np.testing.assert_allclose(shot.radiance.ravel()[inside], expected[inside], rtol=1e-5)
        assert np.all(shot.radiance.ravel()[outside] == 0.0)


def test_camera_mounted_light_and_background():
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    scene = Scene.from_trimesh(box)
    T = look_poses_T_cw([0.0, 0.0, 3.0], [[0.0, 0.0, -1.0]])[0]
    shot = render(scene, CAM, T, [Sun((0.0, 0.0, 1.0), frame="camera")], NO_AMBIENT)
    assert np.isinf(shot.depth[0, 0]) and shot.face[0, 0] == -1 and shot.image[0, 0] == 0
    centre = shot.radiance[30, 40]
    assert centre > 0 and shot.depth[30, 40] == pytest.approx(2.5)
    dark = render(scene, CAM, T, [Sun((0.0, 0.0, -1.0), frame="camera")], NO_AMBIENT)  # from in front of the box
    assert dark.radiance.max() == 0.0


def test_noise_is_seeded_and_the_texture_is_fixed_in_the_world(floor):
    T = looking_down()
    a = render(floor, CAM, T, [Sun((0.0, 0.0, -1.0))], RenderParams(seed=1))
    b = render(floor, CAM, T, [Sun((0.0, 0.0, -1.0))], RenderParams(seed=1))
    c = render(floor, CAM, T, [Sun((0.0, 0.0, -1.0))], RenderParams(seed=2))
    np.testing.assert_array_equal(a.image, b.image)
    assert not np.array_equal(a.image, c.image)
    np.testing.assert_array_equal(a.radiance, c.radiance)
    assert a.image.dtype == np.uint8 and a.image.shape == (60, 80) and np.ptp(a.image) > 60
