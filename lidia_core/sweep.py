"""Sweeps: every pose of a batch under every light set of a series (a sun along an orbit or a day), in blocks.

Frames and units: poses are world-to-camera ``T_cw`` (B, 4, 4) float64; world frame, metres, radians.

A sweep of B poses under K light sets has B·K rows in pose-major order: row ``b·K + k`` is pose b under light
set k. The work is cut into :class:`Block` s of poses × light sets (:func:`plan_blocks`), each sized to take
about :data:`TASK_SECONDS` on one machine, and each block is one call of
:func:`lidia_core.quality.score_light_sets`, which casts a pose's occlusion rays once for all the block's light
sets. A block's rows depend only on its poses, its light sets and the map: blocks computed anywhere (this
process, or a worker of a cluster, see ``lidia_cluster``) give the same bits.

:func:`sweep_blocks` runs the blocks here, one after the other (each on every core), and yields the rows of
each run of poses in order; :func:`sweep` collects them. Illumination masks of world-fixed lights are
computed once per light and kept in a bounded :class:`MaskCache`.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from lidia_core.errors import InvalidInput
from lidia_core.geometry import Camera, validate_poses_T_cw
from lidia_core.landmarks import LandmarkMap
from lidia_core.lights import Light, illumination_cache_key, illumination_mask
from lidia_core.photometry import GradedParams
from lidia_core.quality import PreparedLightSets, check_light_sets, prepare_light_sets, score_prepared
from lidia_core.raycast import Scene

#: Wall time one block aims at, seconds (long enough that a cluster's per-task overhead is small beside it).
TASK_SECONDS = 1.0
#: Seconds per (pose, landmark) pair for the field-of-view test and the occlusion ray, and per (pose, landmark,
#: light set) for one set's sums: measured on the demo map with 100 suns (two cores); only block sizes use them.
VISIBILITY_SECONDS_PER_PAIR = 6e-8
SETS_SECONDS_PER_PAIR = 2e-9
#: Fewest poses in a block (unless the sweep has fewer), even where that takes longer than TASK_SECONDS (maps of
#: ~50k landmarks and more): with at least two poses per core of the machine that runs it, each pose's sums stay
#: in one chunk of :func:`~lidia_core.quality.score_light_sets` for maps up to ``CHUNK_PAIRS`` landmarks, so a
#: block's rows do not depend on how the poses are cut into blocks (up to 8 cores here; more with ``block_poses``).
MIN_BLOCK_POSES = 16
#: Most light sets in one block (their jobs and masks are held together).
MAX_BLOCK_SETS = 128

#: Result columns, in file order: ``pose`` and ``light_set`` index the inputs (int64); the others as in
#: :class:`lidia_core.quality.ScoreResult` (``graded`` only for maps with normals).
COLUMNS = ("pose", "light_set", "lidia", "fif", "graded", "n_fov", "n_geo", "n_lidia")
_FLOAT_COLUMNS = ("lidia", "fif", "graded")


@dataclass(frozen=True)
class Block:
    """Poses ``pose_start:pose_stop`` under light sets ``set_start:set_stop``."""

    pose_start: int
    pose_stop: int
    set_start: int
    set_stop: int

    @property
    def n_rows(self) -> int:
        return (self.pose_stop - self.pose_start) * (self.set_stop - self.set_start)


def plan_blocks(
    n_poses: int,
    n_sets: int,
    n_landmarks: int,
    *,
    block_poses: int | None = None,
    task_seconds: float = TASK_SECONDS,
) -> list[Block]:
    """Blocks covering every pose × light set, pose-major (all light-set blocks of a run of poses, then the next
    run), each estimated to take about ``task_seconds``.

    block_poses : poses per block instead of the estimate (at least 1)
    """
    for name, value in (("n_poses", n_poses), ("n_sets", n_sets), ("n_landmarks", n_landmarks)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
            raise InvalidInput(name, f"must be a non-negative integer, got {value!r}")
    if n_poses == 0 or n_sets == 0:
        return []
    set_blocks = -(-n_sets // MAX_BLOCK_SETS)
    per_sets = -(-n_sets // set_blocks)
    if block_poses is None:
        per_pose = max(1, n_landmarks) * (VISIBILITY_SECONDS_PER_PAIR + per_sets * SETS_SECONDS_PER_PAIR)
        block_poses = max(MIN_BLOCK_POSES, int(task_seconds / per_pose))
    elif isinstance(block_poses, bool) or not isinstance(block_poses, (int, np.integer)) or block_poses < 1:
        raise InvalidInput("block_poses", f"must be a positive integer, got {block_poses!r}")
    block_poses = min(int(block_poses), n_poses)
    return [
        Block(a, min(a + block_poses, n_poses), s, min(s + per_sets, n_sets))
        for a in range(0, n_poses, block_poses)
        for s in range(0, n_sets, per_sets)
    ]


class MaskCache:
    """Illumination masks of world-fixed lights, ``(L,) bool`` in map order, computed once per (points, mesh,
    light) and kept up to ``max_bytes`` (least recently used dropped first); callable as the ``light_masks``
    provider of :func:`~lidia_core.quality.score`, from several threads."""

    def __init__(self, landmarks: LandmarkMap, scene: Scene | None, max_bytes: int = 256 << 20):
        self.landmarks, self.scene, self.max_bytes = landmarks, scene, int(max_bytes)
        self._masks: OrderedDict[str, np.ndarray] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    def __call__(self, light: Light) -> np.ndarray:
        key = illumination_cache_key(self.landmarks, self.scene, light)
        with self._lock:
            mask = self._masks.get(key)
            if mask is not None:
                self._masks.move_to_end(key)
                return mask
        mask = illumination_mask(self.landmarks, self.scene, light)  # outside the lock: a few threads may race
        with self._lock:
            if key not in self._masks:
                self._masks[key] = mask
                self._bytes += mask.nbytes
            while self._bytes > self.max_bytes and len(self._masks) > 1:
                _, old = self._masks.popitem(last=False)
                self._bytes -= old.nbytes
        return mask

    def __len__(self) -> int:
        return len(self._masks)


def light_sets_key(light_sets: Sequence[Sequence[Light]], metric: str, perturbation: str) -> tuple:
    """A key of light sets and options: equal keys prepare equal :class:`~lidia_core.quality.PreparedLightSets`
    (on one map)."""
    return (metric, perturbation, *(tuple(f"{light.key}|{light.intensity!r}" for light in lights)
                                   for lights in light_sets))  # fmt: skip


class PreparedCache:
    """Light sets prepared once (:func:`~lidia_core.quality.prepare_light_sets`) and kept for the blocks that
    follow, up to ``max_bytes`` (least recently used dropped first; one is always kept)."""

    def __init__(self, max_bytes: int = 1 << 30):
        self.max_bytes = int(max_bytes)
        self._items: OrderedDict[tuple, PreparedLightSets] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: tuple, make: Callable[[], PreparedLightSets]) -> PreparedLightSets:
        with self._lock:
            item = self._items.get(key)
            if item is not None:
                self._items.move_to_end(key)
                return item
        item = make()
        with self._lock:
            self._items[key] = item
            while len(self._items) > 1 and sum(i.nbytes for i in self._items.values()) > self.max_bytes:
                self._items.popitem(last=False)
        return item

    def __len__(self) -> int:
        return len(self._items)


def block_rows(
    landmarks: LandmarkMap,
    scene: Scene | None,
    camera: Camera,
    T_cw: np.ndarray,
    light_sets: Sequence[Sequence[Light]],
    block: Block,
    *,
    metric: str = "trace",
    perturbation: str = "camera",
    normals: np.ndarray | None = None,
    graded: GradedParams | None = None,
    light_masks: Callable[[Light], np.ndarray] | None = None,
    prepared: PreparedCache | None = None,
) -> dict[str, np.ndarray | None]:
    """The rows of one block, pose-major within it.

    T_cw       : (B, 4, 4) float64, every pose of the sweep (the block's are taken from it); or exactly the
                 block's poses, (pose_stop − pose_start, 4, 4)
    light_sets : every light set of the sweep, or exactly the block's
    prepared   : where the block's light sets, once prepared, are kept for the next blocks with the same sets
                 (on this map, with these normals and graded parameters)
    returns    : the :data:`COLUMNS`, each (n_rows,) (``graded`` None without normals); ``pose`` and
                 ``light_set`` index the whole sweep
    """
    n_poses, n_sets = block.pose_stop - block.pose_start, block.set_stop - block.set_start
    T = T_cw if len(T_cw) == n_poses else T_cw[block.pose_start : block.pose_stop]
    sets = light_sets if len(light_sets) == n_sets else light_sets[block.set_start : block.set_stop]

    def make() -> PreparedLightSets:
        return prepare_light_sets(landmarks, scene, camera, sets, metric=metric, perturbation=perturbation,
                                  light_masks=light_masks, normals=normals, graded=graded)  # fmt: skip

    ready = make() if prepared is None else prepared.get(light_sets_key(sets, metric, perturbation), make)
    results = score_prepared(ready, T)
    rows: dict[str, np.ndarray | None] = {
        "pose": np.repeat(np.arange(block.pose_start, block.pose_stop, dtype=np.int64), n_sets),
        "light_set": np.tile(np.arange(block.set_start, block.set_stop, dtype=np.int64), n_poses),
    }
    for key in COLUMNS[2:]:
        if key == "graded" and (not results or results[0].graded is None):
            rows[key] = None
            continue
        # (K, B) → pose-major (B·K,)
        rows[key] = np.stack([getattr(r, key) for r in results], axis=1).reshape(-1) if results else np.zeros(0)
    return rows


def merge_blocks(blocks: Sequence[Block], parts: Sequence[dict], n_sets: int) -> dict[str, np.ndarray | None]:
    """The rows of blocks that cover one run of poses (all its light sets), merged into pose-major order."""
    a, b = blocks[0].pose_start, blocks[0].pose_stop
    if len(blocks) == 1 and blocks[0].set_stop - blocks[0].set_start == n_sets:
        return dict(parts[0])
    n = (b - a) * n_sets
    out: dict[str, np.ndarray | None] = {}
    for key in COLUMNS:
        if parts[0][key] is None:
            out[key] = None
            continue
        column = np.empty(n, dtype=parts[0][key].dtype)
        for part in parts:
            rows = (part["pose"] - a) * n_sets + part["light_set"]
            column[rows] = part[key]
        out[key] = column
    return out


def pose_runs(blocks: Sequence[Block]) -> list[list[int]]:
    """Indices of ``blocks`` grouped by run of poses, in order (the light-set blocks of one run together)."""
    runs: list[list[int]] = []
    for i, block in enumerate(blocks):
        if runs and blocks[runs[-1][0]].pose_start == block.pose_start:
            runs[-1].append(i)
        else:
            runs.append([i])
    return runs


def sweep_blocks(
    landmarks: LandmarkMap,
    scene: Scene | None,
    camera: Camera,
    T_cw,
    light_sets: Sequence[Sequence[Light]],
    *,
    metric: str = "trace",
    perturbation: str = "camera",
    normals: np.ndarray | None = None,
    graded: GradedParams | None = None,
    block_poses: int | None = None,
    light_masks: Callable[[Light], np.ndarray] | None = None,
    on_block: Callable[[int, int], None] | None = None,
) -> Iterator[dict[str, np.ndarray | None]]:
    """Run a sweep here, block by block (each on every core); yield the rows of each run of poses, in order.

    on_block : called with (blocks done, blocks in all) after each block
    """
    T = validate_poses_T_cw(T_cw)
    light_sets = check_light_sets(light_sets)
    blocks = plan_blocks(T.shape[0], len(light_sets), len(landmarks), block_poses=block_poses)
    masks = light_masks if light_masks is not None else MaskCache(landmarks, scene)
    prepared = PreparedCache()
    done = 0
    for run in pose_runs(blocks):
        parts = []
        for i in run:
            parts.append(block_rows(landmarks, scene, camera, T, light_sets, blocks[i], metric=metric,
                                    perturbation=perturbation, normals=normals, graded=graded,
                                    light_masks=masks, prepared=prepared))  # fmt: skip
            done += 1
            if on_block is not None:
                on_block(done, len(blocks))
        yield merge_blocks([blocks[i] for i in run], parts, len(light_sets))


def concatenate_rows(parts: Sequence[dict]) -> dict[str, np.ndarray | None]:
    """Runs of rows (from :func:`sweep_blocks`) joined into one table."""
    if not parts:
        return {key: (np.zeros(0) if key in _FLOAT_COLUMNS else np.zeros(0, np.int64)) for key in COLUMNS}
    return {key: None if parts[0][key] is None else np.concatenate([p[key] for p in parts]) for key in COLUMNS}


def sweep(
    landmarks: LandmarkMap,
    scene: Scene | None,
    camera: Camera,
    T_cw,
    light_sets: Sequence[Sequence[Light]],
    **options,
) -> dict[str, np.ndarray | None]:
    """Every pose under every light set, here: the :data:`COLUMNS` as (B·K,) arrays, pose-major (row b·K + k is
    pose b under light set k). Row (b, k) equals pose b of ``score(..., T_cw, light_sets[k], ...)`` whenever
    that call keeps each pose in one chunk (maps up to ``CHUNK_PAIRS`` landmarks and at least two poses per
    core; see :data:`MIN_BLOCK_POSES`). Options as for :func:`sweep_blocks`."""
    return concatenate_rows(list(sweep_blocks(landmarks, scene, camera, T_cw, light_sets, **options)))
