"""The landmark map's spatial order: a Z-order curve, checked against a bit-by-bit transcription."""

from __future__ import annotations

import numpy as np
import pytest

from lidia_core import LandmarkMap
from lidia_core.landmarks import MORTON_BITS, morton_codes


def interleaved(cells: np.ndarray) -> int:
    """The Morton code of one (3,) integer cell, bit by bit: bit k of axis a goes to bit 3k + a."""
    code = 0
    for k in range(MORTON_BITS):
        for axis in range(3):
            code |= ((int(cells[axis]) >> k) & 1) << (3 * k + axis)
    return code


def test_morton_codes_interleave_the_cell_bits():
    rng = np.random.default_rng(0)
    top = (1 << MORTON_BITS) - 1
    cells = rng.integers(0, top + 1, size=(200, 3))
    cells[:2] = [[0, 0, 0], [top, top, top]]  # the bounding cube's corners pin the grid: cell = point
    codes = morton_codes(cells.astype(np.float64))
    assert codes.dtype == np.uint64
    assert [int(c) for c in codes] == [interleaved(c) for c in cells]


def test_morton_codes_of_one_repeated_point_are_zero():
    assert not np.any(morton_codes(np.tile([1.5, -2.0, 3.0], (4, 1))))


def test_spatial_order_is_a_permutation_that_keeps_neighbours_together():
    rng = np.random.default_rng(1)
    points = rng.uniform(-10.0, 10.0, size=(5000, 3))
    landmarks = LandmarkMap(points=points, ids=rng.permutation(5000) + 7)
    order = landmarks.spatial_order
    np.testing.assert_array_equal(np.sort(order), np.arange(5000))
    step = lambda p: np.linalg.norm(np.diff(p, axis=0), axis=1).mean()  # noqa: E731
    # Uniform random points are on average ~10 m apart in map order; a Z-curve steps a fraction of that.
    assert step(points[order]) < 0.2 * step(points)
    ordered = landmarks.spatially_ordered
    np.testing.assert_array_equal(ordered.points, points[order])
    np.testing.assert_array_equal(ordered.ids, landmarks.ids[order])
    assert ordered.sigma == landmarks.sigma
    assert ordered.spatially_ordered is ordered


def test_a_map_already_in_spatial_order_is_its_own_ordered_map():
    landmarks = LandmarkMap(points=np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 1.0]]))
    assert landmarks.spatially_ordered is landmarks


@pytest.mark.parametrize("n", [1, 2])
def test_tiny_maps_have_a_spatial_order(n):
    landmarks = LandmarkMap(points=np.arange(3.0 * n).reshape(n, 3))
    np.testing.assert_array_equal(np.sort(landmarks.spatial_order), np.arange(n))


def test_nbytes_counts_what_scoring_keeps_with_the_map():
    from lidia_core import Camera, Scene, Sun, look_at_T_cw, score
    from lidia_core.lights import normalized_points

    rng = np.random.default_rng(2)
    landmarks = LandmarkMap(points=rng.uniform(-1.0, 1.0, size=(3000, 3)))
    scene = Scene(np.array([[-5.0, -5, -2], [5, -5, -2], [0, 5, -2]]), np.array([[0, 1, 2]]))
    camera = Camera(200.0, 200.0, 100.0, 100.0, 200, 200)
    score(landmarks, scene, camera, look_at_T_cw([[0.0, 0.0, 6.0]], [0.0, 0.0, 0.0]), [Sun((0.0, 0.0, -1.0))])
    ordered = landmarks.spatially_ordered
    held = [landmarks.points, landmarks.ids, landmarks.spatial_order, ordered.points, ordered.ids, ordered.sq_norms,
            normalized_points(ordered, scene)]  # fmt: skip
    assert ordered is not landmarks and ordered.derived  # the ordered copy carries the float32 points
    assert landmarks.nbytes == pytest.approx(sum(a.nbytes for a in held), rel=0.05)


@pytest.mark.parametrize("n", [1, 3000])  # one landmark is in spatial order already; 3,000 random ones are not
@pytest.mark.parametrize("how", ["pickle", "deepcopy", "copy"])
def test_a_copied_map_scores_as_the_original(n, how):
    import copy
    import pickle

    from lidia_core import Camera, Sun, look_at_T_cw, score

    rng = np.random.default_rng(4)
    landmarks = LandmarkMap(points=rng.uniform(-1.0, 1.0, size=(n, 3)))
    camera = Camera(200.0, 200.0, 100.0, 100.0, 200, 200)
    T = look_at_T_cw([[0.0, 0.0, 6.0]], [0.0, 0.0, 0.0])
    before = score(landmarks, None, camera, T, [Sun((0.0, 0.0, -1.0))], metric="logdet")  # fills its caches
    twin = {"pickle": lambda m: pickle.loads(pickle.dumps(m)), "deepcopy": copy.deepcopy, "copy": copy.copy}[how](
        landmarks
    )
    assert twin.derived == {} and twin.checksum == landmarks.checksum
    after = score(twin, None, camera, T, [Sun((0.0, 0.0, -1.0))], metric="logdet")
    np.testing.assert_array_equal(after.fif, before.fif)
    assert len(pickle.dumps(landmarks)) < landmarks.points.nbytes + landmarks.ids.nbytes + 2000  # no caches in it
