"""The graded photometric model: weights from the curves, monotone in incidence and view, 0 in shadow, lights add."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from lidia_core import InvalidInput, Scene, Spotlight, Sun, look_at_T_cw, score
from lidia_core.information import pair_trace
from lidia_core.photometry import GradedParams, detectability, view_weight
from tests.scenes import lm

PARAMS = GradedParams()


@pytest.fixture(scope="module")
def floor():
    box = trimesh.creation.box(extents=(20.0, 20.0, 0.2))
    box.apply_translation((0.0, 0.0, -0.1))
    return Scene.from_trimesh(box)


def camera_at(beta: float, distance: float = 5.0):
    return look_at_T_cw([[distance * np.sin(beta), 0.0, distance * np.cos(beta)]], [0.0, 0.0, 0.0])


def graded_of(floor, square_camera, lights, beta, points=((0.0, 0.0, 0.0),), params=PARAMS):
    landmarks = lm(points)
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    return score(landmarks, floor, square_camera, camera_at(beta), lights, normals=normals, graded=params,
                 perturbation="world")


@pytest.mark.parametrize(("alpha", "beta"), [(0.0, 0.0), (0.5, 0.3), (1.0, 0.9), (1.3, 0.2), (0.2, 1.35)])
def test_plane_lit_at_alpha_seen_at_beta_gets_the_curves_weight(floor, square_camera, alpha, beta):
    sun = Sun((np.sin(alpha), 0.0, -np.cos(alpha)))
    r = graded_of(floor, square_camera, [sun], beta)
    C = -camera_at(beta)[0, :3, :3].T @ camera_at(beta)[0, :3, 3]
    info = pair_trace(np.zeros((1, 3)), C, 1.0)[0]
    expected = detectability(np.array([np.cos(alpha)]))[0] * view_weight(np.array([np.cos(beta)]))[0] * info
    assert r.graded[0] == pytest.approx(expected, rel=1e-9)
    assert r.lidia[0] == pytest.approx(info, rel=1e-12)


def test_weight_grows_with_incidence_and_frontal_viewing(floor, square_camera):
    by_alpha = [
        graded_of(floor, square_camera, [Sun((np.sin(a), 0, -np.cos(a)))], 0.3).graded[0] for a in (1.4, 1.1, 0.7, 0.0)
    ]
    assert all(b > a for a, b in zip(by_alpha, by_alpha[1:]))
    sun = Sun((0.0, 0.0, -1.0))
    weights = []
    for beta in (1.4, 1.1, 0.7, 0.2):
        r = graded_of(floor, square_camera, [sun], beta)
        weights.append(r.graded[0] / r.lidia[0])
    assert all(b > a for a, b in zip(weights, weights[1:]))
    e = np.linspace(0, 3, 50)
    assert np.all(np.diff(detectability(e)) >= 0) and detectability(np.array([0.0]))[0] == 0.0
    assert np.all(np.diff(view_weight(np.linspace(0, 1, 50))) >= 0) and view_weight(np.array([1.0]))[
        0
    ] == pytest.approx(1.0)


def test_landmark_in_shadow_gets_zero(square_camera):
    floor = trimesh.creation.box(extents=(20.0, 20.0, 0.2))
    floor.apply_translation((0.0, 0.0, -0.1))
    plate = trimesh.creation.box(extents=(2.0, 2.0, 0.05))
    plate.apply_translation((0.0, 0.0, 1.0))
    scene = Scene.from_trimesh(trimesh.util.concatenate([floor, plate]))
    points = [(0.0, 0.0, 0.0), (4.0, 0.0, 0.0)]  # under the plate; in the open
    T = look_at_T_cw([[6.0, 0.0, 0.6]], [1.0, 0.0, 0.0])
    r = score(lm(points), scene, square_camera, T, [Sun((0.0, 0.0, -1.0))], normals=np.tile([0, 0, 1.0], (2, 1)),
              include_landmark_ids=True)  # fmt: skip
    assert r.n_geo[0] == 2 and r.lidia_ids[0].tolist() == [1]
    only_open = score(lm(points[1:]), scene, square_camera, T, [Sun((0.0, 0.0, -1.0))], normals=[[0, 0, 1.0]])
    assert r.graded[0] == pytest.approx(only_open.graded[0], rel=1e-12)  # the shadowed one adds nothing


def test_two_lights_add_their_irradiance(floor, square_camera):
    a, b = Sun((0.6, 0.0, -0.8), intensity=0.15), Spotlight((0.0, 0.0, 2.0), (0.0, 0.0, -1.0), 0.5, intensity=0.4)
    beta = 0.4
    C = -camera_at(beta)[0, :3, :3].T @ camera_at(beta)[0, :3, 3]
    info = pair_trace(np.zeros((1, 3)), C, 1.0)[0]
    e = 0.15 * 0.8 + 0.4 / 4.0  # the sun at cos 0.8; the spot 2 m above, normal incidence
    expected = detectability(np.array([e]))[0] * view_weight(np.array([np.cos(beta)]))[0] * info
    assert graded_of(floor, square_camera, [a, b], beta).graded[0] == pytest.approx(expected, rel=1e-9)
    alone = graded_of(floor, square_camera, [a], beta).graded[0]
    assert alone < expected


def test_thin_surface_seen_from_behind_uses_the_flipped_normal(floor, square_camera):
    # The landmark's stored normal points down (-z): the camera above sees its other side, lit by the sun above.
    r = score(lm([(0.0, 0.0, 0.0)]), floor, square_camera, camera_at(0.2), [Sun((0, 0, -1.0))], normals=[[0, 0, -1.0]])
    up = score(lm([(0.0, 0.0, 0.0)]), floor, square_camera, camera_at(0.2), [Sun((0, 0, -1.0))], normals=[[0, 0, 1.0]])
    assert r.graded[0] == pytest.approx(up.graded[0], rel=1e-12) and r.graded[0] > 0


_DEMO = {}


def _demo():
    from lidia_core.demo import demo_map

    if "m" not in _DEMO:
        _DEMO["m"] = demo_map()
    return _DEMO["m"]


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), metric=st.sampled_from(["trace", "logdet", "min_eig"]))
def test_graded_is_at_most_lidia(seed, metric):
    # Weights in [0, 1], and 0 for every unlit landmark: Σ w·F ⪯ Σ_lit F, so every metric is at most LIDIA's.
    rng = np.random.default_rng(seed)
    stored = _demo()
    T = look_at_T_cw(rng.normal(size=(3, 3)) * 8 + [0, 0, 3], rng.normal(size=3))
    lights = [Sun(rng.normal(size=3) + 1e-3, intensity=float(rng.uniform(0.1, 3))),
              Spotlight.from_degrees((0, 0, 0), (0, 0, 1), 30.0, frame="camera", intensity=float(rng.uniform(1, 50)))]  # fmt: skip
    r = score(stored.landmarks, stored.scene, stored.camera, T, lights, normals=stored.normals, metric=metric)
    finite = np.isfinite(r.lidia)
    assert np.all(r.graded[finite] <= r.lidia[finite] + 1e-9 * np.abs(r.lidia[finite]))
    assert np.all(r.graded[~finite] == -np.inf)


def test_graded_needs_normals_and_a_mesh(square_camera, floor):
    with pytest.raises(InvalidInput):
        score(lm([(0, 0, 0)]), floor, square_camera, camera_at(0.1), [], graded=PARAMS)
    with pytest.raises(InvalidInput):
        score(lm([(0, 0, 0)]), None, square_camera, camera_at(0.1), [], normals=[[0, 0, 1.0]])
    r = score(lm([(0, 0, 0)]), floor, square_camera, camera_at(0.1), [])
    assert r.graded is None


def _fixed_in_world(light, T_cw: np.ndarray):
    """The world-fixed light a camera-mounted one is at the pose T_cw (4, 4), with its intensity."""
    R_wc, C = T_cw[:3, :3].T, -T_cw[:3, :3].T @ T_cw[:3, 3]
    if isinstance(light, Sun):
        return Sun(R_wc @ light.direction, intensity=light.intensity)
    return Spotlight(R_wc @ light.position + C, R_wc @ light.direction, light.half_angle, intensity=light.intensity)


@pytest.mark.parametrize(
    "mounted",
    [
        Spotlight.from_degrees((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 25.0, frame="camera", intensity=60.0),
        Spotlight.from_degrees((0.5, -0.3, 0.2), (0.05, 0.1, 1.0), 30.0, frame="camera", intensity=60.0),
        Sun((0.2, 0.3, 1.0), frame="camera", intensity=0.7),
    ],
    ids=["headlamp", "offset-spot", "mounted-sun"],
)
@pytest.mark.parametrize("with_sun", [False, True], ids=["alone", "with-a-world-sun"])
def test_mounted_light_weights_as_its_world_fixed_equivalent(mounted, with_sun):
    # The pose-by-pose world-fixed light goes through the per-landmark table; the mounted one through the
    # per-pair path (the headlamp through its no-ray shortcut): both must give the same graded quality.
    stored = _demo()
    rng = np.random.default_rng(3)
    T = look_at_T_cw(rng.normal(size=(6, 3)) * 3 + [9.0, 4.0, 3.0], rng.normal(size=(6, 3)) * 0.5)
    world = [Sun((-0.6, -0.3, -0.7), intensity=0.4)] if with_sun else []
    both = score(stored.landmarks, stored.scene, stored.camera, T, world + [mounted], normals=stored.normals)
    assert np.all(both.n_geo > 100) and np.any(both.graded > 0)
    for b in range(T.shape[0]):
        fixed = score(stored.landmarks, stored.scene, stored.camera, T[b : b + 1],
                      world + [_fixed_in_world(mounted, T[b])], normals=stored.normals)  # fmt: skip
        assert both.graded[b] == pytest.approx(fixed.graded[0], rel=1e-9, abs=1e-12)
        assert both.lidia[b] == pytest.approx(fixed.lidia[0], rel=1e-12)


def test_graded_params_take_numpy_numbers_and_refuse_bools():
    params = GradedParams(irradiance_threshold=np.float32(0.5), view_width=np.float64(0.05))
    assert params.irradiance_threshold == pytest.approx(0.5)
    with pytest.raises(InvalidInput) as err:
        GradedParams(view_threshold=True)
    assert err.value.field == "graded.view_threshold"
