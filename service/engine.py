"""The engine shared by REST and zenoh: the store, a bounded LRU cache of maps (with their ray-casting scenes)
and of per-light illumination masks, limits, metrics, and one method per operation.

Thread-safe: every method may be called from many threads at once. CPU work happens on the calling thread and
the core's pool, never on the event loop (REST routes are plain ``def``) nor on a zenoh callback thread (the
zenoh layer hands queries to its own pool).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, disable_created_metrics

from lidia_core import illumination_cache_key
from lidia_core.budget import Budget
from lidia_core.demo import demo_map
from lidia_core.errors import Cancelled, DeadlineExceeded, InvalidInput, MapExists, MapNotFound, TooLarge
from lidia_core.geometry import Camera
from lidia_core.ingest import IngestOptions, ingest_colmap, ingest_points
from lidia_core.lightmasks import kept_nbytes, spatial
from lidia_core.lights import Light, ordered_illumination_mask
from lidia_core.quality import ScoreResult
from lidia_core.store import MapStore, StoredMap, check_name
from lidia_core.warmup import prepare_map
from lidia_service import handlers
from lidia_service.errors import Busy
from lidia_service.schemas import (
    BestViewRequest,
    BestViewResponse,
    Options,
    QualityRequest,
    QualityResponse,
    poses_to_T_cw,
)
from lidia_service.settings import Settings

log = logging.getLogger("lidia.service")

#: (pose, landmark) pairs scored between two checks of an operation's deadline and client.
SCORE_CHUNK_PAIRS = 20_000_000

#: The operations the engine serves, by the names their metrics carry on every transport (REST, zenoh, CLI).
OPERATIONS = ("list_maps", "get_map", "create_map", "delete_map", "quality", "best_view", "plan")

disable_created_metrics()  # *_created series only clutter this service's metrics


def shown_as(text: str, names: dict[str, str]) -> str:
    """``text`` with each path of ``names`` replaced by what it is shown as (longest path first): a server's
    upload folders never reach a client."""
    for path in sorted(names, key=len, reverse=True):
        text = text.replace(path, names[path])
    return text


def check_pose_count(n_poses: int, limit: int, at_least: bool = False) -> None:
    """Refuse (TooLarge) a batch of more than ``limit`` poses, the one rule of every transport; ``at_least``: the
    count is a lower bound, taken on the raw body before it is parsed."""
    if n_poses > limit:
        raise TooLarge(f"{'at least ' if at_least else ''}{n_poses} poses in one request; the limit is {limit}")


@dataclass
class _Entry:
    value: object
    nbytes: int
    kind: str


class LRUCache:
    """A byte-bounded least-recently-used cache; ``get_or_create`` builds a missing value outside the lock."""

    def __init__(self, max_bytes: int, on_event: Callable[[str, str], None] | None = None):
        self.max_bytes = int(max_bytes)
        self._entries: OrderedDict[str, _Entry] = OrderedDict()
        self._lock = threading.Lock()
        self._building: dict[str, threading.Event] = {}
        self._bytes = 0
        self._on_event = on_event or (lambda kind, event: None)

    @property
    def nbytes(self) -> int:
        return self._bytes

    def __len__(self) -> int:
        return len(self._entries)

    def keys(self) -> list[str]:
        with self._lock:
            return list(self._entries)

    def get_or_create(self, key: str, kind: str, build: Callable[[], tuple[object, int]]):
        """The cached value of ``key``, or ``build()`` → (value, nbytes) stored under it. One builder per key."""
        while True:
            with self._lock:
                entry = self._entries.get(key)
                if entry is not None:
                    self._entries.move_to_end(key)
                    self._on_event(kind, "hit")
                    return entry.value
                waiting = self._building.get(key)
                if waiting is None:
                    self._building[key] = threading.Event()
                    break
            waiting.wait()  # another thread is building it: use its result
        try:
            self._on_event(kind, "miss")
            value, nbytes = build()
            with self._lock:
                self._entries[key] = _Entry(value, int(nbytes), kind)
                self._bytes += int(nbytes)
                self._evict_locked(keep=key)
            return value
        finally:
            with self._lock:
                self._building.pop(key).set()

    def _evict_locked(self, keep: str) -> None:
        while self._bytes > self.max_bytes and len(self._entries) > 1:
            oldest = next(iter(self._entries))
            if oldest == keep:
                self._entries.move_to_end(keep)
                oldest = next(iter(self._entries))
            entry = self._entries.pop(oldest)
            self._bytes -= entry.nbytes
            self._on_event(entry.kind, "eviction")

    def discard_prefix(self, prefix: str) -> None:
        with self._lock:
            for key in [k for k in self._entries if k.startswith(prefix)]:
                self._bytes -= self._entries.pop(key).nbytes


def _map_nbytes(stored: StoredMap) -> int:
    n = stored.landmarks.nbytes + kept_nbytes(stored.landmarks)
    if stored.scene is not None:
        n += stored.scene.nbytes
    if stored.normals is not None:
        n += stored.normals.nbytes
    return n


class Engine:
    """One per process: what REST routes and zenoh queryables call."""

    def __init__(self, settings: Settings):
        self.settings = settings
        self.store = MapStore(settings.store)
        self.healed = self._heal_store()
        self.registry = CollectorRegistry()
        self.cache_events = Counter("lidia_cache_events_total", "Cache hits, misses and evictions",
                                    ["kind", "event"], registry=self.registry)  # fmt: skip
        self.cache_bytes = Gauge("lidia_cache_bytes", "Bytes held by the cache", registry=self.registry)
        self.latency = Histogram(
            "lidia_request_seconds", "Request latency by operation and transport", ["operation", "transport"],
            buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0),
            registry=self.registry,
        )  # fmt: skip
        self.requests = Counter("lidia_requests_total", "Requests by operation, transport and outcome",
                                ["operation", "transport", "outcome"], registry=self.registry)  # fmt: skip
        self.poses = Counter("lidia_poses_scored_total", "Poses scored", registry=self.registry)
        self.cache = LRUCache(settings.cache_bytes, lambda kind, event: self.cache_events.labels(kind, event).inc())
        self._demo: StoredMap | None = None
        self._demo_lock = threading.Lock()
        self.zenoh_up: Callable[[], bool] | None = None
        self._slots = threading.BoundedSemaphore(settings.max_concurrent)
        self.rejected = Counter("lidia_rejected_total", "Heavy operations refused because every slot was taken",
                                ["operation"], registry=self.registry)  # fmt: skip

    @contextmanager
    def heavy(
        self, operation: str, gone: Callable[[], bool] | None = None, seconds: float | None = None
    ) -> Iterator[Budget]:
        """One of ``max_concurrent`` slots for a heavy operation (Busy, a 503 with Retry-After, when none is
        free), and the operation's ``stop`` callable: its deadline (``seconds``, default ``operation_timeout_s``),
        and ``gone()`` (a client that went away)."""
        if not self._slots.acquire(timeout=self.settings.queue_wait_s):
            self.rejected.labels(operation).inc()
            raise Busy(f"{self.settings.max_concurrent} heavy operations are running; try again shortly")
        try:
            yield Budget(self.settings.operation_timeout_s if seconds is None else seconds, gone, poll_s=0.0)
        finally:
            self._slots.release()

    def check_best_view_work(self, stored: StoredMap, request: BestViewRequest) -> None:
        """Refuse (TooLarge) a best-view whose orientations or (orientation, landmark) pairs are over the limits."""
        from lidia_core.viewpoint import default_rolls

        n_rolls = len(request.rolls_deg) if request.rolls_deg is not None else int(default_rolls(stored.camera).size)
        n_orient = request.n_directions * n_rolls
        limit = self.settings.max_orientations
        if n_orient > limit:
            raise TooLarge(f"best-view asks for {request.n_directions} directions × {n_rolls} rolls = {n_orient} "
                           f"orientations; the limit is {limit} (LIDIA_MAX_ORIENTATIONS)")  # fmt: skip
        work = n_orient * len(stored.landmarks)
        if work > self.settings.max_view_work:
            raise TooLarge(f"best-view work of {n_orient} orientations × {len(stored.landmarks)} landmarks = {work} "
                           f"is over the limit of {self.settings.max_view_work} (LIDIA_MAX_VIEW_WORK)")  # fmt: skip

    def check_plan_work(self, stored: StoredMap, request) -> None:
        """Refuse (TooLarge) a plan whose iterations × cost of a node is over ``max_plan_work``.

        A node costs one score of a pose (its landmarks), × the planner's 200 directions × the camera's default rolls
        when every node takes its best view, × 5 with a quality floor (the edge's samples are scored too).
        """
        from lidia_core.viewpoint import default_rolls

        node = len(stored.landmarks)
        if request.mode == "box" and request.orientation == "best_view":
            node *= 200 * int(default_rolls(stored.camera).size)
        if request.quality_floor is not None:
            node *= 5
        work = request.iterations * node
        if work > self.settings.max_plan_work:
            raise TooLarge(f"plan work of {request.iterations} iterations × {node} per node = {work} is over the "
                           f"limit of {self.settings.max_plan_work} (LIDIA_MAX_PLAN_WORK)")  # fmt: skip

    def _heal_store(self) -> dict | None:
        """Finish or undo what crashed writers left in the store (see :meth:`MapStore.heal`)."""
        try:
            done = self.store.heal()
        except OSError as exc:  # an unreadable store shows in /readyz; starting is still possible
            log.warning("could not heal the store at %s: %s", self.settings.store, exc)
            return None
        if done["journals"] or done["removed"]:
            log.warning("store healed at start: %d journals replayed, %d leftover folders removed",
                        done["journals"], done["removed"])  # fmt: skip
        return done

    # ------------------------------------------------------------------------------------------------------------
    def _demo_map(self) -> StoredMap:
        with self._demo_lock:
            if self._demo is None:
                demo = demo_map()
                prepare_map(demo.landmarks, demo.scene)
                self._demo = demo
            return self._demo

    def get_map(self, map_id: str) -> StoredMap:
        """A map by name, from the cache when its directory has not changed on disk."""
        if map_id == "demo" and self.settings.demo:
            return self._demo_map()
        check_name(map_id)
        path = self.store.maps_dir / map_id
        try:
            st = os.stat(path)
        except FileNotFoundError:
            # A replace by another process that died between its two renames (a shared store): replay its journal.
            if not self.store.recover(map_id) or not path.exists():
                raise MapNotFound(f"no map named {map_id!r}") from None
            st = os.stat(path)
        key = f"map:{map_id}:{st.st_ino}:{st.st_mtime_ns}"

        def build():
            stored = self.store.load(map_id)
            prepare_map(stored.landmarks, stored.scene)  # the Embree scene, the spatial order, ...
            return stored, _map_nbytes(stored)

        stored = self.cache.get_or_create(key, "map", build)
        self.cache_bytes.set(self.cache.nbytes)
        return stored

    def light_masks(self, stored: StoredMap) -> Callable[[Light], np.ndarray]:
        """A mask provider for the core: illumination masks of world-fixed lights, cached per (map, light), over
        the map's spatial order (:func:`lidia_core.lightmasks.spatial`), the order scoring works in."""

        def provide(light: Light) -> np.ndarray:
            key = "mask:" + illumination_cache_key(stored.landmarks, stored.scene, light)

            def build():
                mask = ordered_illumination_mask(stored.landmarks, stored.scene, light)
                mask.setflags(write=False)
                return mask, mask.nbytes + 256

            mask = self.cache.get_or_create(key, "mask", build)
            self.cache_bytes.set(self.cache.nbytes)
            return mask

        return spatial(provide)

    def list_maps(self) -> list[dict]:
        entries = []
        if self.settings.demo:
            m = self._demo_map().manifest
            entries.append({"name": "demo", "ok": True, "error": None, "builtin": True, "counts": m["counts"],
                            "has_mesh": True, "map_checksum": m["map_checksum"], "created_at": None})  # fmt: skip
        for e in self.store.list():
            m = e.manifest or {}
            entries.append({"name": e.name, "ok": e.error is None, "error": e.error, "builtin": False,
                            "counts": m.get("counts"), "has_mesh": m.get("has_mesh"),
                            "map_checksum": m.get("map_checksum"), "created_at": m.get("created_at")})  # fmt: skip
        return entries

    def manifest(self, map_id: str) -> dict:
        if map_id == "demo" and self.settings.demo:
            return self._demo_map().manifest
        return self.store.manifest(map_id)

    # ------------------------------------------------------------------------------------------------------------
    @contextmanager
    def timed(self, operation: str, transport: str) -> Iterator[None]:
        """Time an operation and count its outcome (ok, error, deadline, cancelled) under its fixed name."""
        if operation not in OPERATIONS:
            raise ValueError(f"unknown operation {operation!r}")
        start, outcome = time.perf_counter(), "error"
        try:
            yield
            outcome = "ok"
        except Cancelled as exc:
            outcome = "deadline" if isinstance(exc, DeadlineExceeded) else "cancelled"
            raise
        finally:
            self.observe(operation, transport, time.perf_counter() - start, outcome)

    def check_pose_count(self, n_poses: int, at_least: bool = False) -> None:
        """Refuse (TooLarge) a batch of more than ``max_poses`` poses (``at_least``: counted before parsing)."""
        check_pose_count(n_poses, self.settings.max_poses, at_least)

    def score_poses(
        self,
        map_id: str,
        T_cw: np.ndarray,
        light_specs: list,
        options: Options,
        gone: Callable[[], bool] | None = None,
        progress: Callable[[int, int], None] | None = None,
        chunk_poses: int | None = None,
    ) -> tuple[StoredMap, ScoreResult]:
        """Score world-to-camera poses ``(B, 4, 4) float64`` on a map: what every transport's quality operation
        does (JSON, the binary batch, the CLI). Scored in chunks of poses with the deadline and the client checked
        between them (``chunk_poses`` bounds a chunk; ``progress(done, total)`` is called after each), the light
        masks from the cache shared by every chunk and request."""
        n = int(T_cw.shape[0])
        self.check_pose_count(n)
        stored = self.get_map(map_id)
        self.check_score_work(stored, n)
        per_chunk = max(1, SCORE_CHUNK_PAIRS // max(1, len(stored.landmarks)))
        if chunk_poses is not None:
            per_chunk = min(per_chunk, max(1, int(chunk_poses)))
        masks = self.light_masks(stored)
        parts = []
        with self.heavy("quality", gone) as stop:
            for a in range(0, n, per_chunk) if n else [0]:
                if parts:
                    stop()
                parts.append(handlers.score_arrays(stored, T_cw[a : a + per_chunk], light_specs, options, masks))
                if progress is not None:
                    progress(min(a + per_chunk, n), n)
        self.poses.inc(n)
        return stored, ScoreResult.concatenate(parts)

    def score(self, map_id: str, request: QualityRequest, gone: Callable[[], bool] | None = None) -> QualityResponse:
        """The quality operation on a wire request."""
        self.check_pose_count(len(request.poses))  # before converting them (score_poses checks its arrays too)
        options = handlers.request_options(request)
        T_cw = poses_to_T_cw(request.poses, request.camera_frame)
        stored, result = self.score_poses(map_id, T_cw, request.lights, options, gone)
        return handlers.quality_response(stored, result, options, request.camera_frame, request.lights)

    def check_score_work(self, stored: StoredMap, n_poses: int) -> None:
        """Refuse (TooLarge) a batch whose poses × landmarks is over ``max_score_work``."""
        work = n_poses * len(stored.landmarks)
        if work > self.settings.max_score_work:
            raise TooLarge(f"scoring {n_poses} poses × {len(stored.landmarks)} landmarks = {work} is over the "
                           f"limit of {self.settings.max_score_work} (LIDIA_MAX_SCORE_WORK)")  # fmt: skip

    def best_view(
        self, map_id: str, request: BestViewRequest, gone: Callable[[], bool] | None = None
    ) -> BestViewResponse:
        stored = self.get_map(map_id)
        self.check_best_view_work(stored, request)
        with self.heavy("best_view", gone) as stop:
            return handlers.best_view_request(stored, request, self.light_masks(stored), stop=stop)

    def plan(self, map_id: str, request, gone: Callable[[], bool] | None = None):
        stored = self.get_map(map_id)
        self.check_plan_work(stored, request)
        with self.heavy("plan", gone) as stop:
            return handlers.plan_request(stored, request, self.light_masks(stored), stop=stop)

    def check_new_map(self, name: str, replace: bool, replace_hint: str = "replace") -> str:
        """The one check of a new map's name, before any file is read: a slug (:func:`~lidia_core.store.check_name`),
        not the built-in demo's, and free unless ``replace`` (``replace_hint`` names that option in the message)."""
        check_name(name)
        if name == "demo":
            raise InvalidInput("name", "'demo' is reserved for the built-in demo map")
        if self.store.exists(name) and not replace:
            raise MapExists(f"a map named {name!r} already exists (set {replace_hint} to overwrite it)")
        return name

    def create_map(
        self,
        name: str,
        kind: str,
        source: Path,
        *,
        options: IngestOptions,
        mesh_path: Path | None = None,
        camera: Camera | None = None,
        camera_id: int | None = None,
        replace: bool = False,
        progress: Callable[[str, int, int], None] | None = None,
        client_names: dict[str, str] | None = None,
    ) -> dict:
        """Ingest a map and store it as ``name``: what ``POST /v1/maps`` and ``lidia ingest`` do.

        kind   : "colmap" (``source`` a COLMAP model folder; the camera from it, ``camera_id``, or ``camera``) or
                 "points" (``source`` a landmark file: PLY, NPY, CSV; ``camera`` needed)
        progress : ``progress(stage, done, total)`` per stage of the ingest and of the write
        client_names : what the files' paths are shown as in the manifest (an upload's client file names)
        returns the stored map's manifest
        """
        self.check_new_map(name, replace)
        if kind == "colmap":
            bundle = ingest_colmap(source, mesh_path=mesh_path, camera=camera, camera_id=camera_id, options=options,
                                   progress=progress)  # fmt: skip
        elif kind == "points":
            if camera is None:
                raise InvalidInput("camera", "a point file needs a camera JSON")
            bundle = ingest_points(source, camera=camera, mesh_path=mesh_path, options=options, progress=progress)
        else:
            raise ValueError(f"unknown map source kind {kind!r}")
        for key in ("landmarks", "mesh"):
            entry = bundle.info.get("sources", {}).get(key)
            if client_names and isinstance(entry, dict) and "path" in entry:
                entry["path"] = shown_as(entry["path"], client_names)
        if progress is not None:
            progress("writing the map", 0, 1)
        manifest = self.store.save(name, bundle, replace=replace)
        if progress is not None:
            progress("writing the map", 1, 1)
        return manifest

    def delete_map(self, name: str) -> None:
        self.store.delete(name)
        self.cache.discard_prefix(f"map:{name}:")
        self.cache_bytes.set(self.cache.nbytes)

    def observe(self, operation: str, transport: str, seconds: float, outcome: str) -> None:
        self.latency.labels(operation, transport).observe(seconds)
        self.requests.labels(operation, transport, outcome).inc()
