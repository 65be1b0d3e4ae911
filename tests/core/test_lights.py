"""Directly illuminated sets, eq. (22)–(26), on scenes whose shadows are known by hand."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from lidia_core import InvalidInput, Scene, Spotlight, Sun, illumination_cache_key, illumination_mask
from tests.scenes import grid_on_face, lm


def _lit_faces(cube_scene, cube_faces, light) -> dict[str, int]:
    names = list(cube_faces)
    mask = illumination_mask(lm(np.concatenate([cube_faces[n] for n in names])), cube_scene, light)
    return {n: int(m.sum()) for n, m in zip(names, np.split(mask, len(names)))}


def test_sun_along_minus_z_lights_exactly_the_top_face(cube_scene, cube_faces):
    assert _lit_faces(cube_scene, cube_faces, Sun((0.0, 0.0, -1.0))) == {
        "+x": 0, "-x": 0, "+y": 0, "-y": 0, "+z": 25, "-z": 0,
    }  # fmt: skip


def test_oblique_sun_lights_the_faces_it_comes_from(cube_scene, cube_faces):
    # Travelling towards +x, +y and -z: it comes from -x, -y, +z.
    assert _lit_faces(cube_scene, cube_faces, Sun((0.3, 0.5, -1.0))) == {
        "+x": 0, "-x": 25, "+y": 0, "-y": 25, "+z": 25, "-z": 0,
    }  # fmt: skip


def test_plate_over_floor_shadows_the_floor_beneath_it(plate_over_floor):
    scene, under, far = plate_over_floor
    mask = illumination_mask(lm(np.vstack([under, far])), scene, Sun((0.0, 0.0, -1.0)))
    assert not mask[: len(under)].any()
    assert mask[len(under) :].all()


def test_oblique_sun_moves_the_shadow_by_height_times_tangent(plate_over_floor):
    scene, _, _ = plate_over_floor
    # Sun at 45° travelling +x: the plate (|x| <= 1 at z ≈ 1) shadows the floor at 0 < x < 2 (±0.03 for thickness).
    xs = np.array([-0.5, 0.1, 1.0, 1.9, 2.2, 3.0])
    points = np.stack([xs, np.zeros_like(xs), np.zeros_like(xs)], axis=1)
    mask = illumination_mask(lm(points), scene, Sun((1.0, 0.0, -1.0)))
    assert mask.tolist() == [True, False, False, False, True, True]


def _floor_ring(radii: np.ndarray) -> np.ndarray:
    angles = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    r, a = np.meshgrid(radii, angles, indexing="ij")
    return np.stack([r.ravel() * np.cos(a.ravel()), r.ravel() * np.sin(a.ravel()), np.zeros(r.size)], axis=1)


def test_spotlight_lights_inside_its_cone_edge_only():
    floor = trimesh.creation.box(extents=(20.0, 20.0, 0.1))
    floor.apply_translation((0.0, 0.0, -0.05))
    scene = Scene.from_trimesh(floor)
    edge = 5.0 * np.tan(np.deg2rad(30.0))  # radius on the floor of a 30° cone from 5 m up
    inside = _floor_ring(np.array([0.5, edge * 0.999]))
    outside = _floor_ring(np.array([edge * 1.001, 6.0]))
    spot = Spotlight.from_degrees((0.0, 0.0, 5.0), (0.0, 0.0, -1.0), 30.0)
    mask = illumination_mask(lm(np.vstack([inside, outside])), scene, spot)
    assert mask[: len(inside)].all()
    assert not mask[len(inside) :].any()


def test_spotlight_is_blocked_by_an_occluder(plate_over_floor):
    scene, under, far = plate_over_floor
    spot = Spotlight((0.0, 0.0, 5.0), (0.0, 0.0, -1.0), np.pi)  # a bare bulb: every direction
    mask = illumination_mask(lm(np.vstack([under, far])), scene, spot)
    assert not mask[: len(under)].any()
    assert mask[len(under) :].all()


def test_spotlight_half_angle_pi_lights_behind_it_too():
    points = np.array([[0.0, 0.0, -3.0], [0.0, 0.0, 3.0], [2.0, 0.0, 0.0]])
    mask = illumination_mask(lm(points), None, Spotlight((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), np.pi))
    assert mask.all()
    narrow = illumination_mask(lm(points), None, Spotlight((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.1))
    assert narrow.tolist() == [False, True, False]


def test_without_mesh_the_sun_lights_everything():
    points = grid_on_face(2, 0.0)
    assert illumination_mask(lm(points), None, Sun((0.0, 0.0, 1.0))).all()


def test_illumination_cache_key_depends_on_points_mesh_and_light(cube_scene, cube_faces):
    landmarks = lm(cube_faces["+z"])
    key = illumination_cache_key(landmarks, cube_scene, Sun((0.0, 0.0, -1.0)))
    assert key == illumination_cache_key(lm(cube_faces["+z"].copy()), cube_scene, Sun((0.0, 0.0, -2.0)))
    assert key != illumination_cache_key(landmarks, cube_scene, Sun((0.0, 0.1, -1.0)))
    assert key != illumination_cache_key(landmarks, None, Sun((0.0, 0.0, -1.0)))
    assert key != illumination_cache_key(lm(cube_faces["-z"]), cube_scene, Sun((0.0, 0.0, -1.0)))
    assert key != illumination_cache_key(landmarks, cube_scene, Sun((0.0, 0.0, -1.0), frame="camera"))


def test_camera_mounted_light_has_no_world_mask(cube_faces):
    with pytest.raises(InvalidInput) as err:
        illumination_mask(lm(cube_faces["+z"]), None, Sun((0.0, 0.0, 1.0), frame="camera"))
    assert err.value.field == "light.frame"


@pytest.mark.parametrize(
    ("make", "field"),
    [
        (lambda: Sun((0.0, 0.0, 0.0)), "light.direction"),
        (lambda: Sun((np.nan, 0.0, 1.0)), "light.direction"),
        (lambda: Sun((0.0, 1.0)), "light.direction"),
        (lambda: Sun((0.0, 0.0, 1.0), frame="body"), "light.frame"),
        (lambda: Spotlight((0, 0, 0), (0, 0, 1), 0.0), "light.half_angle"),
        (lambda: Spotlight((0, 0, 0), (0, 0, 1), np.pi + 1e-6), "light.half_angle"),
        (lambda: Spotlight.from_degrees((0, 0, 0), (0, 0, 1), 0.0), "light.half_angle_deg"),
        (lambda: Spotlight.from_degrees((0, 0, 0), (0, 0, 1), 180.5), "light.half_angle_deg"),
        (lambda: Spotlight.from_degrees((0, 0, 0), (0, 0, 1), -10.0), "light.half_angle_deg"),
        (lambda: Spotlight((0, 0, np.inf), (0, 0, 1), 0.5), "light.position"),
        (lambda: Spotlight((0, 0, 0), (0, 0, 0), 0.5), "light.direction"),
        (lambda: Sun((0.0, 0.0, 1.0), intensity=-1.0), "light.intensity"),
    ],
)
def test_bad_light_raises_invalid_input_naming_the_field(make, field):
    with pytest.raises(InvalidInput) as err:
        make()
    assert err.value.field == field


def test_spotlight_accepts_exactly_180_degrees():
    assert Spotlight.from_degrees((0, 0, 0), (0, 0, 1), 180.0).half_angle == pytest.approx(np.pi)


def test_sun_mask_from_the_maps_normalised_points_equals_the_generic_segment_test():
    from lidia_core.demo import demo_scene, demo_suns
    from lidia_core.lights import illumination_mask, shadow_length, sun_lit

    demo = demo_scene()
    for sun in demo_suns().values():
        fast = illumination_mask(demo.landmarks, demo.scene, sun)
        generic = sun_lit(demo.landmarks.points, sun.direction, demo.scene, shadow_length(demo.landmarks, demo.scene))
        assert 0 < fast.sum() < fast.size
        np.testing.assert_array_equal(fast, generic)
