"""Rotations, poses, look-at orientations, the Fibonacci lattice and the pinhole camera of ``lidia_core.geometry``."""

from __future__ import annotations

import numpy as np
import pytest

from lidia_core import Camera, InvalidInput
from lidia_core.geometry import (
    camera_centers,
    fibonacci_sphere,
    invert_pose,
    look_at_T_cw,
    look_poses_T_cw,
    look_rotations,
    matrix_to_quat_wxyz,
    pose_matrix,
    quat_wxyz_to_matrix,
    validate_poses_T_cw,
)


# ----------------------------------------------------------------------------------------------------------------
# Independent helpers
# ----------------------------------------------------------------------------------------------------------------
def rodrigues(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation by ``angle`` about ``axis`` (right hand), R = I + sin θ K + (1 − cos θ) K²."""
    n = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    K = np.array([[0.0, -n[2], n[1]], [n[2], 0.0, -n[0]], [-n[1], n[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * K @ K


def axis_angle_quat_wxyz(axis: np.ndarray, angle: float) -> np.ndarray:
    n = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * n])


def random_axis_angles(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    axes = rng.normal(size=(n, 3))
    angles = rng.uniform(-np.pi, np.pi, size=n)
    return axes, angles


def random_T_cw(rng: np.random.Generator, n: int) -> np.ndarray:
    axes, angles = random_axis_angles(rng, n)
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        T[i, :3, :3] = rodrigues(axes[i], angles[i])
    T[:, :3, 3] = rng.normal(scale=5.0, size=(n, 3))
    return T


def same_quaternion(q1: np.ndarray, q2: np.ndarray) -> bool:
    """Equal up to the sign ambiguity q ≡ −q."""
    return bool(np.all(np.abs(np.abs(np.sum(q1 * q2, axis=-1)) - 1.0) < 1e-12))


# ----------------------------------------------------------------------------------------------------------------
# Quaternions
# ----------------------------------------------------------------------------------------------------------------
def test_quat_wxyz_to_matrix_agrees_with_rodrigues_axis_angle():
    rng = np.random.default_rng(0)
    axes, angles = random_axis_angles(rng, 50)
    q = np.stack([axis_angle_quat_wxyz(a, t) for a, t in zip(axes, angles)])
    expected = np.stack([rodrigues(a, t) for a, t in zip(axes, angles)])
    np.testing.assert_allclose(quat_wxyz_to_matrix(q), expected, rtol=0, atol=1e-13)


@pytest.mark.parametrize(
    ("q", "R"),
    [
        ((1.0, 0.0, 0.0, 0.0), np.eye(3)),
        # 90° about +z: x → y, y → −x.
        ((np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)), [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
        # 180° about +x.
        ((0.0, 1.0, 0.0, 0.0), [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]),
    ],
)
def test_quat_wxyz_to_matrix_of_hand_checked_rotations(q, R):
    np.testing.assert_allclose(quat_wxyz_to_matrix(np.array(q)), R, rtol=0, atol=1e-15)


def test_matrix_to_quat_wxyz_inverts_rodrigues_with_non_negative_w():
    rng = np.random.default_rng(1)
    axes, angles = random_axis_angles(rng, 200)
    R = np.stack([rodrigues(a, t) for a, t in zip(axes, angles)])
    q = matrix_to_quat_wxyz(R)
    expected = np.stack([axis_angle_quat_wxyz(a, t) for a, t in zip(axes, angles)])
    expected *= np.where(expected[:, :1] < 0, -1.0, 1.0)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, rtol=1e-14)
    np.testing.assert_allclose(q, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("axis", [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (1.0, -2.0, 0.5), (0.0, 1.0, 1.0)])
@pytest.mark.parametrize("angle", [0.0, 1e-9, 0.7, np.pi / 2, np.pi - 1e-6, np.pi])
def test_matrix_quaternion_round_trip_covers_every_branch_including_half_turns(axis, angle):
    q = axis_angle_quat_wxyz(np.array(axis), angle)
    R = rodrigues(np.array(axis), angle)
    q_back = matrix_to_quat_wxyz(R)
    assert same_quaternion(q_back, q)
    np.testing.assert_allclose(quat_wxyz_to_matrix(q_back), R, rtol=0, atol=1e-12)


def test_quaternion_round_trip_keeps_batch_shape():
    rng = np.random.default_rng(2)
    q = rng.normal(size=(2, 3, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    R = quat_wxyz_to_matrix(q)
    assert R.shape == (2, 3, 3, 3)
    q_back = matrix_to_quat_wxyz(R)
    assert q_back.shape == (2, 3, 4)
    assert same_quaternion(q_back, q)


@pytest.mark.parametrize("scale", [1.0011, 0.998, 2.0, 0.0])
def test_quaternion_with_norm_off_by_more_than_1e_3_raises_invalid_input_naming_the_field(scale):
    q = axis_angle_quat_wxyz(np.array([1.0, 2.0, 3.0]), 0.8) * scale
    with pytest.raises(InvalidInput, match="quaternion") as err:
        quat_wxyz_to_matrix(q)
    assert err.value.field == "quaternion"


def test_quaternion_batch_with_one_bad_norm_raises_invalid_input():
    q = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.1]])
    with pytest.raises(InvalidInput) as err:
        quat_wxyz_to_matrix(q)
    assert err.value.field == "quaternion"


@pytest.mark.parametrize("scale", [1.0009, 0.9991, 1.0 + 1e-12])
def test_quaternion_with_norm_within_tolerance_is_normalised(scale):
    axis, angle = np.array([-0.3, 2.0, 1.0]), 2.1
    R = quat_wxyz_to_matrix(axis_angle_quat_wxyz(axis, angle) * scale)
    np.testing.assert_allclose(R, rodrigues(axis, angle), rtol=0, atol=1e-13)
    np.testing.assert_allclose(R @ R.T, np.eye(3), rtol=0, atol=1e-13)


@pytest.mark.parametrize("q", [[1.0, 0.0, 0.0], [np.nan, 0.0, 0.0, 1.0], [[1.0, 0.0, 0.0, np.inf]]])
def test_quaternion_of_wrong_shape_or_non_finite_raises_invalid_input(q):
    with pytest.raises(InvalidInput) as err:
        quat_wxyz_to_matrix(np.array(q))
    assert err.value.field == "quaternion"


# ----------------------------------------------------------------------------------------------------------------
# Poses
# ----------------------------------------------------------------------------------------------------------------
def test_invert_pose_composes_to_identity_both_ways():
    T = random_T_cw(np.random.default_rng(3), 20)
    T_inv = invert_pose(T)
    assert T_inv.shape == (20, 4, 4)
    np.testing.assert_allclose(T @ T_inv, np.tile(np.eye(4), (20, 1, 1)), rtol=0, atol=1e-12)
    np.testing.assert_allclose(T_inv @ T, np.tile(np.eye(4), (20, 1, 1)), rtol=0, atol=1e-12)
    np.testing.assert_allclose(T_inv, np.linalg.inv(T), rtol=0, atol=1e-12)
    np.testing.assert_allclose(invert_pose(T[0]), np.linalg.inv(T[0]), rtol=0, atol=1e-12)


def test_camera_centers_equal_minus_R_transpose_t_and_map_to_the_camera_origin():
    T = random_T_cw(np.random.default_rng(4), 20)
    C = camera_centers(T)
    expected = np.stack([-R.T @ t for R, t in zip(T[:, :3, :3], T[:, :3, 3])])
    np.testing.assert_allclose(C, expected, rtol=0, atol=1e-12)
    # x_c = R C + t = 0, and C is the translation of T_wc.
    np.testing.assert_allclose(np.einsum("bij,bj->bi", T[:, :3, :3], C) + T[:, :3, 3], 0.0, atol=1e-12)
    np.testing.assert_allclose(C, np.linalg.inv(T)[:, :3, 3], rtol=0, atol=1e-12)


def test_pose_matrix_builds_homogeneous_transform():
    R = rodrigues(np.array([0.0, 0.0, 1.0]), 0.3)
    t = np.array([1.0, 2.0, 3.0])
    T = pose_matrix(R, t)
    np.testing.assert_array_equal(T[:3, :3], R)
    np.testing.assert_array_equal(T[:3, 3], t)
    np.testing.assert_array_equal(T[3], [0.0, 0.0, 0.0, 1.0])


def test_validate_poses_T_cw_accepts_single_batched_and_empty_poses():
    T = random_T_cw(np.random.default_rng(5), 3)
    out = validate_poses_T_cw(T[0])
    assert out.shape == (1, 4, 4)
    np.testing.assert_array_equal(out[0], T[0])
    np.testing.assert_array_equal(validate_poses_T_cw(T), T)
    assert validate_poses_T_cw(np.zeros((0, 4, 4))).shape == (0, 4, 4)


def _bad(kind: str) -> np.ndarray:
    T = random_T_cw(np.random.default_rng(6), 3)
    if kind == "scaled":
        T[1, :3, :3] *= 1.01
    elif kind == "sheared":
        T[1, 0, 1] += 1e-3
    elif kind == "reflection":
        T[1, :3, 0] *= -1.0
    elif kind == "last_row":
        T[2, 3, 0] = 0.5
    elif kind == "last_row_scale":
        T[0, 3, 3] = 2.0
    elif kind == "nan":
        T[1, 1, 3] = np.nan
    elif kind == "inf":
        T[0, 0, 0] = np.inf
    return T


@pytest.mark.parametrize(
    ("kind", "field", "message"),
    [
        ("scaled", "poses[1]", "orthonormal"),
        ("sheared", "poses[1]", "orthonormal"),
        ("reflection", "poses[1]", "determinant"),
        ("last_row", "poses", "last row"),
        ("last_row_scale", "poses", "last row"),
        ("nan", "poses", "NaN"),
        ("inf", "poses", "infinite"),
    ],
)
def test_validate_poses_T_cw_refuses_bad_poses_with_invalid_input(kind, field, message):
    with pytest.raises(InvalidInput, match=message) as err:
        validate_poses_T_cw(_bad(kind))
    assert err.value.field == field


@pytest.mark.parametrize("shape", [(3, 4), (2, 3, 4), (4,), (2, 4, 3), (1, 2, 4, 4)])
def test_validate_poses_T_cw_refuses_wrong_shape_with_invalid_input(shape):
    with pytest.raises(InvalidInput, match="shape") as err:
        validate_poses_T_cw(np.zeros(shape))
    assert err.value.field == "poses"


def test_validate_poses_T_cw_names_the_field_it_is_given():
    with pytest.raises(InvalidInput) as err:
        validate_poses_T_cw(np.zeros((3, 4)), field="T_cw")
    assert err.value.field == "T_cw"


# ----------------------------------------------------------------------------------------------------------------
# Looking along directions
# ----------------------------------------------------------------------------------------------------------------
def _directions(rng: np.random.Generator, n: int) -> np.ndarray:
    d = rng.normal(size=(n, 3)) * rng.uniform(0.1, 10.0, size=(n, 1))  # not unit
    return np.concatenate([d, [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [1.0, 1.0, -1e-3]]])


def test_look_rotations_are_proper_rotations_with_z_along_the_direction():
    d = _directions(np.random.default_rng(7), 100)
    R = look_rotations(d)
    assert R.shape == (len(d), 3, 3)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.tile(np.eye(3), (len(d), 1, 1)), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(R[:, 2], d / np.linalg.norm(d, axis=1, keepdims=True), rtol=0, atol=1e-12)


def test_look_rotations_at_roll_zero_have_level_horizon_and_image_up_toward_world_z():
    d = _directions(np.random.default_rng(8), 100)
    R = look_rotations(d)
    f = d / np.linalg.norm(d, axis=1, keepdims=True)
    x, y = R[:, 0], R[:, 1]
    np.testing.assert_allclose(x[:, 2], 0.0, atol=1e-12)  # camera x is horizontal
    assert np.all(-y[:, 2] >= 0)  # image up has a non-negative world-z component
    # Image up is the normalised projection of world +z onto the image plane.
    proj = np.array([0.0, 0.0, 1.0]) - f[:, 2:3] * f
    np.testing.assert_allclose(-y, proj / np.linalg.norm(proj, axis=1, keepdims=True), rtol=0, atol=1e-12)


@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("tilt", [0.0, 1e-8, 5e-7])
def test_look_rotations_near_plus_minus_z_use_world_y_as_up(sign, tilt):
    d = np.array([[tilt, 0.0, sign]])
    R = look_rotations(d)[0]
    np.testing.assert_allclose(R[2], d[0] / np.linalg.norm(d[0]), atol=1e-15)
    np.testing.assert_allclose(-R[1], [0.0, 1.0, 0.0], atol=1e-6)  # image up = world +y
    assert abs(R[0, 1]) < 1e-12  # camera x is perpendicular to world y
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


def test_look_rotations_just_outside_the_pole_tolerance_use_world_z_as_up():
    d = np.array([[1e-4, 0.0, 1.0]])  # 1e-4 rad from +z: image up is the projection of +z, i.e. towards −x
    R = look_rotations(d)[0]
    assert -R[1, 2] > 0
    assert -R[1, 0] < -0.99
    assert abs(R[0, 2]) < 1e-12


def test_look_rotations_roll_turns_about_the_optical_axis_by_the_docstring_convention():
    rng = np.random.default_rng(9)
    d = _directions(rng, 30)
    rolls = rng.uniform(-np.pi, np.pi, size=len(d))
    R0 = look_rotations(d)
    R = look_rotations(d, rolls)
    c, s = np.cos(rolls)[:, None], np.sin(rolls)[:, None]
    np.testing.assert_allclose(R[:, 0], c * R0[:, 0] + s * R0[:, 1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(R[:, 1], -s * R0[:, 0] + c * R0[:, 1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(R[:, 2], R0[:, 2], rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    # Equivalently, each row triple is rotated by the roll angle about the optical axis (Rodrigues).
    for i in range(len(d)):
        Q = rodrigues(R0[i, 2], rolls[i])
        np.testing.assert_allclose(R[i], R0[i] @ Q.T, rtol=0, atol=1e-12)


def test_look_rotations_roll_of_half_pi_maps_x_to_old_y_and_y_to_minus_old_x():
    d = np.array([[1.0, 2.0, 0.5]])
    R0 = look_rotations(d)[0]
    R = look_rotations(d, np.array([np.pi / 2]))[0]
    np.testing.assert_allclose(R[0], R0[1], atol=1e-15)
    np.testing.assert_allclose(R[1], -R0[0], atol=1e-15)


def test_look_rotations_scalar_roll_applies_to_every_direction():
    d = _directions(np.random.default_rng(10), 5)
    np.testing.assert_allclose(look_rotations(d, 0.4), look_rotations(d, np.full(len(d), 0.4)), atol=0)


def test_look_at_T_cw_projects_the_target_to_the_principal_point_with_positive_depth():
    rng = np.random.default_rng(11)
    cam = Camera(fx=500.0, fy=480.0, cx=311.5, cy=250.25, width=640, height=480)
    target = np.array([1.0, -2.0, 0.5])
    positions = target + rng.normal(scale=4.0, size=(40, 3))
    positions = np.concatenate([positions, [target + [0.0, 0.0, 3.0], target - [0.0, 0.0, 2.0]]])  # from ±z
    T = look_at_T_cw(positions, target)
    Xc = np.einsum("bij,j->bi", T[:, :3, :3], target) + T[:, :3, 3]
    assert np.all(Xc[:, 2] > 0)
    np.testing.assert_allclose(Xc[:, 2], np.linalg.norm(positions - target, axis=1), rtol=1e-12)
    np.testing.assert_allclose(cam.project(Xc), np.tile([cam.cx, cam.cy], (len(positions), 1)), rtol=0, atol=1e-9)
    np.testing.assert_allclose(camera_centers(T), positions, rtol=0, atol=1e-12)


def test_look_poses_T_cw_share_the_position_and_use_look_rotations():
    rng = np.random.default_rng(12)
    d = _directions(rng, 10)
    rolls = rng.uniform(-1, 1, size=len(d))
    p = np.array([3.0, -1.0, 2.0])
    T = look_poses_T_cw(p, d, rolls)
    np.testing.assert_allclose(T[:, :3, :3], look_rotations(d, rolls), atol=0)
    np.testing.assert_allclose(camera_centers(T), np.tile(p, (len(d), 1)), rtol=0, atol=1e-12)
    validate_poses_T_cw(T)


# ----------------------------------------------------------------------------------------------------------------
# Fibonacci sphere
# ----------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [1, 2, 7, 100, 4000])
def test_fibonacci_sphere_gives_n_unit_vectors(n):
    v = fibonacci_sphere(n)
    assert v.shape == (n, 3)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, rtol=1e-14)


def test_fibonacci_sphere_is_nearly_uniform():
    n = 4000
    v = fibonacci_sphere(n)
    assert np.linalg.norm(v.mean(axis=0)) < 2.0 / np.sqrt(n) * 0.1  # far better than random sampling
    octant = (v[:, 0] > 0).astype(int) * 4 + (v[:, 1] > 0) * 2 + (v[:, 2] > 0)
    counts = np.bincount(octant, minlength=8)
    np.testing.assert_allclose(counts, n / 8, rtol=0.02)
    # Any hemisphere holds about half the points.
    rng = np.random.default_rng(13)
    for axis in rng.normal(size=(20, 3)):
        frac = np.mean(v @ axis > 0)
        assert abs(frac - 0.5) < 0.01
    # No two points are much closer than the mean spacing sqrt(4π / n).
    gram = v[:800] @ v.T
    np.fill_diagonal(gram[:, :800], -1.0)
    nearest = np.arccos(np.clip(gram.max(axis=1), -1, 1))
    assert nearest.min() > 0.5 * np.sqrt(4 * np.pi / n)


def test_fibonacci_sphere_follows_its_documented_lattice():
    n = 9
    v = fibonacci_sphere(n)
    i = np.arange(n)
    np.testing.assert_allclose(v[:, 2], 1 - (2 * i + 1) / n, rtol=0, atol=1e-15)
    azimuth = np.arctan2(v[:, 1], v[:, 0])
    expected = np.angle(np.exp(1j * i * np.pi * (3 - np.sqrt(5))))
    np.testing.assert_allclose(azimuth, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("n", [0, -3, 2.5, 10.0, True, "12", None])
def test_fibonacci_sphere_with_invalid_n_raises_invalid_input(n):
    with pytest.raises(InvalidInput) as err:
        fibonacci_sphere(n)
    assert err.value.field == "n_directions"


# ----------------------------------------------------------------------------------------------------------------
# Camera
# ----------------------------------------------------------------------------------------------------------------
def test_camera_from_K_round_trip():
    cam = Camera(fx=512.5, fy=498.0, cx=320.25, cy=239.5, width=640, height=480)
    K = cam.K
    np.testing.assert_array_equal(K, [[512.5, 0.0, 320.25], [0.0, 498.0, 239.5], [0.0, 0.0, 1.0]])
    again = Camera.from_K(K, 640, 480)
    assert again == cam
    np.testing.assert_array_equal(again.K, K)
    assert Camera(**cam.to_dict()) == cam


def test_camera_from_K_with_skew_or_bad_last_row_raises_invalid_input():
    K = np.array([[500.0, 2.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
    with pytest.raises(InvalidInput) as err:
        Camera.from_K(K, 640, 480)
    assert err.value.field == "K"
    K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 2.0]])
    with pytest.raises(InvalidInput) as err:
        Camera.from_K(K, 640, 480)
    assert err.value.field == "K"


def test_camera_project_is_the_pinhole_model():
    cam = Camera(fx=400.0, fy=300.0, cx=320.0, cy=200.0, width=640, height=400)
    pts = np.array([[0.0, 0.0, 2.0], [1.0, -0.5, 4.0], [-2.0, 1.0, 1.0]])
    np.testing.assert_allclose(cam.project(pts), [[320.0, 200.0], [420.0, 162.5], [-480.0, 500.0]])


@pytest.mark.parametrize("factor", [0.5, 0.25, 2.0])
def test_a_scaled_camera_projects_to_scaled_pixels_and_its_pixel_edges_to_pixel_edges(factor):
    cam = Camera(fx=400.0, fy=300.0, cx=320.0, cy=200.0, width=640, height=400)
    small = cam.scaled(factor)
    assert (small.width, small.height) == (640 * factor, 400 * factor)
    pts = np.array([[0.0, 0.0, 2.0], [1.0, -0.5, 4.0], [-2.0, 1.0, 1.0]])
    np.testing.assert_allclose(small.project(pts), factor * cam.project(pts), rtol=1e-15)
    # The image's corners (pixel edges 0 and width) stay its corners: the field of view is unchanged.
    corner_rays = np.array(
        [[-cam.cx / cam.fx, -cam.cy / cam.fy, 1.0], [(640 - cam.cx) / cam.fx, (400 - cam.cy) / cam.fy, 1.0]]
    )
    np.testing.assert_allclose(small.project(corner_rays), [[0.0, 0.0], [small.width, small.height]], atol=1e-12)


@pytest.mark.parametrize("factor", [0.33, 0.0, -0.5, float("inf"), float("nan")])
def test_a_scale_that_gives_no_whole_pixels_raises_invalid_input(factor):
    with pytest.raises(InvalidInput) as err:
        Camera(fx=400.0, fy=300.0, cx=320.0, cy=200.0, width=640, height=400).scaled(factor)
    assert err.value.field == "factor"


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"fx": -500.0}, "camera.fx"),
        ({"fy": 0.0}, "camera.fy"),
        ({"width": 0}, "camera.width"),
        ({"height": -480}, "camera.height"),
        ({"width": 640.0}, "camera.width"),
        ({"height": 480.5}, "camera.height"),
        ({"width": True}, "camera.width"),
        ({"cx": np.nan}, "camera.cx"),
        ({"fy": np.inf}, "camera.fy"),
        ({"cy": "240"}, "camera.cy"),
        ({"fx": None}, "camera.fx"),
    ],
)
def test_camera_with_invalid_parameter_raises_invalid_input_naming_the_field(kwargs, field):
    params = {"fx": 500.0, "fy": 500.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480} | kwargs
    with pytest.raises(InvalidInput) as err:
        Camera(**params)
    assert err.value.field == field
    assert field in str(err.value)


def test_camera_from_K_with_nan_raises_invalid_input():
    with pytest.raises(InvalidInput) as err:
        Camera.from_K(np.array([[np.nan, 0.0, 1.0], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]]), 10, 10)
    assert err.value.field == "K"


def test_look_at_a_target_at_the_camera_position_raises_invalid_input():
    with pytest.raises(InvalidInput) as err:
        look_at_T_cw([[1.0, 2.0, 3.0], [0.0, 0.0, 5.0]], [0.0, 0.0, 5.0])
    assert err.value.field == "target" and "camera position 1" in str(err.value)


@pytest.mark.parametrize("direction", [[0.0, 0.0, 0.0], [np.nan, 0.0, 1.0], [np.inf, 0.0, 0.0]])
def test_look_rotations_of_a_zero_or_non_finite_direction_raise_invalid_input(direction):
    with pytest.raises(InvalidInput) as err:
        look_rotations([[1.0, 0.0, 0.0], direction])
    assert err.value.field == "directions"
