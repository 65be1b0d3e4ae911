"""Sweeps of poses × light sets: score_light_sets() against score() set by set, bit for bit; the block plan; the
in-process sweep's rows against score()."""

from __future__ import annotations

import numpy as np
import pytest

from lidia_core import InvalidInput, Spotlight, Sun, score
from lidia_core.lights import illumination_mask
from lidia_core.quality import score_light_sets
from lidia_core.sweep import COLUMNS, MIN_BLOCK_POSES, Block, MaskCache, plan_blocks, sweep, sweep_blocks
from tests.sweep_world import sweep_map, sweep_poses, sweep_suns

FIELDS = ("lidia", "fif", "graded", "n_fov", "n_geo", "n_lidia")


@pytest.fixture(scope="module")
def world():
    return sweep_map(600)


def same_bits(x: np.ndarray, y: np.ndarray) -> bool:
    """Equal dtype, shape and bytes (NaN and −0.0 included)."""
    x, y = np.ascontiguousarray(x), np.ascontiguousarray(y)
    return x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()


def assert_same_bits(a, b):
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        if x is None or y is None:
            assert x is None and y is None, name
            continue
        assert same_bits(x, y), name
    assert a.n_rays == b.n_rays


MIXED_SETS = [
    [Sun((0.4, -0.3, -1.0))],
    [Sun((-0.5, 0.2, -0.6)), Sun((0.1, 0.9, -0.3))],
    [],  # no light: P_LIDIA empty
    [Spotlight.from_degrees((0, 0, 0), (0, 0, 1), 25.0, frame="camera")],  # a headlamp: the compiled path
    [Sun((0.4, -0.3, -1.0)), Spotlight.from_degrees((0.3, 0, 0), (0, 0, 1), 30.0, frame="camera")],  # NumPy path
    [Spotlight.from_degrees((0.0, 0.0, 4.0), (0.0, 0.0, -1.0), 40.0, intensity=30.0)],  # world-fixed spotlight
]


@pytest.mark.parametrize("metric", ["trace", "logdet", "min_eig"])
@pytest.mark.parametrize("with_normals", [True, False])
@pytest.mark.parametrize("perturbation", ["world", "camera"])
def test_light_sets_equal_score_of_each_set_bit_for_bit(world, metric, with_normals, perturbation):
    T = sweep_poses(40)
    options = {"metric": metric, "perturbation": perturbation, "normals": world.normals if with_normals else None}
    shared = score_light_sets(world.landmarks, world.scene, world.camera, T, MIXED_SETS, **options)
    assert len(shared) == len(MIXED_SETS)
    for lights, got in zip(MIXED_SETS, shared):
        assert_same_bits(got, score(world.landmarks, world.scene, world.camera, T, lights, **options))
    assert shared[2].n_lidia.sum() == 0 and shared[0].n_lidia.sum() > 0


def test_light_sets_equal_score_when_a_pose_is_split_over_chunks():
    # Two poses on a larger map: score() cuts each pose's landmarks into several chunks whose sums it adds in
    # chunk order; the shared path must cut and add alike.
    big = sweep_map(20_000, seed=9)
    T = sweep_poses(2, seed=3)
    sets = sweep_suns(3)
    for metric in ("trace", "logdet"):
        shared = score_light_sets(big.landmarks, big.scene, big.camera, T, sets, metric=metric, normals=big.normals,
                                  chunk_pairs=7000)  # fmt: skip
        for lights, got in zip(sets, shared):
            want = score(big.landmarks, big.scene, big.camera, T, lights, metric=metric, normals=big.normals,
                         chunk_pairs=7000)  # fmt: skip
            assert_same_bits(got, want)


def test_light_sets_without_mesh_and_with_cached_masks(world):
    T = sweep_poses(12)
    sets = sweep_suns(4)
    masks = MaskCache(world.landmarks, world.scene)
    shared = score_light_sets(world.landmarks, world.scene, world.camera, T, sets, light_masks=masks)
    assert len(masks) == 4
    for lights, got in zip(sets, shared):
        assert_same_bits(got, score(world.landmarks, world.scene, world.camera, T, lights))
    no_mesh = score_light_sets(world.landmarks, None, world.camera, T, sets)
    for lights, got in zip(sets, no_mesh):
        assert_same_bits(got, score(world.landmarks, None, world.camera, T, lights))


def test_light_sets_empty_inputs(world):
    assert score_light_sets(world.landmarks, world.scene, world.camera, sweep_poses(3), []) == []
    empty = score_light_sets(world.landmarks, world.scene, world.camera, np.zeros((0, 4, 4)), sweep_suns(2))
    assert [len(r) for r in empty] == [0, 0]


@pytest.mark.parametrize(
    ("light_sets", "field"),
    [(Sun((0, 0, -1)), "light_sets"), ([[Sun((0, 0, -1))], ["sun"]], "light_sets[1].lights[0]"), ("sun", "light_sets")],
)
def test_light_sets_bad_input_names_the_field(world, light_sets, field):
    with pytest.raises(InvalidInput) as err:
        score_light_sets(world.landmarks, world.scene, world.camera, sweep_poses(2), light_sets)
    assert err.value.field == field


