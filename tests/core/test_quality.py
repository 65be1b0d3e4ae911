"""score(): the sets of eq. (17)–(27) and the qualities of eq. (28), against hand-built scenes and a brute force."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lidia_core import Camera, InvalidInput, LandmarkMap, Scene, Spotlight, Sun, look_at_T_cw, score
from lidia_core.geometry import camera_centers, invert_pose, look_poses_T_cw, pose_matrix
from lidia_core.information import pair_trace
from tests.scenes import lm

IDENTITY = np.eye(4)[None]


def brute_force(landmarks: LandmarkMap, scene, camera: Camera, T_cw, lit_world: np.ndarray):
    """A per-pose, per-landmark reference: literal projection (eq. 6, 20), one segment per landmark (eq. 19)."""
    out = []
    for T in T_cw:
        C = -T[:3, :3].T @ T[:3, 3]
        fov, geo = [], []
        for i, X in enumerate(landmarks.points):
            Xc = T[:3, :3] @ X + T[:3, 3]
            if Xc[2] <= 0:
                continue
            u, v = camera.fx * Xc[0] / Xc[2] + camera.cx, camera.fy * Xc[1] / Xc[2] + camera.cy
            if not (0 <= u <= camera.width and 0 <= v <= camera.height):
                continue
            fov.append(i)
            if scene is None or not scene.occluded_segments(X[None], C[None])[0]:
                geo.append(i)
        lit = [i for i in geo if lit_world[i]]
        tr = pair_trace(landmarks.points, C, landmarks.sigma)
        out.append((len(fov), len(geo), len(lit), tr[geo].sum(), tr[lit].sum(), set(lit)))
    return out


def test_score_wall_hides_what_is_behind_it(wall_scene, square_camera):
    points = np.array([[-1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [2.0, 0.5, 0.5]])
    T = look_at_T_cw([[-5.0, 0.0, 0.0]], [1.0, 0.0, 0.0])
    result = score(lm(points), wall_scene, square_camera, T, [Sun((1.0, 0.0, 0.0))], include_landmark_ids=True,
                   perturbation="world")
    assert (result.n_fov[0], result.n_geo[0]) == (3, 1)
    assert result.lidia_ids[0].tolist() == [0]
    expected = pair_trace(points[:1], camera_centers(T)[0], 1.0).sum()
    assert result.fif[0] == pytest.approx(expected, rel=1e-12)


def test_score_fov_edges_are_inclusive_and_exact(square_camera):
    # Identity pose, z = 1: u = 50 x + 50, v = 50 y + 50; the image is [0, 100] × [0, 100].
    points = np.array(
        [
            [1.0, 0.0, 1.0],  # u = 100: on the right edge, inside
            [1.0 + 2e-5, 0.0, 1.0],  # u = 100.001: outside
            [-1.0, 0.0, 1.0],  # u = 0: on the left edge, inside
            [-1.0 - 2e-5, 0.0, 1.0],  # u = -0.001: outside
            [0.0, 1.0, 1.0],  # v = 100: inside
            [0.0, 1.0 + 2e-5, 1.0],  # outside
            [0.0, -1.0 - 2e-5, 1.0],  # outside
            [0.3, -0.2, 1.0],  # well inside
        ]
    )
    result = score(lm(points), None, square_camera, IDENTITY, [], include_landmark_ids=True)
    assert result.n_fov[0] == 4


def test_score_points_behind_the_camera_are_not_in_view(square_camera):
    points = np.array([[0.0, 0.0, -1.0], [0.2, 0.1, -5.0], [0.0, 0.0, 2.0], [0.0, 0.0, 0.0]])
    result = score(lm(points), None, square_camera, IDENTITY, [Sun((0.0, 0.0, 1.0))], include_landmark_ids=True)
    assert result.n_fov[0] == 1  # only z = 2; the point at the optical centre has no bearing
    assert result.lidia_ids[0].tolist() == [2]


def test_score_without_mesh_models_no_occlusion(wall_scene, square_camera):
    points = np.array([[-1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    T = look_at_T_cw([[-5.0, 0.0, 0.0]], [1.0, 0.0, 0.0])
    result = score(lm(points), None, square_camera, T, [Sun((1.0, 0.0, 0.0))])
    assert not result.occlusion_modelled
    assert result.n_geo[0] == result.n_fov[0] == result.n_lidia[0] == 2
    assert score(lm(points), wall_scene, square_camera, T).occlusion_modelled


def test_score_with_no_light_has_empty_lidia_set(cube_scene, cube_faces, square_camera):
    T = look_at_T_cw([[0.0, 0.0, 6.0]], [0.0, 0.0, 0.0])
    result = score(lm(cube_faces["+z"]), cube_scene, square_camera, T, [])
    assert result.n_geo[0] == 25 and result.n_lidia[0] == 0 and result.lidia[0] == 0.0


@pytest.fixture
def box_world():
    """Two boxes on a floor, landmarks sampled on everything, cameras around: a scene with real occlusion."""
    parts = [trimesh.creation.box(extents=(8.0, 8.0, 0.2))]
    parts[0].apply_translation((0.0, 0.0, -0.1))
    for center in ((-1.2, 0.3, 0.75), (1.4, -0.6, 0.5)):
        box = trimesh.creation.box(extents=(1.2, 1.5, 2 * center[2]))
        box.apply_translation(center)
        parts.append(box)
    mesh = trimesh.util.concatenate(parts)
    points, _ = trimesh.sample.sample_surface(mesh, 400, seed=4)
    ids = np.arange(400, dtype=np.int64) * 7 + 1000
    landmarks = LandmarkMap(points=np.asarray(points), ids=ids, sigma=0.01)
    rng = np.random.default_rng(5)
    angles = rng.uniform(0, 2 * np.pi, 6)
    positions = np.stack([5 * np.cos(angles), 5 * np.sin(angles), rng.uniform(0.5, 3.0, 6)], axis=1)
    T = look_at_T_cw(positions, [0.0, 0.0, 0.5]) @ pose_matrix(np.eye(3), [0.0, 0.0, 0.0])
    camera = Camera(fx=300.0, fy=300.0, cx=160.0, cy=120.0, width=320, height=240)
    return landmarks, Scene.from_trimesh(mesh), camera, T


def test_score_matches_per_landmark_brute_force(box_world):
    landmarks, scene, camera, T = box_world
    sun = Sun((0.4, -0.3, -1.0))
    from lidia_core import illumination_mask

    lit = illumination_mask(landmarks, scene, sun)
    assert 0 < lit.sum() < len(landmarks)
    result = score(landmarks, scene, camera, T, [sun], include_landmark_ids=True, perturbation="world")
    for b, (n_fov, n_geo, n_lidia, fif, lidia, lit_set) in enumerate(brute_force(landmarks, scene, camera, T, lit)):
        assert (result.n_fov[b], result.n_geo[b], result.n_lidia[b]) == (n_fov, n_geo, n_lidia)
        assert result.fif[b] == pytest.approx(fif, rel=1e-10)
        assert result.lidia[b] == pytest.approx(lidia, rel=1e-10)
        assert set(result.lidia_ids[b].tolist()) == {int(landmarks.ids[i]) for i in lit_set}
    assert result.n_rays == result.n_fov.sum()  # one segment per FoV landmark and pose, no more


def test_score_chunking_and_threads_do_not_change_results(box_world):
    landmarks, scene, camera, T = box_world
    T_many = np.concatenate([T] * 20)
    lights = [Sun((0.4, -0.3, -1.0)), Spotlight.from_degrees((0.0, 0.0, 0.3), (0.0, 0.0, 1.0), 25.0, frame="camera")]
    one = score(landmarks, scene, camera, T_many, lights, metric="logdet", include_landmark_ids=True)
    many = score(landmarks, scene, camera, T_many, lights, metric="logdet", include_landmark_ids=True, chunk_pairs=900)
    for name in ("lidia", "fif"):
        np.testing.assert_allclose(getattr(many, name), getattr(one, name), rtol=1e-10)
    for name in ("n_fov", "n_geo", "n_lidia"):
        np.testing.assert_array_equal(getattr(many, name), getattr(one, name))
    assert all(np.array_equal(a, b) for a, b in zip(one.lidia_ids, many.lidia_ids))


@pytest.mark.parametrize("metric", ["trace", "logdet", "min_eig"])
def test_score_split_within_a_pose_sums_to_the_whole(metric):
    # chunk_pairs below the map's size cuts each pose's landmarks into blocks whose sums must add up exactly.
    from lidia_core.demo import demo_map, demo_ring

    stored = demo_map()
    T = demo_ring(5)
    lights = [Sun((-0.6, -0.3, -0.7)), Spotlight.from_degrees((0, 0, 0), (0, 0, 1), 20.0, frame="camera", intensity=9)]
    args = (stored.landmarks, stored.scene, stored.camera, T, lights)
    whole = score(*args, metric=metric, include_landmark_ids=True, normals=stored.normals)
    split = score(*args, metric=metric, include_landmark_ids=True, normals=stored.normals, chunk_pairs=700)
    for name in ("lidia", "fif", "graded"):
        np.testing.assert_allclose(getattr(split, name), getattr(whole, name), rtol=1e-9)
    for name in ("n_fov", "n_geo", "n_lidia"):
        np.testing.assert_array_equal(getattr(split, name), getattr(whole, name))
    assert all(np.array_equal(a, b) for a, b in zip(whole.lidia_ids, split.lidia_ids))
    assert split.n_rays == whole.n_rays and np.all(whole.n_lidia > 0)


def test_score_several_lights_light_the_union_of_their_sets(box_world):
    landmarks, scene, camera, T = box_world
    a = Spotlight.from_degrees((-3.0, 0.0, 4.0), (1.0, 0.0, -1.0), 20.0)
    b = Sun((-0.5, 0.8, -1.0))
    ids = {}
    for name, lights in (("a", [a]), ("b", [b]), ("ab", [a, b])):
        r = score(landmarks, scene, camera, T, lights, include_landmark_ids=True)
        ids[name] = [set(x.tolist()) for x in r.lidia_ids]
    assert all(ab == sa | sb for ab, sa, sb in zip(ids["ab"], ids["a"], ids["b"]))
    assert any(sa - sb for sa, sb in zip(ids["a"], ids["b"]))


def _world_equivalent(light, T_cw: np.ndarray):
    """The world-fixed light that a camera-mounted light is at one pose."""
    T_wc = invert_pose(T_cw)
    direction = T_wc[:3, :3] @ light.direction
    if isinstance(light, Sun):
        return Sun(direction)
    return Spotlight(T_wc[:3, :3] @ light.position + T_wc[:3, 3], direction, light.half_angle)


@pytest.mark.parametrize(
    "light",
    [
        Spotlight.from_degrees((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 12.0, frame="camera"),  # a headlamp
        Spotlight.from_degrees((0.4, -0.2, 0.1), (0.1, 0.2, 1.0), 20.0, frame="camera"),  # offset and tilted
        Sun((0.3, 0.2, 1.0), frame="camera"),
    ],
    ids=["headlamp", "offset-spot", "mounted-sun"],
)
def test_camera_mounted_light_moves_with_the_camera(box_world, light):
    landmarks, scene, camera, T = box_world
    mounted = score(landmarks, scene, camera, T, [light], include_landmark_ids=True)
    sets = []
    for b in range(T.shape[0]):
        fixed = score(
            landmarks, scene, camera, T[b : b + 1], [_world_equivalent(light, T[b])], include_landmark_ids=True
        )
        assert mounted.n_lidia[b] == fixed.n_lidia[0]
        assert mounted.lidia[b] == pytest.approx(fixed.lidia[0], rel=1e-12)
        assert set(mounted.lidia_ids[b].tolist()) == set(fixed.lidia_ids[0].tolist())
        sets.append(frozenset(mounted.lidia_ids[b].tolist()))
    assert len(set(sets)) > 1 and sum(map(len, sets)) > 0  # the lit set changes as the camera moves


def test_headlamp_lights_what_the_optical_axis_points_at(square_camera):
    floor_points = np.array([[x, 0.0, 0.0] for x in np.linspace(-3, 3, 13)])
    lamp = Spotlight.from_degrees((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 5.0, frame="camera")
    T = look_poses_T_cw([0.0, 0.0, 4.0], [[0.0, 0.0, -1.0], [0.5, 0.0, -1.0]])
    result = score(lm(floor_points), None, square_camera, T, [lamp], include_landmark_ids=True)
    assert result.lidia_ids[0].tolist() == [6]  # x = 0, straight below
    assert result.lidia_ids[1].tolist() == [10]  # x = 2 = 4 · 0.5


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    n_boxes=st.integers(1, 4),
    sun=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(lambda v: np.linalg.norm(v) > 0.1),
    spot_deg=st.floats(1.0, 180.0),
    mounted=st.booleans(),
)
def test_lidia_set_is_a_subset_of_the_geometric_set(seed, n_boxes, sun, spot_deg, mounted):
    rng = np.random.default_rng(seed)
    boxes = []
    for _ in range(n_boxes):
        box = trimesh.creation.box(extents=rng.uniform(0.2, 2.0, 3))
        box.apply_translation(rng.uniform(-2, 2, 3))
        boxes.append(box)
    mesh = trimesh.util.concatenate(boxes)
    points, _ = trimesh.sample.sample_surface(mesh, 150, seed=int(seed % 1000))
    landmarks = lm(points)
    scene = Scene.from_trimesh(mesh)
    camera = Camera(fx=200.0, fy=200.0, cx=100.0, cy=80.0, width=200, height=160)
    T = look_at_T_cw(rng.normal(size=(5, 3)) * 3 + np.array([0, 0, 6]), rng.uniform(-1, 1, 3))
    lights = [Sun(sun), Spotlight.from_degrees(rng.uniform(-4, 4, 3), rng.normal(size=3) + 1e-3, spot_deg,
                                              frame="camera" if mounted else "world")]  # fmt: skip
    result = score(landmarks, scene, camera, T, lights, include_landmark_ids=True)
    everything = score(landmarks, scene, camera, T, lights, include_landmark_ids=True,
                       light_masks=lambda light: np.ones(len(landmarks), dtype=bool))  # fmt: skip
    assert np.all(result.n_lidia <= result.n_geo) and np.all(result.n_geo <= result.n_fov)
    assert np.all(result.lidia <= result.fif * (1 + 1e-12))
    np.testing.assert_array_equal(everything.n_lidia, result.n_geo)  # all lit: P_LIDIA = P_geo
    for lit_ids, geo_ids in zip(result.lidia_ids, everything.lidia_ids):
        assert set(lit_ids.tolist()) <= set(geo_ids.tolist())


def test_score_empty_batch_gives_empty_results(cube_faces, square_camera):
    result = score(lm(cube_faces["+z"]), None, square_camera, np.zeros((0, 4, 4)), [], include_landmark_ids=True)
    assert len(result) == 0 and result.fif.shape == (0,) and result.n_geo.dtype == np.int64
    assert result.lidia_ids == []


def test_score_metrics_of_a_single_landmark_are_rank_deficient(square_camera):
    result = score(lm([[0.0, 0.0, 3.0]]), None, square_camera, IDENTITY, [Sun((0, 0, 1))], metric="logdet")
    assert result.fif[0] == -np.inf and result.lidia[0] == -np.inf
    result = score(lm([[0.0, 0.0, 3.0]]), None, square_camera, IDENTITY, [Sun((0, 0, 1))], metric="min_eig")
    assert result.fif[0] == 0.0


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"T_cw": np.full((1, 4, 4), np.nan)}, "poses"),
        ({"T_cw": np.eye(4)[:3]}, "poses"),
        ({"T_cw": np.diag([2.0, 1.0, 1.0, 1.0])[None]}, "poses[0]"),
        ({"T_cw": np.diag([1.0, 1.0, -1.0, 1.0])[None]}, "poses[0]"),
        ({"metric": "det"}, "metric"),
        ({"perturbation": "left"}, "perturbation"),
        ({"lights": ["sun"]}, "lights[0]"),
    ],
)
def test_score_bad_input_raises_invalid_input(kwargs, field, cube_faces, square_camera):
    args = {"T_cw": IDENTITY, "lights": []}
    args.update(kwargs)
    T_cw, lights = args.pop("T_cw"), args.pop("lights")
    with pytest.raises(InvalidInput) as err:
        score(lm(cube_faces["+z"]), None, square_camera, T_cw, lights, **args)
    assert err.value.field == field


@pytest.mark.parametrize(
    ("make", "field"),
    [
        (lambda: LandmarkMap(np.zeros((0, 3))), "landmarks.points"),
        (lambda: LandmarkMap(np.zeros((4, 2))), "landmarks.points"),
        (lambda: LandmarkMap(np.array([[0.0, 0.0, np.inf]])), "landmarks.points"),
        (lambda: LandmarkMap(np.zeros((2, 3)), ids=[1, 1]), "landmarks.ids"),
        (lambda: LandmarkMap(np.zeros((2, 3)), ids=[1]), "landmarks.ids"),
        (lambda: LandmarkMap(np.zeros((1, 3)), sigma=0.0), "landmarks.sigma"),
        (lambda: LandmarkMap(np.zeros((1, 3)), sigma=float("nan")), "landmarks.sigma"),
    ],
)
def test_bad_map_raises_invalid_input_naming_the_field(make, field):
    with pytest.raises(InvalidInput) as err:
        make()
    assert err.value.field == field


def test_score_landmark_at_the_optical_centre_is_dropped_with_a_mesh(wall_scene, square_camera):
    T = look_at_T_cw([[-5.0, 0.0, 0.0]], [1.0, 0.0, 0.0])
    points = np.array([[-5.0, 0.0, 0.0], [-1.0, 0.2, 0.0], [-1.0, -0.2, 0.1]])
    result = score(lm(points), wall_scene, square_camera, T, [Sun((1.0, 0.0, 0.0))], include_landmark_ids=True,
                   perturbation="world")
    assert (result.n_fov[0], result.n_geo[0], result.n_lidia[0]) == (2, 2, 2)
    assert result.lidia_ids[0].tolist() == [1, 2]
    assert np.isfinite(result.fif[0])


def test_one_map_scored_against_two_meshes_keeps_each_meshs_answer(square_camera):
    # The map caches its points in each mesh's normalised frame, keyed by the mesh: alternating meshes must give
    # each mesh's own answer, as a fresh map would.
    points = np.array([[-1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [2.0, 0.5, 0.5], [6.0, 0.2, -0.3]])
    near = Scene.from_trimesh(trimesh.creation.box(extents=(0.1, 4.0, 4.0)))  # a wall at x = 0
    far = trimesh.creation.box(extents=(0.1, 4.0, 4.0))
    far.apply_translation((4.0, 0.0, 0.0))
    far = Scene.from_trimesh(far)  # a wall at x = 4
    T = look_at_T_cw([[-5.0, 0.0, 0.0]], [1.0, 0.0, 0.0])
    shared = lm(points)
    expected = {"near": 1, "far": 3}  # the near wall hides three landmarks, the far one only the one behind it
    for name, scene in (("near", near), ("far", far), ("near", near), ("far", far)):
        r = score(shared, scene, square_camera, T)
        fresh = score(lm(points), scene, square_camera, T)
        assert r.n_geo[0] == fresh.n_geo[0] == expected[name]
        assert r.fif[0] == fresh.fif[0]
    assert shared.bounds.tolist() == [points.min(axis=0).tolist(), points.max(axis=0).tolist()]
    np.testing.assert_allclose(shared.sq_norms, (points**2).sum(axis=1), rtol=1e-15)


@pytest.mark.parametrize("metric", ["trace", "logdet"])
def test_score_does_not_depend_on_the_maps_order(box_world, metric):
    # score() works in the map's spatial order; a shuffled map must give the same sets, the same qualities up
    # to the order of floating-point sums, and each pose's ids in the order of its own map.
    from lidia_core import illumination_mask

    landmarks, scene, camera, T = box_world
    lights = [Sun((0.4, -0.3, -1.0)), Spotlight.from_degrees((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 25.0, frame="camera")]
    shuffle = np.random.default_rng(11).permutation(len(landmarks))
    shuffled = LandmarkMap(points=landmarks.points[shuffle], ids=landmarks.ids[shuffle], sigma=landmarks.sigma)
    assert not np.array_equal(landmarks.spatial_order, np.arange(len(landmarks)))
    np.testing.assert_array_equal(illumination_mask(shuffled, scene, lights[0]),
                                  illumination_mask(landmarks, scene, lights[0])[shuffle])  # fmt: skip
    a = score(landmarks, scene, camera, T, lights, metric=metric, include_landmark_ids=True)
    b = score(shuffled, scene, camera, T, lights, metric=metric, include_landmark_ids=True, chunk_pairs=300)
    for name in ("n_fov", "n_geo", "n_lidia"):
        np.testing.assert_array_equal(getattr(b, name), getattr(a, name))
    for name in ("lidia", "fif"):
        np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=1e-10)
    assert a.n_rays == b.n_rays
    for ids_a, ids_b in zip(a.lidia_ids, b.lidia_ids):
        assert ids_a.size > 0 and set(ids_a.tolist()) == set(ids_b.tolist())
        for ids, m in ((ids_a, landmarks), (ids_b, shuffled)):
            position = {int(i): k for k, i in enumerate(m.ids)}
            assert np.all(np.diff([position[int(i)] for i in ids]) > 0)  # map order


@pytest.mark.parametrize("offset_lamp", [False, True], ids=["compiled path", "numpy path"])
def test_graded_score_does_not_depend_on_the_maps_order(offset_lamp):
    # The normals (and the graded tables built from them) must follow the landmarks into spatial order; a lamp
    # beside the lens takes the NumPy path.
    from lidia_core.demo import demo_map, demo_ring

    stored = demo_map()
    landmarks, T = stored.landmarks, demo_ring(4)
    lamp_at = (0.3, 0.0, 0.0) if offset_lamp else (0.0, 0.0, 0.0)
    lights = [Sun((-0.6, -0.3, -0.7)), Spotlight.from_degrees(lamp_at, (0, 0, 1), 20.0, frame="camera", intensity=9)]
    shuffle = np.random.default_rng(12).permutation(len(landmarks))
    shuffled = LandmarkMap(points=landmarks.points[shuffle], ids=landmarks.ids[shuffle], sigma=landmarks.sigma)
    a = score(landmarks, stored.scene, stored.camera, T, lights, normals=stored.normals)
    b = score(shuffled, stored.scene, stored.camera, T, lights, normals=stored.normals[shuffle])
    np.testing.assert_array_equal(b.n_lidia, a.n_lidia)
    np.testing.assert_allclose(b.graded, a.graded, rtol=1e-10)
    assert np.all(a.graded > 0) and np.any(a.graded < a.fif)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"normals": np.zeros((25, 3))}, "normals"),  # zero length: no side to face a light
        ({"normals": np.full((25, 3), np.nan)}, "normals"),
        ({"normals": np.ones((24, 3))}, "normals"),
        ({"graded": "default"}, "graded"),  # the graded model without normals
        ({"light_masks": lambda light: None}, "light_masks"),
        ({"light_masks": lambda light: np.ones(25, np.uint8)}, "light_masks"),
        ({"light_masks": lambda light: np.ones(24, bool)}, "light_masks"),
        ({"chunk_pairs": 0}, "chunk_pairs"),
        ({"chunk_pairs": 2.5}, "chunk_pairs"),
    ],
)
def test_score_with_a_mesh_bad_input_raises_invalid_input(kwargs, field, cube_scene, cube_faces, square_camera):
    from lidia_core.photometry import GradedParams

    if kwargs.get("graded") == "default":
        kwargs = {"graded": GradedParams()}
    T = look_at_T_cw([[0.0, 0.0, 4.0]], [0.0, 0.0, 0.0])
    with pytest.raises(InvalidInput) as err:
        score(lm(cube_faces["+z"]), cube_scene, square_camera, T, [Sun((0.0, 0.0, -1.0))], **kwargs)
    assert err.value.field == field


def test_score_of_a_map_with_a_subnormal_extent_warns_nothing(square_camera):
    # The spatial order's grid over a map 1e-310 m across must neither overflow nor warn (warnings are errors
    # in this suite).
    points = np.array([[0.0, 0.0, 3.0], [1e-310, 0.0, 3.0], [0.0, 2e-310, 3.0]])
    result = score(lm(points), None, square_camera, IDENTITY, [Sun((0.0, 0.0, 1.0))])
    assert result.n_fov[0] == 3


@pytest.mark.parametrize(
    "ids", [np.array([2**64 - 1, 5], dtype=np.uint64), np.array([1e19, 0.0]), np.array([1e30, 2e30])]
)
def test_ids_that_do_not_fit_int64_raise_invalid_input(ids):
    with pytest.raises(InvalidInput) as err:
        LandmarkMap(np.zeros((2, 3)), ids=ids)
    assert err.value.field == "landmarks.ids" and "64-bit" in str(err.value)


def test_ids_come_back_the_same_whatever_the_block_they_are_ordered_in(box_world, monkeypatch):
    from lidia_core import quality

    landmarks, scene, camera, T = box_world
    shuffle = np.random.default_rng(13).permutation(len(landmarks))
    shuffled = LandmarkMap(points=landmarks.points[shuffle], ids=landmarks.ids[shuffle], sigma=landmarks.sigma)
    lights = [Sun((0.4, -0.3, -1.0))]
    whole = score(shuffled, scene, camera, T, lights, include_landmark_ids=True)
    monkeypatch.setattr(quality, "_ID_BLOCK", 1)  # one pose per block
    per_pose = score(shuffled, scene, camera, T, lights, include_landmark_ids=True, chunk_pairs=150)
    position = {int(i): k for k, i in enumerate(shuffled.ids)}
    for a, b in zip(whole.lidia_ids, per_pose.lidia_ids):
        np.testing.assert_array_equal(a, b)
        assert a.size > 0 and np.all(np.diff([position[int(i)] for i in a]) > 0)


def test_prepare_map_leaves_score_nothing_to_derive(box_world, monkeypatch):
    from lidia_core import landmarks as landmarks_module
    from lidia_core.warmup import prepare_map

    landmarks, scene, camera, T = box_world
    fresh = LandmarkMap(landmarks.points.copy(), landmarks.ids.copy(), landmarks.sigma)
    fresh_scene = Scene(scene.vertices, scene.faces)
    prepare_map(fresh, fresh_scene)

    def derived_again(*args, **kwargs):
        raise AssertionError("score() derived again what prepare_map had")

    monkeypatch.setattr(landmarks_module, "morton_codes", derived_again)
    monkeypatch.setattr(Scene, "normalized", derived_again)
    result = score(fresh, fresh_scene, camera, T, [Spotlight.from_degrees((0, 0, 0), (0, 0, 1), 30.0, frame="camera")])
    assert np.all(result.n_geo > 0)


def test_a_cached_light_set_and_read_only_normals_are_derived_once_per_map(monkeypatch):
    # A planner scores one pose at a time: what depends only on the map and its lights (the normals checked and
    # ordered, the lit, irradiance and detectability tables) is computed on the first call and kept with the map.
    from lidia_core import photometry, quality
    from lidia_core.demo import demo_map, demo_ring
    from lidia_core.lights import illumination_mask

    demo = demo_map()
    landmarks = LandmarkMap(demo.landmarks.points.copy(), demo.landmarks.ids.copy())
    sun = Sun((-0.6, 0.5, -0.4))
    mask = illumination_mask(landmarks, demo.scene, sun)
    normals = demo.normals.copy()
    normals.setflags(write=False)
    calls = {"normals": 0, "tables": 0}
    real_unit, real_sides = photometry.unit_normals, quality.world_lit_sides

    def unit(*args):
        calls["normals"] += 1
        return real_unit(*args)

    def sides(*args):
        calls["tables"] += 1
        return real_sides(*args)

    monkeypatch.setattr(photometry, "unit_normals", unit)
    monkeypatch.setattr(quality, "world_lit_sides", sides)
    T = demo_ring(5)
    first = [score(landmarks, demo.scene, demo.camera, T[i], [sun], light_masks=lambda light: mask, normals=normals)
             for i in range(5)]  # fmt: skip
    assert calls == {"normals": 1, "tables": 1}
    whole = score(landmarks, demo.scene, demo.camera, T, [sun], normals=demo.normals.copy())  # writable: no cache
    assert calls == {"normals": 2, "tables": 2}
    for i, r in enumerate(first):
        for key in ("lidia", "fif", "graded"):
            np.testing.assert_allclose(getattr(r, key)[0], getattr(whole, key)[i], rtol=1e-12, err_msg=key)
    # Another mask array for the same light is another key: recomputed, not served stale.
    score(landmarks, demo.scene, demo.camera, T[0], [sun], light_masks=lambda light: ~mask, normals=normals)
    assert calls["tables"] == 3


def test_a_spatially_ordered_mask_provider_scores_as_one_in_map_order():
    # The service caches masks in the order scoring uses (spatial); a caller's provider may give them in map
    # order. Both give the same numbers, and both read back in map order as illumination_mask() casts them.
    from lidia_core.demo import demo_map, demo_ring
    from lidia_core.lightmasks import spatial, world_masks
    from lidia_core.lights import illumination_mask, ordered_illumination_mask

    demo = demo_map()
    suns = [Sun((-0.6, 0.5, -0.4)), Sun((0.3, 0.2, -1.0))]
    in_map = {s.key: illumination_mask(demo.landmarks, demo.scene, s) for s in suns}
    in_space = {s.key: ordered_illumination_mask(demo.landmarks, demo.scene, s) for s in suns}
    assert demo.landmarks.spatially_ordered is not demo.landmarks  # the two orders differ on this map
    assert any(not np.array_equal(in_map[k], in_space[k]) for k in in_map)
    by_map = lambda light: in_map[light.key]  # noqa: E731
    by_space = spatial(lambda light: in_space[light.key])
    for ordered in (False, True):
        for a, b in zip(world_masks(demo.landmarks, demo.scene, suns, by_map, ordered),
                        world_masks(demo.landmarks, demo.scene, suns, by_space, ordered)):  # fmt: skip
            np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(world_masks(demo.landmarks, demo.scene, suns[:1], by_space)[0], in_map[suns[0].key])
    T = demo_ring(6)
    a = score(demo.landmarks, demo.scene, demo.camera, T, suns, light_masks=by_map, normals=demo.normals)
    b = score(demo.landmarks, demo.scene, demo.camera, T, suns, light_masks=by_space, normals=demo.normals)
    for key in ("lidia", "fif", "graded", "n_lidia"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=key)
    assert 0 < a.n_lidia.sum() < a.n_geo.sum()
