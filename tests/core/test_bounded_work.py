"""Long core operations run in bounded memory and stop when their ``stop`` callable says so."""

from __future__ import annotations

import time
import tracemalloc

import numpy as np
import pytest

import lidia_core.viewpoint as viewpoint
from lidia_core import best_view
from lidia_core.budget import Budget
from lidia_core.demo import demo_scene
from lidia_core.errors import Cancelled, DeadlineExceeded
from lidia_core.fov import fov_mask_relative32
from lidia_core.planning import plan_in_box, plan_on_sphere


@pytest.fixture(scope="module")
def demo():
    return demo_scene()


def _reference_tie_break(result, demo, position):
    """FIF's tie-break as one unchunked product over every tied orientation: the literal rule, for small cases."""
    from lidia_core.geometry import look_poses_T_cw

    q = result.fif.ravel()
    top = q.max()
    ties = np.flatnonzero(q >= top - 1e-9 * abs(top))
    R = result.rolls.size
    T = look_poses_T_cw(np.asarray(position, float), np.repeat(result.directions, R, axis=0),
                        np.tile(result.rolls, result.directions.shape[0]))[ties]  # fmt: skip
    points = demo.landmarks.points
    visible = ~demo.scene.occluded_segments(points, np.broadcast_to(np.asarray(position, float), points.shape))
    offsets = (points[visible] - position).astype(np.float32)
    mask = fov_mask_relative32(offsets, T, demo.camera)
    bearings = offsets / np.linalg.norm(offsets, axis=1, keepdims=True)
    mean = mask.astype(np.float32) @ bearings
    norm = np.linalg.norm(mean, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        centring = np.where(norm > 0, np.einsum("mi,mi->m", T[:, 2, :3], mean) / norm, -np.inf)
    return int(ties[int(np.argmax(centring))])


def test_tie_break_in_small_chunks_picks_the_same_orientation(demo, monkeypatch):
    # Without lights every orientation's LIDIA log-det is -inf (nothing is lit): all tie. From far away many
    # orientations see the whole object, so FIF's traces tie too.
    position = [40.0, 0.0, 4.0]
    lidia = best_view(demo.landmarks, demo.scene, demo.camera, position, n_directions=300, metric="logdet").lidia
    assert np.all(np.isneginf(lidia))
    whole = best_view(demo.landmarks, demo.scene, demo.camera, position, n_directions=300)
    q = whole.fif.ravel()
    assert np.count_nonzero(q >= q.max() - 1e-9 * q.max()) > 10  # many FIF ties
    monkeypatch.setattr(viewpoint, "_ORIENTATION_CHUNK_PAIRS", 5000)  # a few orientations a chunk
    chunked = best_view(demo.landmarks, demo.scene, demo.camera, position, n_directions=300)
    assert chunked.best["fif"].index == whole.best["fif"].index == _reference_tie_break(whole, demo, position)
    assert chunked.best["lidia"].index == whole.best["lidia"].index


def test_all_tied_best_view_stays_within_a_bounded_memory(demo):
    # 20,000 directions × 4 rolls, all tied: the old unchunked tie-break built 16 B × 80,000 × 3000 = 3.8 GB.
    tracemalloc.start()
    try:
        best_view(demo.landmarks, demo.scene, demo.camera, [14.0, 0.0, 4.0], n_directions=20_000, metric="logdet")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 300 << 20, f"peak {peak / 2**20:.0f} MiB"


def test_best_view_stops_between_chunks(demo, monkeypatch):
    monkeypatch.setattr(viewpoint, "_ORIENTATION_CHUNK_PAIRS", 20_000)  # about 70 chunks
    calls, passed = [], []

    def stop():  # like a deadline: once it has passed, it stays passed
        calls.append(1)
        if len(calls) >= 3:
            raise Cancelled("stop now")
        passed.append(1)

    with pytest.raises(Cancelled, match="stop now"):
        best_view(demo.landmarks, demo.scene, demo.camera, [14.0, 0.0, 4.0], n_directions=2000, stop=stop)
    assert len(passed) == 2  # two chunks ran; every later one stopped before its work


@pytest.mark.parametrize("planner", ["sphere", "box"])
def test_planners_stop_at_their_deadline(demo, planner):
    def run(iterations, stop=None):
        if planner == "sphere":
            return plan_on_sphere(demo.landmarks, demo.scene, demo.camera, [], [0, 0, 0], 13.0, [13, 0, 3],
                                  [-13, 0, 3], iterations=iterations, stop=stop)  # fmt: skip
        return plan_in_box(demo.landmarks, demo.scene, demo.camera, [], [-20, -20, 6], [20, 20, 9], [15, 0, 7],
                           [-15, 0, 7], iterations=iterations, stop=stop)  # fmt: skip

    run(2)  # kernels compiled and caches warm: what follows is the planner's own work
    start = time.perf_counter()
    with pytest.raises(DeadlineExceeded, match="0.2 s"):
        run(100_000, Budget(0.2))
    assert time.perf_counter() - start < 2.0  # 100,000 iterations take minutes


def test_budget_asks_gone_and_stops_once_it_is_true():
    state = {"gone": False, "asked": 0}

    def gone():
        state["asked"] += 1
        return state["gone"]

    budget = Budget(None, gone, poll_s=0.0)
    budget()
    state["gone"] = True
    with pytest.raises(Cancelled) as info:
        budget()
    assert not isinstance(info.value, DeadlineExceeded) and state["asked"] == 2


@pytest.mark.parametrize("metric", ["trace", "logdet", "min_eig"])
def test_qualities_reduced_chunk_by_chunk_equal_one_chunk(demo, monkeypatch, metric):
    args = (demo.landmarks, demo.scene, demo.camera, [12.0, -4.0, 3.0])
    whole = best_view(*args, n_directions=300, metric=metric)
    monkeypatch.setattr(viewpoint, "_ORIENTATION_CHUNK_PAIRS", 3000)
    chunked = best_view(*args, n_directions=300, metric=metric)
    np.testing.assert_allclose(chunked.lidia, whole.lidia, rtol=1e-9)
    np.testing.assert_allclose(chunked.fif, whole.fif, rtol=1e-9)
