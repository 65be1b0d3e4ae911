"""How scoring cuts its work into chunks of (pose, landmark) pairs and runs them on the pool.

Every stage of a chunk is compiled code or Embree, none holds the interpreter: the calling thread and the pool's
other threads take chunks in turn, start to end, and results come back in plan order (they do not depend on
timing). :func:`run_chunks` is the one place work is split over the pool this way (scoring, light-set sweeps, view
selection).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable

from lidia_core.raycast import thread_pool

#: Smallest chunk of the compiled path, which runs whole chunks as tasks on the pool (two per core).
MIN_TASK_PAIRS = 1 << 12


def culled_plan(n_poses: int, n_landmarks: int, workers: int) -> list[tuple[int, int, int, int]]:
    """Chunks of whole poses for the fast mode (each pose's pairs are few): at least two per core, at most 32
    poses each."""
    per = max(1, min(32, -(-n_poses // (2 * workers))))
    return [(a, min(a + per, n_poses), 0, n_landmarks) for a in range(0, n_poses, per)]


def chunk_plan(
    n_poses: int, n_landmarks: int, chunk_pairs: int, min_pairs: int = MIN_TASK_PAIRS, parts: int = 4
) -> list[tuple[int, int, int, int]]:
    """Chunks ``(pose a, pose b, landmark l0, landmark l1)`` of at most ``chunk_pairs`` pairs each.

    Work of ``k · min_pairs`` pairs or more is cut into at least ``min(k, parts)`` chunks, so that the pool has
    something to overlap even for one pose against a large map; chunks span whole poses when
    a pose fits. A pose split over several chunks gives each a contiguous range of the spatially ordered map: a
    region of the object. The ranges may differ in how much of them is in view, but each core then walks only
    its region's part of Embree's tree, and that is faster (measured) than balanced, interleaved ranges.
    """
    total = n_poses * n_landmarks
    if n_poses and total < 2 * min_pairs and total <= chunk_pairs:  # one chunk (the general rule's answer too)
        return [(0, n_poses, 0, n_landmarks)]
    n_chunks = max(1, -(-total // max(1, int(chunk_pairs))), min(parts, total // min_pairs))
    size = max(1, -(-total // n_chunks))  # chunks of equal size, so that the pool's threads finish together
    if size >= n_landmarks:
        per = size // n_landmarks
        return [(a, min(a + per, n_poses), 0, n_landmarks) for a in range(0, n_poses, per)]
    return [(b, b + 1, l0, min(l0 + size, n_landmarks)) for b in range(n_poses) for l0 in range(0, n_landmarks, size)]


def run_chunks(task: Callable, context, T, plan: list, workers: int) -> list:
    """``task(context, T[a:b], l0, l1)`` for every chunk ``(a, b, l0, l1)`` of ``plan``, on the calling thread and
    ``workers − 1`` pool threads, each taking the next chunk not yet taken; results in plan order. The first chunk
    that raises stops the others taking work, and its exception is raised here.

    T : (B, ...) the poses (or any array the chunks slice along its first axis)
    """
    run = task
    if len(plan) == 1 or workers == 1:
        return [run(context, T[a:b], l0, l1) for a, b, l0, l1 in plan]
    results: list = [None] * len(plan)
    taken = itertools.count()  # next() on it is atomic under the GIL
    failed = []  # set by the first chunk that raises: the others stop taking work

    def work() -> None:
        for i in iter(taken.__next__, None):
            if i >= len(plan) or failed:
                return
            a, b, l0, l1 = plan[i]
            try:
                results[i] = run(context, T[a:b], l0, l1)
            except BaseException:
                failed.append(i)
                raise

    helpers = [thread_pool().submit(work) for _ in range(min(workers, len(plan)) - 1)]
    try:
        work()
    finally:
        for helper in helpers:
            if not helper.cancel():  # one that has not started has nothing left to take
                helper.result()
    return results


