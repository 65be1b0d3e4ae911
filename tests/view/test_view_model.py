"""What the 3D view shows, against score() and literal transcriptions: the landmark sets of a pose, the graded
weights, the ramp, the sun's angles, plan files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lidia_core import InvalidInput, Spotlight, Sun, score
from lidia_core.demo import demo_map, demo_ring
from lidia_view.model import (
    DARK,
    HIDDEN,
    LIT,
    NO_VALUE,
    OUTSIDE,
    RAMP,
    landmark_sets,
    ramp_colors,
    read_plan,
    sun_angles,
    sun_direction,
)


@pytest.fixture(scope="module")
def demo():
    return demo_map()


def fim_traces(points: np.ndarray, T_cw: np.ndarray, sigma: float) -> np.ndarray:
    """Per-landmark trace of σ⁻²/d² · AᵀPA (the paper's world perturbation, p = X), written out: tr P = 2 and
    tr([p]×ᵀ P [p]×) = 2‖p‖² − ‖p × u‖²."""
    centre = -T_cw[:3, :3].T @ T_cw[:3, 3]
    d = points - centre
    dist = np.linalg.norm(d, axis=1)
    u = d / dist[:, None]
    cross = np.cross(points, u)
    return (2 + 2 * np.sum(points**2, 1) - np.sum(cross**2, 1)) / dist**2 / sigma**2


LIGHTS = {
    "sun": [Sun((-0.6, -0.3, -0.74))],
    "sun and headlamp": [Sun((0.3, -0.5, -0.8)), Spotlight.from_degrees((0, 0, 0), (0, 0, 1), 20, frame="camera")],
    "offset lamp": [Spotlight.from_degrees((0.5, 0, 0), (0, 0, 1), 25, frame="camera")],
    "world spot, camera sun": [Spotlight.from_degrees((9, 3, 6), (-1, -0.3, -0.6), 30, intensity=40.0),
                               Sun((0, 0.2, 1), frame="camera", intensity=0.5)],
}


@pytest.mark.parametrize("case", list(LIGHTS))
def test_view_sets_and_weights_sum_to_the_scores_of_each_pose(demo, case):
    lights = LIGHTS[case]
    T = demo_ring()[[0, 5, 13]]
    result = score(demo.landmarks, demo.scene, demo.camera, T, lights, normals=demo.normals, perturbation="world")
    for k in range(len(T)):
        sets = landmark_sets(demo, T[k], lights)
        c = sets.classes
        t = fim_traces(demo.landmarks.points, T[k], demo.landmarks.sigma)
        assert (c == LIT).sum() == result.n_lidia[k]
        assert (c >= DARK).sum() == result.n_geo[k]
        assert (c >= HIDDEN).sum() == result.n_fov[k]
        np.testing.assert_allclose(t[c == LIT].sum(), result.lidia[k], rtol=1e-9)
        np.testing.assert_allclose(t[c >= DARK].sum(), result.fif[k], rtol=1e-9)
        np.testing.assert_allclose((sets.weights * t).sum(), result.graded[k], rtol=1e-9, atol=1e-12)
        assert np.all(sets.weights[c != LIT] == 0) and np.all((sets.weights >= 0) & (sets.weights <= 1))
        assert sum(sets.counts().values()) == len(demo.landmarks)


def test_view_landmarks_behind_the_camera_are_outside(demo):
    T = demo_ring()[:1]
    C = -T[0, :3, :3].T @ T[0, :3, 3]
    forward = T[0, 2, :3]  # the optical axis in the world
    behind = (demo.landmarks.points - C) @ forward < 0
    sets = landmark_sets(demo, T[0], [Sun((0, 0, -1))])
    assert np.all(sets.classes[behind] == OUTSIDE)


def test_view_ramp_ends_and_missing_values():
    colors = ramp_colors([0.0, 10.0, 5.0, -np.inf, np.nan, 20.0], 0.0, 10.0)
    np.testing.assert_array_equal(colors[0], RAMP[0])
    np.testing.assert_array_equal(colors[1], RAMP[-1])
    np.testing.assert_array_equal(colors[2], RAMP[2])  # the middle anchor of five
    np.testing.assert_array_equal(colors[3], NO_VALUE)
    np.testing.assert_array_equal(colors[4], NO_VALUE)
    np.testing.assert_array_equal(colors[5], RAMP[-1])  # clipped


def test_view_sun_angles_round_trip_and_literal_cases():
    np.testing.assert_allclose(sun_direction(0, 0), [-1, 0, 0], atol=1e-15)  # a sun on +x lights along −x
    np.testing.assert_allclose(sun_direction(90, 0), [0, -1, 0], atol=1e-15)
    np.testing.assert_allclose(sun_direction(0, 90), [0, 0, -1], atol=1e-15)  # overhead
    for az, el in [(30.0, 10.0), (-120.0, -45.0), (179.0, 80.0)]:
        np.testing.assert_allclose(sun_angles(sun_direction(az, el)), (az, el), atol=1e-9)


def test_view_reads_a_plan_from_lidia_plan_json(demo, tmp_path):
    from lidia_service.handlers import plan_request
    from lidia_service.schemas import PlanRequest, parse_model, poses_to_T_cw

    request = parse_model(PlanRequest, {"mode": "sphere", "iterations": 400, "lights": [{"type": "sun", "direction": [-1, 0, 0]}],
                                        "sphere": {"center": {"x": 1.5, "y": 0, "z": 0}, "radius": 8.0},
                                        "start": {"x": 1.5, "y": 8, "z": 0}, "goal": {"x": 1.5, "y": -8, "z": 0}}, "plan")  # fmt: skip
    response = plan_request(demo, request)
    path = tmp_path / "plan.json"
    path.write_text(response.model_dump_json())
    poses = read_plan(path)
    assert len(poses) == len(response.nodes) > 1
    from lidia_service.schemas import QualityRequest

    T = poses_to_T_cw(parse_model(QualityRequest, {"poses": poses}, "plan").poses)
    np.testing.assert_allclose(T, np.array([n.T_cw for n in response.nodes]), atol=1e-12)


def test_view_reads_a_plan_as_poses_and_refuses_others(tmp_path):
    good = tmp_path / "poses.json"
    good.write_text(json.dumps({"poses": [{"T_cw": np.eye(4).tolist()}]}))
    assert read_plan(good) == [{"T_cw": np.eye(4).tolist()}]
    for body, field in [("[1, 2]", "bad"), ('{"nodes": [{"quality": 1}]}', "nodes[0]"), ("{", "bad")]:
        bad = tmp_path / "bad.json"
        bad.write_text(body)
        with pytest.raises(InvalidInput) as info:
            read_plan(bad)
        assert field in info.value.field
