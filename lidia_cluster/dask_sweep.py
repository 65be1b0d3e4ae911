"""Sweeps on ``dask.distributed``: one task per :class:`lidia_core.sweep.Block`, rows streamed back in order.

- The map is loaded once per worker process: from a store every worker can read (:class:`StoreMapRef`: the
  store's root as the workers see it, the map's name and checksum, so a worker refuses a different map of that
  name), or scattered to every worker once before the tasks start (the tasks then refer to the worker's copy).
  The worker keeps it, prepared (:func:`lidia_core.warmup.prepare_map`), with a cache of its illumination masks,
  for the tasks that follow.
- A worker lost mid-run costs only its tasks: the scheduler runs them again elsewhere (up to
  ``distributed.scheduler.allowed-failures`` times per task, Dask's default 3). Blocks are pure functions of
  their inputs, so a block run twice gives the same rows.
- Rows are yielded by runs of poses in pose order as soon as a run's blocks are all done; the futures are
  released as they are consumed.

LIDIA runs each task on every core of its worker's machine (its own thread pool), so a machine needs one
worker process with one thread: ``dask worker tcp://HOST:8786 --nworkers 1 --nthreads 1``.
"""

from __future__ import annotations

import threading
import uuid
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from lidia_core.errors import LidiaError, MapCorrupt
from lidia_core.geometry import Camera, validate_poses_T_cw
from lidia_core.landmarks import LandmarkMap
from lidia_core.lights import Light
from lidia_core.quality import check_light_sets
from lidia_core.raycast import Scene
from lidia_core.store import StoredMap
from lidia_core.sweep import Block, MaskCache, PreparedCache, block_rows, merge_blocks, plan_blocks, pose_runs
from lidia_core.warmup import prepare_map

#: Seconds to wait for the scheduler before giving up.
CONNECT_TIMEOUT_S = 10.0
#: Maps a worker keeps loaded at once (least recently used dropped first).
WORKER_MAPS = 2


class ClusterError(LidiaError):
    """The cluster could not run the sweep (a task failed on a worker, or killed too many workers)."""

    code = "cluster_error"


class ClusterUnavailable(ClusterError):
    """The Dask scheduler cannot be reached."""

    code = "cluster_unavailable"


@dataclass(frozen=True)
class StoreMapRef:
    """A stored map as the workers find it: ``MapStore(root).load(name)``, which must have ``checksum``
    (``demo`` is the built-in demo map, built on the worker)."""

    root: str
    name: str
    checksum: str


@dataclass(frozen=True, eq=False)
class ScatteredMap:
    """A map as sent to the workers: its parts without the live Embree scene (which does not pickle); the
    worker builds the mesh's scene again and checks it is the same mesh."""

    name: str
    landmarks: LandmarkMap
    camera: Camera
    mesh: tuple[np.ndarray, np.ndarray, float, str] | None  # vertices, faces, surface epsilon, checksum
    normals: np.ndarray | None
    manifest: dict

    @classmethod
    def of(cls, stored: StoredMap) -> ScatteredMap:
        scene = stored.scene
        mesh = None if scene is None else (scene.vertices, scene.faces, scene.surface_epsilon, scene.checksum)
        return cls(stored.name, stored.landmarks, stored.camera, mesh, stored.normals, stored.manifest)

    def build(self) -> StoredMap:
        scene = None
        if self.mesh is not None:
            vertices, faces, epsilon, checksum = self.mesh
            scene = Scene(vertices, faces, epsilon)
            if scene.checksum != checksum:
                raise MapCorrupt(f"map {self.name!r}: the mesh rebuilt on a worker differs from the client's")
        return StoredMap(self.name, self.landmarks, self.camera, scene, self.normals, self.manifest)


def _distributed():
    try:
        import distributed
    except ImportError:
        raise ClusterError('the Dask backend is not installed: pip install "lidia[cluster]"') from None
    return distributed