def test_mask_cache_computes_each_light_once_and_stays_bounded(world):
    sun_a, sun_b = Sun((0.4, -0.3, -1.0)), Sun((-0.5, 0.2, -0.6))
    cache = MaskCache(world.landmarks, world.scene, max_bytes=len(world.landmarks))  # room for one mask
    first = cache(sun_a)
    assert np.array_equal(first, illumination_mask(world.landmarks, world.scene, sun_a))
    assert cache(Sun((0.4, -0.3, -1.0))) is first  # equal light, same key: not cast again
    cache(sun_b)
    assert len(cache) == 1 and cache(sun_a) is not first  # a was dropped for b, then computed again


def test_plan_blocks_cover_every_pair_once_pose_major():
    blocks = plan_blocks(1000, 300, 3000, block_poses=64)
    cells = np.zeros((1000, 300), dtype=int)
    for b in blocks:
        cells[b.pose_start : b.pose_stop, b.set_start : b.set_stop] += 1
    assert np.all(cells == 1)
    starts = [b.pose_start for b in blocks]
    assert starts == sorted(starts)  # all set blocks of a run of poses before the next run
    assert max(b.set_stop - b.set_start for b in blocks) <= 128
    assert plan_blocks(0, 5, 100) == [] and plan_blocks(5, 0, 100) == []
    assert plan_blocks(10, 2, 100) == [Block(0, 10, 0, 2)]  # fewer poses than a block's minimum: one block


def test_plan_blocks_size_for_about_a_second():
    small = plan_blocks(100_000, 100, 3_000)
    large = plan_blocks(100_000, 100, 100_000)
    n_small = small[0].pose_stop - small[0].pose_start
    n_large = large[0].pose_stop - large[0].pose_start
    assert n_small > n_large >= MIN_BLOCK_POSES  # more landmarks, fewer poses per task
    with pytest.raises(InvalidInput):
        plan_blocks(10, 2, 100, block_poses=0)


def test_sweep_rows_are_score_of_each_set_pose_major(world):
    T = sweep_poses(150)
    sets = sweep_suns(5)
    rows = sweep(world.landmarks, world.scene, world.camera, T, sets, normals=world.normals, block_poses=64)
    assert set(rows) == set(COLUMNS)
    np.testing.assert_array_equal(rows["pose"], np.repeat(np.arange(150), 5))
    np.testing.assert_array_equal(rows["light_set"], np.tile(np.arange(5), 150))
    for k, lights in enumerate(sets):
        want = score(world.landmarks, world.scene, world.camera, T, lights, normals=world.normals)
        for name in FIELDS:
            got = rows[name][k::5]
            assert same_bits(got, getattr(want, name)), (k, name)


def test_sweep_blocks_stream_runs_in_order_and_report_progress(world):
    T = sweep_poses(130)
    sets = sweep_suns(3)
    seen = []
    runs = list(sweep_blocks(world.landmarks, world.scene, world.camera, T, sets, block_poses=64,
                             on_block=lambda done, total: seen.append((done, total))))  # fmt: skip
    assert [r["pose"][0] for r in runs] == [0, 64, 128]
    assert seen == [(1, 3), (2, 3), (3, 3)]
    assert runs[0]["graded"] is None  # no normals given


def test_prepared_light_sets_are_reused_across_blocks_with_the_same_bits(world):
    from lidia_core.sweep import PreparedCache, block_rows, plan_blocks

    T = sweep_poses(40)
    sets = sweep_suns(4)
    cache = PreparedCache()
    blocks = plan_blocks(40, 4, len(world.landmarks), block_poses=16)
    args = (world.landmarks, world.scene, world.camera, T, sets)
    with_cache = [block_rows(*args, b, normals=world.normals, prepared=cache) for b in blocks]
    assert len(cache) == 1  # three blocks of poses, one preparation of their light sets
    for b, got in zip(blocks, with_cache):
        want = block_rows(*args, b, normals=world.normals)
        assert all(same_bits(got[c], want[c]) for c in COLUMNS)


def test_light_sets_cast_each_occlusion_ray_once_for_all_sets(world, monkeypatch):
    from lidia_core.raycast import Scene

    T = sweep_poses(30)
    sets = sweep_suns(5)
    masks = MaskCache(world.landmarks, world.scene)
    for lights in sets:
        masks(lights[0])  # the suns' own rays, cast before counting
    cast = []
    real = Scene.run_normalized

    def counting(self, origins, *args, **kwargs):
        cast.append(len(origins))
        return real(self, origins, *args, **kwargs)

    monkeypatch.setattr(Scene, "run_normalized", counting)
    shared = score_light_sets(world.landmarks, world.scene, world.camera, T, sets, light_masks=masks)
    assert sum(cast) == shared[0].n_rays == int(shared[0].n_fov.sum()) > 0  # one ray per FoV pair, not one per set
    cast.clear()
    score(world.landmarks, world.scene, world.camera, T, sets[0], light_masks=masks)
    assert sum(cast) == shared[0].n_rays  # what score() casts for one set alone
