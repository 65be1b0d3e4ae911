"""The wire format: three pose forms that mean the same pose, the body frame, lights, and what is refused."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from lidia_core import InvalidInput, score
from lidia_core.demo import demo_map
from lidia_core.geometry import invert_pose, look_at_T_cw, matrix_to_quat_wxyz
from lidia_service.schemas import (
    R_BODY_FROM_OPTICAL,
    QualityRequest,
    T_cw_to_wire,
    lights_from_specs,
    parse_model,
    poses_to_T_cw,
)
from tests.wire import score_stored


@pytest.fixture(scope="module")
def demo():
    return demo_map()


def three_forms(T_cw: np.ndarray) -> list[dict]:
    """One pose written as ROS T_wc, as COLMAP q_cw/t_cw and as a T_cw matrix, built here independently."""
    T_wc = np.linalg.inv(T_cw)
    q_wc = matrix_to_quat_wxyz(T_wc[:3, :3])
    ros = {"position": dict(zip("xyz", T_wc[:3, 3].tolist())),
           "orientation": {"x": q_wc[1], "y": q_wc[2], "z": q_wc[3], "w": q_wc[0]}}  # fmt: skip
    colmap = {"q_cw": matrix_to_quat_wxyz(T_cw[:3, :3]).tolist(), "t_cw": T_cw[:3, 3].tolist()}
    matrix = {"T_cw": T_cw.tolist()}
    return [ros, colmap, matrix]


def test_the_three_pose_forms_score_identically(demo):
    T = look_at_T_cw([[13.0, 3.0, 4.0], [-6.0, 11.0, -2.0]], [0.3, 0.0, 0.2])
    lights = [{"type": "sun", "direction": [-1.0, 0.2, -0.3]}]
    reference = score(demo.landmarks, demo.scene, demo.camera, T, lights_from_specs(
        parse_model(QualityRequest, {"poses": [], "lights": lights}, "t").lights), normals=demo.normals)  # fmt: skip
    for form in range(3):
        request = parse_model(QualityRequest, {"poses": [three_forms(t)[form] for t in T], "lights": lights}, "t")
        np.testing.assert_allclose(poses_to_T_cw(request.poses), T, atol=1e-12)
        response = score_stored(demo, request)
        np.testing.assert_allclose([r.lidia for r in response.results], reference.lidia, rtol=1e-9)
        np.testing.assert_allclose([r.fif for r in response.results], reference.fif, rtol=1e-9)
        assert [r.n_geo for r in response.results] == reference.n_geo.tolist()
        assert response.map_checksum == demo.landmarks.checksum


def test_body_frame_pose_looks_along_its_x_axis():
    # A camera_link at (10, 0, 0) with identity orientation looks along world +x, with z up.
    request = parse_model(QualityRequest, {"camera_frame": "body", "poses": [
        {"position": {"x": 10.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}]}, "t")  # fmt: skip
    T_cw = poses_to_T_cw(request.poses, request.camera_frame)[0]
    R_wc = T_cw[:3, :3].T
    np.testing.assert_allclose(R_wc[:, 2], [1, 0, 0], atol=1e-12)  # optical z = body x
    np.testing.assert_allclose(R_wc[:, 0], [0, -1, 0], atol=1e-12)  # optical x (right) = -body y
    np.testing.assert_allclose(R_wc[:, 1], [0, 0, -1], atol=1e-12)  # optical y (down) = -body z
    np.testing.assert_allclose(invert_pose(T_cw)[:3, 3], [10, 0, 0], atol=1e-12)
    # The conventional camera_link -> optical quaternion (x, y, z, w) = (0.5, -0.5, 0.5, -0.5).
    np.testing.assert_allclose(matrix_to_quat_wxyz(R_BODY_FROM_OPTICAL) * -1, [-0.5, 0.5, -0.5, 0.5])


def test_wire_round_trip_of_a_pose():
    T = look_at_T_cw([[3.0, -2.0, 1.0]], [0.0, 0.5, 0.0])[0]
    wire = T_cw_to_wire(T)
    for form in ({"position": wire["pose"]["position"], "orientation": wire["pose"]["orientation"]},
                 {"q_cw": wire["q_cw"], "t_cw": wire["t_cw"]}, {"T_cw": wire["T_cw"]}):  # fmt: skip
        request = parse_model(QualityRequest, {"poses": [form]}, "t")
        np.testing.assert_allclose(poses_to_T_cw(request.poses)[0], T, atol=1e-12)


IDENTITY = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]


@pytest.mark.parametrize(
    ("pose", "where"),
    [
        ({"T_cw": IDENTITY[:3]}, "poses[0].T_cw"),
        ({"T_cw": [row[:3] for row in IDENTITY]}, "poses[0].T_cw[0]"),
        ({"T_cw": IDENTITY, "q_cw": [1, 0, 0, 0], "t_cw": [0, 0, 0]}, "poses[0]"),
        ({"q_cw": [1, 0, 0, 0]}, "poses[0]"),
        ({"position": {"x": 0, "y": 0, "z": 0}}, "poses[0]"),
        (
            {"position": {"x": True, "y": 0, "z": 0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}},
            "poses[0].position.x",
        ),
        ({"q_cw": [1, 0, 0, 0], "t_cw": [0, 0, float("nan")]}, "poses[0].t_cw[2]"),
        ({"q_cw": [1, 0, 0, 0], "t_cw": [0, 0, 1e300]}, "poses[0].t_cw[2]"),
        ({"q_cw": [1, 0, 0, 0], "t_cw": [0, 0, 0], "frame": "map"}, "poses[0].frame"),
        ({"q_cw": [1, 0, 0, 0], "t_cw": ["0", 0, 0]}, "poses[0].t_cw[0]"),
    ],
)
def test_malformed_poses_are_refused_naming_the_field(pose, where):
    with pytest.raises(InvalidInput) as err:
        parse_model(QualityRequest, {"poses": [pose]}, "req")
    assert err.value.field == f"req: {where}"


@pytest.mark.parametrize(
    ("pose", "field"),
    [
        ({"q_cw": [1.01, 0, 0, 0], "t_cw": [0, 0, 0]}, "poses[0].q_cw"),
        (
            {"position": {"x": 0, "y": 0, "z": 0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 0.5}},
            "poses[0].orientation",
        ),
        ({"T_cw": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, "poses[0].T_cw"),
        ({"T_cw": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]}, "poses[0].T_cw"),
    ],
)
def test_poses_that_are_not_rigid_are_refused(pose, field):
    request = parse_model(QualityRequest, {"poses": [pose]}, "req")
    with pytest.raises(InvalidInput) as err:
        poses_to_T_cw(request.poses)
    assert err.value.field == field


def test_quaternion_within_tolerance_is_normalised():
    request = parse_model(QualityRequest, {"poses": [{"q_cw": [1.0005, 0, 0, 0], "t_cw": [0, 0, 0]}]}, "t")
    np.testing.assert_allclose(poses_to_T_cw(request.poses)[0], np.eye(4), atol=1e-12)


def test_lights_convert_and_bad_lights_are_refused():
    request = parse_model(QualityRequest, {"poses": [], "lights": [
        {"type": "sun", "direction": [0, 0, -2]},
        {"type": "spot", "position": [1, 2, 3], "direction": [0, 1, 0], "half_angle_deg": 30, "frame": "camera"}]}, "t")  # fmt: skip
    sun, spot = lights_from_specs(request.lights)
    np.testing.assert_allclose(sun.direction, [0, 0, -1])
    assert spot.frame == "camera" and spot.half_angle == pytest.approx(np.pi / 6)
    for bad, where in (({"type": "spot", "position": [0, 0, 0], "direction": [0, 0, 1], "half_angle_deg": 0}, "half_angle_deg"),
                       ({"type": "laser", "direction": [0, 0, 1]}, "lights[0]"),
                       ({"type": "sun", "direction": [0, 0, 1], "frame": "map"}, "frame")):  # fmt: skip
        with pytest.raises(InvalidInput) as err:
            parse_model(QualityRequest, {"poses": [], "lights": [bad]}, "t")
        assert where in err.value.field
    request = parse_model(QualityRequest, {"poses": [], "lights": [{"type": "sun", "direction": [0, 0, 0]}]}, "t")
    with pytest.raises(InvalidInput) as err:
        lights_from_specs(request.lights)
    assert err.value.field == "lights[0].direction"


def test_request_model_is_strict_about_unknown_keys():
    with pytest.raises(ValidationError):
        QualityRequest.model_validate({"poses": [], "metrik": "trace"})


def test_the_wire_and_the_core_apply_one_rigidity_rule_and_one_quaternion_rule():
    from lidia_core.geometry import QUATERNION_NORM_TOLERANCE, RIGIDITY_TOLERANCE, quat_wxyz_to_matrix
    from lidia_core.geometry import validate_poses_T_cw as core_check

    def message(exc) -> str:
        return str(exc.value).split(": ", 1)[1]

    for stretch, refused in ((1 + 0.2 * RIGIDITY_TOLERANCE, False), (1 + 3 * RIGIDITY_TOLERANCE, True)):
        T = np.eye(4)
        T[:3, :3] *= stretch  # |R·Rᵀ − I| ≈ 2 (s − 1), |det R − 1| ≈ 3 (s − 1): inside, then outside the tolerance
        T[0, 3] = 2.0
        wire = {"poses": [{"T_cw": np.eye(4).tolist()}, {"T_cw": T.tolist()}]}
        poses = parse_model(QualityRequest, wire, "t").poses
        if not refused:
            core_check(T)
            np.testing.assert_array_equal(poses_to_T_cw(poses)[1], T)
            continue
        with pytest.raises(InvalidInput) as core:
            core_check(T[None])
        with pytest.raises(InvalidInput) as over_wire:
            poses_to_T_cw(poses)
        assert over_wire.value.field == "poses[1].T_cw" and message(over_wire) == message(core)
    for norm, refused in ((1 + 0.5 * QUATERNION_NORM_TOLERANCE, False), (1 + 2 * QUATERNION_NORM_TOLERANCE, True)):
        q = [norm, 0.0, 0.0, 0.0]
        poses = parse_model(QualityRequest, {"poses": [{"q_cw": q, "t_cw": [0.0, 0.0, 1.0]}]}, "t").poses
        if not refused:
            np.testing.assert_allclose(poses_to_T_cw(poses)[0, :3, :3], quat_wxyz_to_matrix(q), atol=0)
            continue
        with pytest.raises(InvalidInput) as core:
            quat_wxyz_to_matrix(q)
        with pytest.raises(InvalidInput) as over_wire:
            poses_to_T_cw(poses)
        assert over_wire.value.field == "poses[0].q_cw" and message(over_wire) == message(core)