def connect(address: str, timeout: float = CONNECT_TIMEOUT_S):
    """A ``distributed.Client`` of the scheduler at ``address`` (``tcp://HOST:8786``); ClusterUnavailable if it
    does not answer within ``timeout`` seconds."""
    distributed = _distributed()
    try:
        return distributed.Client(address, timeout=f"{float(timeout)}s", set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        reason = " ".join(str(exc).split())[:200] or type(exc).__name__
        raise ClusterUnavailable(f"cannot reach the Dask scheduler at {address}: {reason}") from None


# ------------------------------------------------------------------------------------------------------------
# On the workers
# ------------------------------------------------------------------------------------------------------------
_WORKER_LOCK = threading.Lock()
_WORKER_STATE: OrderedDict[tuple, tuple[StoredMap, MaskCache, PreparedCache]] = OrderedDict()
#: Maps this process has loaded (or rebuilt from a scattered copy) and prepared, for the tests and diagnostics.
maps_loaded = 0


def _load(ref: StoreMapRef) -> StoredMap:
    if ref.name == "demo":
        from lidia_core.demo import demo_map

        stored = demo_map()
    else:
        from lidia_core.store import MapStore

        stored = MapStore(ref.root).load(ref.name)
    if stored.checksum != ref.checksum:
        raise MapCorrupt(f"map {ref.name!r} in {ref.root} has checksum {stored.checksum}, not {ref.checksum}")
    return stored


def worker_map(source: StoreMapRef | ScatteredMap) -> tuple[StoredMap, MaskCache, PreparedCache]:
    """This process's prepared copy of a map, its masks and its prepared light sets, loaded on first use."""
    key = (
        ("store", source.root, source.name, source.checksum)
        if isinstance(source, StoreMapRef)
        else ("object", id(source))
    )
    with _WORKER_LOCK:
        entry = _WORKER_STATE.get(key)
        if entry is not None:
            _WORKER_STATE.move_to_end(key)
            return entry
        global maps_loaded
        stored = _load(source) if isinstance(source, StoreMapRef) else source.build()
        maps_loaded += 1
        prepare_map(stored.landmarks, stored.scene)
        entry = (stored, MaskCache(stored.landmarks, stored.scene), PreparedCache())
        _WORKER_STATE[key] = entry  # holds the object, so its id is not reused while cached
        while len(_WORKER_STATE) > WORKER_MAPS:
            _WORKER_STATE.popitem(last=False)
        return entry


def run_block(source, T_block: np.ndarray, sets_block: list, block: Block, options: dict) -> dict:
    """One task: the rows of ``block`` (its poses ``T_block`` and light sets ``sets_block``) on the worker's map."""
    try:
        stored, masks, prepared = worker_map(source)
        return block_rows(stored.landmarks, stored.scene, stored.camera, T_block, sets_block, block,
                          normals=stored.normals if stored.scene is not None else None, light_masks=masks,
                          prepared=prepared, **options)  # fmt: skip
    except LidiaError as exc:  # travels back as one picklable message
        raise ClusterError(f"{type(exc).__name__} on a worker: {exc}") from None


# ------------------------------------------------------------------------------------------------------------
# On the client
# ------------------------------------------------------------------------------------------------------------
def sweep_on_cluster(
    cluster,
    stored: StoredMap,
    T_cw,
    light_sets: Sequence[Sequence[Light]],
    *,
    store_root: str | None = None,
    metric: str = "trace",
    perturbation: str = "camera",
    block_poses: int | None = None,
    on_block: Callable[[int, int], None] | None = None,
    connect_timeout: float = CONNECT_TIMEOUT_S,
) -> Iterator[dict[str, np.ndarray | None]]:
    """:func:`lidia_core.sweep.sweep_blocks` with the blocks run as tasks on a Dask cluster; the same rows.

    cluster    : a ``distributed.Client``, or a scheduler address (a client is opened and closed here)
    stored     : the map; with ``store_root`` (the store's root as the workers see it) the workers load it from
                 there (the built-in ``demo`` map is then built on each worker), else it is scattered to every worker once
    on_block   : called with (blocks done, blocks in all) as tasks finish (in any order)
    yields     : the rows of each run of poses, in pose order (the :data:`lidia_core.sweep.COLUMNS`)
    """
    T = validate_poses_T_cw(T_cw)
    sets = check_light_sets(light_sets)
    blocks = plan_blocks(T.shape[0], len(sets), len(stored.landmarks), block_poses=block_poses)
    options = {"metric": metric, "perturbation": perturbation}
    if not blocks:
        return
    distributed = _distributed()
    client = connect(cluster, connect_timeout) if isinstance(cluster, str) else cluster
    futures: list = []
    try:
        if store_root is not None:
            source = StoreMapRef(str(store_root or ""), stored.name, stored.checksum)
        else:
            source = client.scatter(ScatteredMap.of(stored), broadcast=True, hash=False)
        token = uuid.uuid4().hex[:12]
        futures = [
            client.submit(
                run_block,
                source,
                T[b.pose_start : b.pose_stop],
                sets[b.set_start : b.set_stop],
                b,
                options,
                key=f"lidia-sweep-{token}-{i}",
            )  # fmt: skip
            for i, b in enumerate(blocks)
        ]
        index = {f.key: i for i, f in enumerate(futures)}
        runs = pose_runs(blocks)
        finished: dict[int, dict] = {}
        next_run = n_done = 0
        for future in distributed.as_completed(futures, loop=client.loop):
            i = index[future.key]
            try:
                finished[i] = future.result()
            except distributed.KilledWorker as exc:
                raise ClusterError(f"a task was lost with its worker too many times: {exc}") from None
            futures[i] = None  # released: the cluster may drop the rows once we hold them
            n_done += 1
            if on_block is not None:
                on_block(n_done, len(blocks))
            while next_run < len(runs) and all(j in finished for j in runs[next_run]):
                run = runs[next_run]
                yield merge_blocks([blocks[j] for j in run], [finished.pop(j) for j in run], len(sets))
                next_run += 1
    finally:
        pending = [f for f in futures if f is not None]
        if pending:
            client.cancel(pending)
        if client is not cluster:
            client.close()
