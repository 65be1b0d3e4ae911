"""The compiled kernels against the NumPy expressions they transcribe, and score() against the plain NumPy
reference of ``tests/reference.py``, case by case."""

from __future__ import annotations

import numpy as np
import pytest

from lidia_core import Camera, LandmarkMap, Spotlight, Sun, chunks, quality, score
from lidia_core.demo import demo_map, demo_ring
from lidia_core.fov import fov_mask
from lidia_core.geometry import camera_centers, frozen, look_at_T_cw
from lidia_core.information import pair_fim
from lidia_core.kernels import _curve, _pair_fim, _tanh, first_bad_pose, fov_pairs
from lidia_core.photometry import GradedParams, detect_coefficients, detectability, view_coefficients, view_weight
from tests.reference import reference_score

CAMERA = Camera(500.0, 500.0, 320.0, 240.0, 640, 480)


@pytest.fixture(scope="module")
def demo():
    """The built-in demo map: landmarks, mesh, camera and the landmarks' normals."""
    return demo_map()


def random_poses(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centers = rng.normal(size=(n, 3)) * 9.0
    targets = rng.normal(size=(n, 3)) * 2.0
    return look_at_T_cw(centers, targets)


def run_fov_pairs(points, T, scene=None):
    n = T.shape[0] * points.shape[0]
    pose, lm_idx = np.empty(n, np.int64), np.empty(n, np.int64)
    o, d, tfar = np.empty((n, 3), np.float32), np.empty((n, 3), np.float32), np.empty(n, np.float32)
    n_fov, centers = np.empty(T.shape[0], np.int64), np.empty((T.shape[0], 3))
    intrinsics = np.array([CAMERA.fx, CAMERA.fy, CAMERA.cx, CAMERA.cy, CAMERA.width, CAMERA.height], float)
    frame = np.append(scene.center, scene.diameter) if scene is not None else np.array([0.0, 0, 0, 1])
    p32 = frozen(scene.normalized(points)) if scene is not None else frozen(np.zeros((0, 3), np.float32))
    eps = np.float32(scene.surface_epsilon / scene.diameter) if scene is not None else np.float32(0)
    k = fov_pairs(points, 0, points.shape[0], T, intrinsics, frame, p32, eps, scene is not None, centers, pose,
                  lm_idx, o, d, tfar, n_fov)  # fmt: skip
    np.testing.assert_allclose(centers, camera_centers(T), rtol=0, atol=1e-12)
    return pose[:k], lm_idx[:k], n_fov, (o[:k], d[:k], tfar[:k])


def test_fov_pairs_are_the_nonzero_pairs_of_fov_mask_and_their_rays_the_segments_to_the_cameras(demo):
    T = random_poses(40, seed=3)
    points = demo.landmarks.points
    pose, lm_idx, n_fov, (o, d, tfar) = run_fov_pairs(points, T, demo.scene)
    want_pose, want_lm = np.nonzero(fov_mask(points, T, CAMERA))
    assert want_pose.size > 1000  # the poses see the object
    np.testing.assert_array_equal(pose, want_pose)
    np.testing.assert_array_equal(lm_idx, want_lm)
    np.testing.assert_array_equal(n_fov, np.bincount(want_pose, minlength=T.shape[0]))
    # The rays of the definition: landmark → camera centre, float64, first epsilon skipped (Scene.segment_rays).
    o_ref, d_ref, t_ref = demo.scene.segment_rays(points[want_lm], camera_centers(T)[want_pose])
    np.testing.assert_allclose(o, o_ref, rtol=0, atol=3e-7)
    np.testing.assert_allclose(d, d_ref, rtol=0, atol=3e-7)
    np.testing.assert_allclose(tfar, t_ref, rtol=0, atol=3e-7)


def test_fov_pairs_drops_a_landmark_at_the_optical_centre_and_points_behind():
    T = look_at_T_cw([[0.0, 0.0, -5.0]], [0.0, 0.0, 0.0])
    points = np.array([[0.0, 0.0, -5.0], [0.0, 0.0, 0.0], [0.0, 0.0, -9.0], [0.1, 0.1, 1.0]])
    pose, lm_idx, n_fov, _ = run_fov_pairs(points, T)
    assert lm_idx.tolist() == [1, 3] and pose.tolist() == [0, 0] and n_fov.tolist() == [2]


def test_tanh_and_the_curves_match_numpy():
    x = np.concatenate([np.linspace(-30, 30, 20001), np.linspace(-1e-9, 1e-9, 101), [0.0, 700.0, -700.0]])
    got = np.array([_tanh(v) for v in x])
    np.testing.assert_allclose(got, np.tanh(x), rtol=0, atol=3e-16)
    params = GradedParams()
    energy = np.linspace(0.0, 3.0, 301)
    cos_view = np.linspace(0.0, 1.0, 101)
    np.testing.assert_allclose([_curve(e, detect_coefficients(params)) for e in energy],
                               detectability(energy, params), rtol=0, atol=1e-15)  # fmt: skip
    np.testing.assert_allclose([_curve(c, view_coefficients(params)) for c in cos_view],
                               view_weight(cos_view, params), rtol=0, atol=1e-15)  # fmt: skip


@pytest.mark.parametrize("perturbation", ["world", "camera"])
def test_pair_fim_kernel_is_pair_fim(perturbation):
    rng = np.random.default_rng(7)
    points, centers = rng.normal(size=(50, 3)) * 3.0, rng.normal(size=(50, 3)) * 8.0
    want = pair_fim(points, centers, 0.5, perturbation)
    F = np.empty((6, 6))
    for X, C, W in zip(points, centers, want):
        v = X - C
        p = X if perturbation == "world" else v
        _pair_fim(F, *p, *v, float(v @ v), 1.0 / 0.5**2)
        np.testing.assert_allclose(F, W, rtol=1e-12, atol=1e-12 * np.abs(W).max())


def test_first_bad_pose_finds_the_defects_validate_poses_reports():
    T = random_poses(5, seed=1)
    assert first_bad_pose(T, 1e-6) == (-1, 0)
    bad_row = T.copy()
    bad_row[3, 3, 2] = 1e-6
    assert first_bad_pose(bad_row, 1e-6) == (3, 1)
    scaled = T.copy()
    scaled[2, :3, :3] *= 1.0 + 2e-6
    assert first_bad_pose(scaled, 1e-6) == (2, 2)
    mirrored = T.copy()
    mirrored[4, :3, 0] *= -1.0  # orthonormal, determinant −1
    assert first_bad_pose(mirrored, 1e-6) == (4, 2)
    not_finite = mirrored.copy()
    not_finite[1, 0, 3] = np.nan  # looked for before any other defect
    assert first_bad_pose(not_finite, 1e-6) == (1, 3)


HEADLAMP = Spotlight.from_degrees((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 25.0, frame="camera", intensity=40.0)
SUN = Sun((-1.0, 0.2, -0.3))
OFF_CENTRE = Spotlight.from_degrees((0.4, -0.2, 0.1), (0.1, 0.0, 1.0), 35.0, frame="camera", intensity=30.0)
MOUNTED_SUN = Sun((0.3, -0.5, 1.0), frame="camera", intensity=0.8)
CASES = {
    "no light": dict(lights=[]),
    "sun": dict(lights=[SUN]),
    "headlamp": dict(lights=[HEADLAMP]),
    "sun + two headlamps": dict(
        lights=[SUN, HEADLAMP, Spotlight.from_degrees((0, 0, 0), (0.3, 0, 1), 10.0, frame="camera")]
    ),
    "graded, sun": dict(lights=[SUN], graded=True),
    "graded, sun + headlamp": dict(lights=[SUN, HEADLAMP], graded=True),
    "graded, headlamp, tuned curves": dict(lights=[HEADLAMP], graded=GradedParams(0.1, 0.05, 0.4, 0.1)),
    "camera perturbation, σ = 0.01": dict(lights=[SUN], perturbation="camera", sigma=0.01),
    "no mesh": dict(lights=[SUN], scene=None),
    "split within a pose": dict(lights=[SUN, HEADLAMP], graded=True, chunk_pairs=257),
    "logdet, graded, sun + headlamp": dict(lights=[SUN, HEADLAMP], graded=True, metric="logdet"),
    "min_eig, camera perturbation": dict(lights=[SUN], metric="min_eig", perturbation="camera"),
    "logdet, split within a pose": dict(lights=[HEADLAMP], metric="logdet", chunk_pairs=300),
    "mounted spotlight off the optical centre": dict(lights=[SUN, OFF_CENTRE]),
    "mounted sun": dict(lights=[MOUNTED_SUN]),
    "graded, lamp, mounted sun, spotlight": dict(lights=[OFF_CENTRE, HEADLAMP, SUN, MOUNTED_SUN], graded=True),
    "graded, paper rule, mounted lights": dict(lights=[OFF_CENTRE, MOUNTED_SUN], graded=True, lighting="paper"),
    "mounted lights, no mesh": dict(lights=[OFF_CENTRE, MOUNTED_SUN], scene=None),
    "logdet, world perturbation, graded, spotlight": dict(lights=[OFF_CENTRE], graded=True, metric="logdet",
                                                           perturbation="world", chunk_pairs=500),
}


@pytest.mark.parametrize("case", CASES, ids=list(CASES))
def test_score_equals_the_numpy_reference(demo, case):
    spec = dict(CASES[case])
    landmarks = demo.landmarks
    if "sigma" in spec:
        landmarks = LandmarkMap(landmarks.points, landmarks.ids, sigma=spec.pop("sigma"))
    scene = spec.pop("scene", demo.scene)
    graded = spec.pop("graded", None)
    chunk_pairs = spec.pop("chunk_pairs", quality.CHUNK_PAIRS)
    kwargs = dict(spec)
    if graded is not None:
        kwargs["normals"] = demo.normals
        kwargs["graded"] = graded if isinstance(graded, GradedParams) else None
    T = np.concatenate([demo_ring(12), random_poses(12, seed=5)])
    got = score(landmarks, scene, demo.camera, T, include_landmark_ids=True, chunk_pairs=chunk_pairs, **kwargs)
    want = reference_score(landmarks, scene, demo.camera, T, **kwargs)
    assert got.n_geo.sum() > 0 and (graded is None or got.graded.max() > 0)
    if spec.get("lights") and scene is not None:
        assert 0 < got.n_lidia.sum() < got.n_geo.sum()  # some landmarks lit, not all (shadows need a mesh)
    for key in ("n_fov", "n_geo", "n_lidia"):
        np.testing.assert_array_equal(getattr(got, key), want[key], err_msg=key)
    tolerance = 1e-12 if spec.get("metric", "trace") == "trace" else 1e-9  # eigenvalues of sums in two orders
    for key in ("fif", "lidia") + (("graded",) if graded is not None else ()):
        np.testing.assert_allclose(getattr(got, key), want[key], rtol=tolerance, atol=0, err_msg=key)
    for a, b in zip(got.lidia_ids, want["lidia_ids"]):
        np.testing.assert_array_equal(a, b)
    assert got.n_rays == want["n_rays"] and got.lighting == want["lighting"]


def test_mounted_lights_add_to_what_the_world_lights_give(demo):
    # An independent check of the mounted-light pass: with a spotlight added, P_LIDIA only grows, and it grows by
    # landmarks inside the spotlight's cone whose segment to the spotlight is free.
    T = demo_ring(8)
    base = score(demo.landmarks, demo.scene, demo.camera, T, [SUN], include_landmark_ids=True)
    more = score(demo.landmarks, demo.scene, demo.camera, T, [SUN, OFF_CENTRE], include_landmark_ids=True)
    from lidia_core.lights import mounted_light_in_world, spot_cone

    axes, positions = mounted_light_in_world(OFF_CENTRE, T)
    index = {int(i): k for k, i in enumerate(demo.landmarks.ids)}
    grew = 0
    for b in range(T.shape[0]):
        before, after = set(base.lidia_ids[b].tolist()), set(more.lidia_ids[b].tolist())
        assert before <= after
        added = np.array([index[i] for i in sorted(after - before)], dtype=np.int64)
        grew += added.size
        if added.size:
            X = demo.landmarks.points[added]
            assert spot_cone(X, positions[b], axes[b], OFF_CENTRE.cos_half_angle).all()
            assert not demo.scene.occluded_segments(X, np.broadcast_to(positions[b], X.shape)).any()
    assert grew > 0


def test_kernels_compile_without_a_writable_cache_location(monkeypatch):
    import numba.core.caching as caching

    from lidia_core.kernels import _compiled

    monkeypatch.setattr(caching.CacheImpl, "_locator_classes", [])  # as if no directory were writable

    @_compiled()
    def twice(x):
        return 2.0 * x

    assert twice(1.5) == 3.0


def test_compile_kernels_leaves_one_signature_per_kernel_for_every_kind_of_call(demo):
    from lidia_core import kernels
    from lidia_core.warmup import compile_kernels

    compile_kernels()
    names = ("fov_pairs", "accumulate", "mounted_light_rays", "accumulate_sets", "fov_mask", "culled_pairs",
             "fov_count", "depth_rays")  # fmt: skip
    compiled = {name: set(getattr(kernels, name).signatures) for name in names}
    T = demo_ring(6)
    lamp = Spotlight.from_degrees((0, 0, 0), (0, 0, 1), 30.0, frame="camera")
    for lights in ([SUN, lamp], [SUN, lamp, OFF_CENTRE, MOUNTED_SUN]):
        for kwargs in (dict(), dict(normals=demo.normals), dict(metric="min_eig"), dict(normals=demo.normals,
                       include_landmark_ids=True)):  # fmt: skip
            score(demo.landmarks, demo.scene, demo.camera, T, lights, **kwargs)
    score(demo.landmarks, None, demo.camera, T, [SUN])
    score(demo.landmarks, None, demo.camera, T, [OFF_CENTRE])
    from lidia_core.quality import score_light_sets

    for kwargs in (dict(), dict(normals=demo.normals), dict(metric="logdet")):
        score_light_sets(demo.landmarks, demo.scene, demo.camera, T, [[SUN], [Sun((0.2, 0.4, -1.0))]], **kwargs)
    score_light_sets(demo.landmarks, demo.scene, demo.camera, T, [[SUN], [OFF_CENTRE]], normals=demo.normals)
    fov_mask(demo.landmarks.points, T, demo.camera)
    # The fast visibility mode on a map large enough for it, with more poses than its probe.
    from lidia_core import culling

    grid = np.random.default_rng(1).uniform(-1.0, 1.0, (culling.FAST_MIN_LANDMARKS, 3)) * [3.0, 3.0, 0.0]
    large = LandmarkMap(grid)
    T_fast = look_at_T_cw(np.tile([0.5, 0.2, 5.0], (culling.PROBE_POSES + 3, 1)), [0.0, 0.0, 0.0])
    score(large, demo.scene, demo.camera, T_fast, [SUN], visibility="fast")
    # Nothing new was compiled: the calls a service makes find their kernels ready.
    assert {name: set(getattr(kernels, name).signatures) for name in compiled} == compiled


def test_compile_kernels_takes_the_visibility_modes_and_refuses_others():
    from lidia_core.errors import InvalidInput
    from lidia_core.warmup import compile_kernels

    with pytest.raises(InvalidInput) as err:
        compile_kernels(("exact", "quick"))
    assert err.value.field == "visibility" and "'quick'" in str(err.value)


def test_a_landmark_whose_squared_distance_underflows_is_at_the_centre_as_in_the_reference():
    T = look_at_T_cw([[0.0, 0.0, -5.0]], [0.0, 0.0, 0.0])
    C = camera_centers(T)[0]
    points = np.array([C + [1e-170, 0.0, 0.0], [0.1, 0.1, 1.0]])  # d = 1e-170: d² underflows to 0
    fast = score(LandmarkMap(points), None, CAMERA, T, [])
    slow = reference_score(LandmarkMap(points), None, CAMERA, T, [])
    assert fast.n_fov.tolist() == slow["n_fov"].tolist() == [1]
    assert np.isfinite(fast.fif).all() and fast.fif[0] == pytest.approx(slow["fif"][0], rel=1e-12)


def test_concurrent_calls_sharing_the_pool_give_the_sequential_results(demo):
    # A server scores several requests at once: each call's chunks run on its own thread and the shared pool.
    from concurrent.futures import ThreadPoolExecutor

    lamp = Spotlight.from_degrees((0, 0, 0), (0, 0, 1), 30.0, frame="camera", intensity=30.0)
    jobs = [(random_poses(30, seed=s), [SUN] if s % 2 else [SUN, lamp]) for s in range(8)]

    def run(job):
        T, lights = job
        return score(demo.landmarks, demo.scene, demo.camera, T, lights, normals=demo.normals, chunk_pairs=4096,
                     include_landmark_ids=True)  # fmt: skip

    sequential = [run(job) for job in jobs]
    with ThreadPoolExecutor(max_workers=4) as clients:
        concurrent = list(clients.map(run, jobs))
    for a, b in zip(sequential, concurrent):
        for key in ("lidia", "fif", "graded", "n_fov", "n_geo", "n_lidia"):
            np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=key)
        assert all(np.array_equal(x, y) for x, y in zip(a.lidia_ids, b.lidia_ids))
        assert a.n_geo.sum() > 0


def test_a_180_degree_headlamp_lights_the_landmark_straight_behind_it():
    # θ = π lights every direction; a landmark exactly opposite the axis sits on the rounding edge of
    # along ≥ cos θ · d, and must not depend on how the dot product rounds.
    rng = np.random.default_rng(11)
    centers = rng.normal(size=(400, 3)) * 7.0
    T = look_at_T_cw(centers, rng.normal(size=(400, 3)))
    axis_world = -T[:, 2, :3]  # the lamp points backwards; each pose's landmark lies on its optical axis
    backwards = Spotlight.from_degrees((0, 0, 0), (0, 0, -1), 180.0, frame="camera")
    for b in range(0, 400, 40):
        landmark = LandmarkMap((centers[b] - 3.7 * axis_world[b])[None])
        r = score(landmark, None, CAMERA, T[b : b + 1], [backwards])
        assert (r.n_geo[0], r.n_lidia[0]) == (1, 1)


def test_a_180_degree_world_spotlight_lights_every_unoccluded_landmark():
    from lidia_core.lights import spot_cone

    rng = np.random.default_rng(5)
    position, axis = np.array([0.3, -0.2, 0.1]), np.array([0.0, 0.0, 1.0])
    points = position - rng.uniform(0.1, 9.0, size=(5000, 1)) * axis  # straight behind it
    assert spot_cone(points, position, axis, Spotlight.from_degrees(position, axis, 180.0).cos_half_angle).all()


@pytest.mark.parametrize("metric", ["trace", "logdet", "min_eig"])
def test_the_smallest_sigma_a_map_takes_gives_finite_information_on_both_paths(metric):
    # σ = 1e-170 made σ⁻² overflow: inf for the trace, and NaN sums that eigvalsh refused (LinAlgError) for
    # logdet and min_eig. A map now refuses σ below SIGMA_MIN; at SIGMA_MIN every metric is finite and scales
    # as σ⁻² (logdet: 6 log σ⁻²) against σ = 1.
    from lidia_core import InvalidInput
    from lidia_core.landmarks import SIGMA_MIN

    with pytest.raises(InvalidInput) as err:
        LandmarkMap(np.zeros((1, 3)), sigma=1e-170)
    assert err.value.field == "landmarks.sigma"
    T = look_at_T_cw([[0.0, 0.0, -5.0]], [0.0, 0.0, 0.0])
    points = np.random.default_rng(3).uniform(-1.0, 1.0, size=(40, 3))
    tiny = score(LandmarkMap(points, sigma=SIGMA_MIN), None, CAMERA, T, [], metric=metric)
    unit = score(LandmarkMap(points, sigma=1.0), None, CAMERA, T, [], metric=metric)
    assert np.all(np.isfinite(tiny.fif)) and tiny.n_geo[0] == unit.n_geo[0] > 3
    if metric == "logdet":
        np.testing.assert_allclose(tiny.fif, unit.fif + 6 * np.log(SIGMA_MIN**-2), rtol=1e-12)
    else:
        np.testing.assert_allclose(tiny.fif, unit.fif * SIGMA_MIN**-2, rtol=1e-9)


def test_fov_mask_and_score_agree_on_the_image_border():
    # Landmarks placed on the border of each pose's image: the two must count the same ones in view.
    rng = np.random.default_rng(2)
    T = random_poses(60, seed=9)
    C = camera_centers(T)
    u = np.where(rng.random(60) < 0.5, 0.0, float(CAMERA.width))
    v = rng.uniform(0.0, CAMERA.height, 60)
    rays_c = np.stack([(u - CAMERA.cx) / CAMERA.fx, (v - CAMERA.cy) / CAMERA.fy, np.ones(60)], axis=1)
    points = C + np.einsum("bji,bj->bi", T[:, :3, :3], rays_c * rng.uniform(2.0, 9.0, (60, 1)))
    landmarks = LandmarkMap(points)
    r = score(landmarks, None, CAMERA, T, [])
    np.testing.assert_array_equal(r.n_fov, fov_mask(landmarks.points, T, CAMERA).sum(axis=1))


def test_a_failing_chunk_stops_the_others_taking_work(demo, monkeypatch):
    calls = []
    real = quality._chunk_task

    def first_fails(job, T_cw, l0, l1):
        calls.append(l0)
        if len(calls) == 1:
            raise RuntimeError("chunk failed")
        return real(job, T_cw, l0, l1)

    monkeypatch.setattr(quality, "_chunk_task", first_fails)
    T = random_poses(200, seed=1)
    with pytest.raises(RuntimeError, match="chunk failed"):
        score(demo.landmarks, demo.scene, demo.camera, T, [SUN], chunk_pairs=3000)
    n_chunks = len(chunks.chunk_plan(200, len(demo.landmarks), 3000, chunks.MIN_TASK_PAIRS, 4))
    assert n_chunks > 100 and len(calls) <= 4  # the chunks already taken, not every chunk


def test_read_only_and_fortran_ordered_poses_compile_nothing_new(demo):
    from lidia_core import kernels
    from lidia_core.warmup import compile_kernels

    compile_kernels()
    score(demo.landmarks, demo.scene, demo.camera, demo_ring(3), [SUN])
    before = {name: len(getattr(kernels, name).signatures) for name in ("fov_pairs", "first_bad_pose")}
    T = demo_ring(3)
    read_only = T.copy()
    read_only.setflags(write=False)
    for poses in (read_only, np.asfortranarray(T)):
        score(demo.landmarks, demo.scene, demo.camera, poses, [SUN])
    assert {name: len(getattr(kernels, name).signatures) for name in before} == before


@pytest.mark.parametrize(
    "n_poses, n_landmarks, chunk_pairs, min_pairs, parts",
    [(1, 10_000, 1 << 18, 1 << 12, 4), (1, 7, 3, 1, 4), (3, 1_001, 250, 1, 4), (50, 100, 1_000, 1 << 12, 4),
     (7, 13, 1 << 18, 1 << 12, 4), (1, 1, 1, 1, 4), (2, 5, 1, 1, 8)],
)  # fmt: skip
def test_chunk_plan_covers_every_pair_once_within_the_bound(n_poses, n_landmarks, chunk_pairs, min_pairs, parts):
    seen = np.zeros((n_poses, n_landmarks), dtype=np.int64)
    plan = chunks.chunk_plan(n_poses, n_landmarks, chunk_pairs, min_pairs, parts)
    for a, b, l0, l1 in plan:
        assert (b - a) * (l1 - l0) <= chunk_pairs
        seen[a:b, l0:l1] += 1
    np.testing.assert_array_equal(seen, 1)


@pytest.mark.parametrize("metric", ["trace", "logdet", "min_eig"])
def test_a_landmark_a_hair_from_the_camera_centre_is_dropped_not_infinite(metric):
    # 1e-160 m in front of the camera: d² = 1e-320 is not 0, but σ⁻²/d² overflows; it has no usable bearing.
    points = np.array([[0.0, 0.0, 1e-160], [0.3, 0.2, 2.0], [-0.3, 0.1, 3.0], [0.1, -0.2, 2.5], [0.2, 0.3, 4.0]])
    T = np.eye(4)[None]
    near = score(LandmarkMap(points), None, CAMERA, T, [], metric=metric)
    rest = score(LandmarkMap(points[1:]), None, CAMERA, T, [], metric=metric)
    assert near.n_geo[0] == rest.n_geo[0] == 4 and np.isfinite(near.fif[0])
    np.testing.assert_allclose(near.fif, rest.fif, rtol=1e-12)
