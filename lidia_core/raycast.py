"""Segment and ray occlusion queries against a triangle mesh, on Embree through embreex.

Frames and units: everything public is world frame, metres, float64. Inside, the mesh is recentred on its
bounding-box centre and divided by its bounding-box diagonal, so coordinates are O(1) in float32; rays are
converted the same way just before they are handed to Embree.

Every query starts its ray at a *landmark* (near the scene, where float32 is precise) and walks towards the
camera, the light or the sun. The first ``surface_epsilon`` metres are skipped so that a landmark lying on a
surface does not occlude itself; segments stop exactly at their far end.
"""

from __future__ import annotations

import functools
import hashlib
import os
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from lidia_core.errors import InvalidInput
from lidia_core.geometry import frozen

#: Default self-occlusion tolerance, relative to the scene's bounding-box diagonal.
SURFACE_EPSILON_REL = 1e-4

#: Below this many rays a query runs on the calling thread.
_PARALLEL_MIN_RAYS = 8_192

_POOL: ThreadPoolExecutor | None = None


def worker_count() -> int:
    """Threads used for ray casts and scoring chunks: the cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def thread_pool() -> ThreadPoolExecutor:
    """The process-wide pool for CPU work that releases the GIL (Embree, large NumPy kernels)."""
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=worker_count(), thread_name_prefix="lidia-cpu")
    return _POOL


_BLAS_LOCK = threading.Lock()
_BLAS_USERS = 0
_BLAS_LIMITER = None
_BLAS_CONTROLLER = None


@contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Run the body with the BLAS library (NumPy's OpenBLAS) limited to one thread.

    LIDIA parallelises its own work (Embree on :func:`thread_pool`); OpenBLAS's worker threads, started by a
    matrix product beside it, busy-wait for work after each call and took a third of both cores from Embree
    (``bench/bench_score.py``). The limit is process-wide while any such body runs (nested and concurrent
    bodies share it; the last to leave restores the previous setting), so other threads' products run on one
    thread meanwhile as well. OpenBLAS only lets the thread that loaded it raise its thread count again: when
    the last body to leave runs on another thread (a server's worker), BLAS stays at one thread, which is what
    a process doing LIDIA's work wants anyway.
    """
    global _BLAS_USERS, _BLAS_LIMITER, _BLAS_CONTROLLER
    with _BLAS_LOCK:
        if _BLAS_USERS == 0:
            if _BLAS_CONTROLLER is None:
                from threadpoolctl import ThreadpoolController

                _BLAS_CONTROLLER = ThreadpoolController()
            _BLAS_LIMITER = _BLAS_CONTROLLER.limit(limits=1, user_api="blas")
        _BLAS_USERS += 1
    try:
        yield
    finally:
        with _BLAS_LOCK:
            _BLAS_USERS -= 1
            if _BLAS_USERS == 0:
                _BLAS_LIMITER.restore_original_limits()
                _BLAS_LIMITER = None


def blas_single_threaded(fn: Callable) -> Callable:
    """Decorator: run ``fn`` under :func:`single_threaded_blas`."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with single_threaded_blas():
            return fn(*args, **kwargs)

    return wrapper


def _over_pool(run: Callable, n: int, threads: int | None) -> list:
    """``run(a, b)`` over equal spans of ``n`` rays, in order: split over every core (``threads`` None) or
    ``threads`` of them for a large batch, the calling thread casting the last span instead of idling; in one
    call on this thread for a small one, where handing work to the pool costs more than it saves."""
    workers = worker_count() if threads is None else max(1, threads)
    if workers == 1 or n < _PARALLEL_MIN_RAYS:
        return [run(0, n)]
    bounds = np.linspace(0, n, workers + 1).astype(int)
    spans = list(zip(bounds[:-1], bounds[1:]))
    futures = [thread_pool().submit(run, a, b) for a, b in spans[:-1]]
    last = run(*spans[-1])
    return [future.result() for future in futures] + [last]


def clean_mesh(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """Validate a triangle mesh, drop its degenerate faces and the vertices no remaining face uses.

    A face whose area is below 1e-12 of the squared extent of the faces of non-zero area is a sliver or a repeated
    vertex: it blocks nothing. Vertices are kept only where a remaining face uses them, so that a stray vertex
    (unreferenced, or only on a dropped face) sets neither the scene's size nor its surface epsilon.

    vertices : (V, 3) float64, finite where a face uses them (vertices no face uses are dropped whatever their
               values, NaN included)
    faces    : (F, 3) int, indices into vertices
    returns  : vertices (V', 3) float64 (those used, in their order), faces (F', 3) int64 into them, F' >= 1
    """
    try:
        vertices = np.asarray(vertices, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInput("mesh.vertices", f"not a numeric array ({exc})") from None
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise InvalidInput("mesh.vertices", f"expected shape (N, 3), got {vertices.shape}")
    faces_raw = np.asarray(faces)
    if faces_raw.ndim != 2 or faces_raw.shape[1] != 3:
        raise InvalidInput("mesh.faces", f"expected shape (F, 3), got {faces_raw.shape}")
    if faces_raw.size and not np.issubdtype(faces_raw.dtype, np.integer):
        raise InvalidInput("mesh.faces", "face indices must be integers")
    faces = faces_raw.astype(np.int64)
    if faces.shape[0] == 0 or vertices.shape[0] == 0:
        raise InvalidInput("mesh", "the mesh is empty")
    if faces.min() < 0 or faces.max() >= vertices.shape[0]:
        raise InvalidInput("mesh.faces", "face index out of range")
    referenced = _used_vertices(vertices.shape[0], faces, np.ones(faces.shape[0], dtype=bool))
    if not np.all(np.isfinite(vertices[referenced])):
        raise InvalidInput("mesh.vertices", "non-finite coordinates in vertices a face uses")
    doubled_area = _doubled_areas(vertices, faces)
    used = _used_vertices(vertices.shape[0], faces, doubled_area > 0)
    if not used.any():
        raise InvalidInput("mesh", "the mesh has no non-degenerate faces")
    spanned = vertices[used]
    extent = float(np.linalg.norm(spanned.max(axis=0) - spanned.min(axis=0)))
    keep = doubled_area > 2e-12 * extent**2
    if not keep.any():
        raise InvalidInput("mesh", "the mesh has no non-degenerate faces")
    used = _used_vertices(vertices.shape[0], faces, keep)
    new_index = np.cumsum(used) - 1  # old vertex index → its index among the kept ones
    return vertices[used], new_index[faces[keep]]


def _doubled_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``(F,) float64``: ‖(b − a) × (c − a)‖ of each face (a, b, c), by components (np.cross is slower)."""
    a = vertices[faces[:, 0]]
    u = vertices[faces[:, 1]] - a
    v = vertices[faces[:, 2]] - a
    del a
    x = u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1]
    y = u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2]
    z = u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]
    return np.sqrt(x * x + y * y + z * z)


def _used_vertices(n_vertices: int, faces: np.ndarray, selected: np.ndarray) -> np.ndarray:
    """``(V,) bool``: the vertices of the ``selected`` faces (``(F,) bool``)."""
    used = np.zeros(n_vertices, dtype=bool)
    for corner in range(3):
        used[faces[selected, corner]] = True
    return used


@dataclass(frozen=True, eq=False)
class Scene:
    """A triangle mesh and its Embree ray caster, built once.

    vertices        : (V, 3) float64, world frame, metres
    faces           : (F, 3) int64 (degenerate faces are dropped at construction)
    surface_epsilon : metres skipped at the landmark end of every query; default 1e-4 × the bounding-box diagonal

    Multi-body, non-watertight meshes with holes are fine: only ray–triangle hits matter.
    """

    vertices: np.ndarray
    faces: np.ndarray
    surface_epsilon: float | None = None
    center: np.ndarray = field(init=False)
    diameter: float = field(init=False)
    n_degenerate_dropped: int = field(init=False)

    def __post_init__(self) -> None:
        n_in = int(np.shape(self.faces)[0]) if np.ndim(self.faces) == 2 else 0
        vertices, faces = clean_mesh(self.vertices, self.faces)
        lo, hi = vertices.min(axis=0), vertices.max(axis=0)
        diameter = float(np.linalg.norm(hi - lo))
        if not diameter > 0:
            raise InvalidInput("mesh", "the mesh has zero extent")
        eps = self.surface_epsilon
        if eps is None:
            eps = SURFACE_EPSILON_REL * diameter
        elif (
            isinstance(eps, bool)
            or not isinstance(eps, (int, float, np.integer, np.floating))
            or not (np.isfinite(eps) and eps >= 0)
        ):
            raise InvalidInput("surface_epsilon", f"must be a non-negative number of metres, got {eps!r}")
        object.__setattr__(self, "vertices", frozen(vertices))
        object.__setattr__(self, "faces", frozen(faces))
        object.__setattr__(self, "surface_epsilon", float(eps))
        object.__setattr__(self, "center", frozen((lo + hi) / 2.0))
        object.__setattr__(self, "diameter", diameter)
        object.__setattr__(self, "n_degenerate_dropped", n_in - int(faces.shape[0]))

    @classmethod
    def from_trimesh(cls, mesh, surface_epsilon: float | None = None) -> Scene:
        """From a ``trimesh.Trimesh`` or ``trimesh.Scene`` (flattened with its transforms applied)."""
        import trimesh

        if isinstance(mesh, trimesh.Scene):
            mesh = mesh.to_geometry() if hasattr(mesh, "to_geometry") else mesh.dump(concatenate=True)
        if not isinstance(mesh, trimesh.Trimesh):
            raise InvalidInput("mesh", f"not a triangle mesh: {type(mesh).__name__}")
        return cls(np.asarray(mesh.vertices), np.asarray(mesh.faces), surface_epsilon)

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @cached_property
    def checksum(self) -> str:
        """Content hash of the cleaned mesh and the epsilon: a stable cache key."""
        h = hashlib.sha256(b"lidia.Scene.v1")
        h.update(np.ascontiguousarray(self.vertices, dtype="<f8").tobytes())
        h.update(np.ascontiguousarray(self.faces, dtype="<i8").tobytes())
        h.update(np.float64(self.surface_epsilon).astype("<f8").tobytes())
        return h.hexdigest()

    @cached_property
    def frame(self) -> np.ndarray:
        """The normalised frame of the ray caster: its centre and diameter, ``(4,) float64``, read-only."""
        return frozen(np.append(self.center, self.diameter))

    @cached_property
    def bounds(self) -> np.ndarray:
        """Axis-aligned bounding box ``[[xmin, ymin, zmin], [xmax, ymax, zmax]]``, ``(2, 3) float64``."""
        return frozen(np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)]))

    @property
    def nbytes(self) -> int:
        """Approximate memory held, including Embree's BVH (about 4× the float32 triangles)."""
        return int(self.vertices.nbytes + self.faces.nbytes + self.faces.shape[0] * 36 * 5)

    @cached_property
    def _embree(self):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        scene = rtcore_scene.EmbreeScene()
        verts = np.ascontiguousarray((self.vertices - self.center) / self.diameter, dtype=np.float32)
        TriangleMesh(scene, verts, np.ascontiguousarray(self.faces, dtype=np.int32))
        # The first run commits the scene; do it here, once, so later concurrent runs never race on it.
        scene.run(
            np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32), dists=np.zeros(1, np.float32), query="OCCLUDED"
        )
        return scene

    def warm(self) -> Scene:
        """Build the Embree structure now (it is otherwise built on first use)."""
        _ = self._embree
        return self

    # ------------------------------------------------------------------------------------------------------------
    def run_normalized(
        self, origins32: np.ndarray, directions32: np.ndarray, tfar32: np.ndarray, threads: int | None = None
    ) -> np.ndarray:
        """Raw Embree occlusion query in the scene's normalised frame.

        origins32, directions32 : (N, 3) float32, C-contiguous; ray points are ``o + t·d`` for t in [0, tfar]
        tfar32                  : (N,) float32
        threads                 : None uses every core for large batches; 1 runs on the calling thread
        returns                 : (N,) bool, True where the ray hits a triangle
        """
        n = origins32.shape[0]
        if n == 0:
            return np.zeros(0, dtype=bool)
        embree = self._embree

        def run(a: int, b: int) -> np.ndarray:
            return embree.run(origins32[a:b], directions32[a:b], dists=np.ascontiguousarray(tfar32[a:b]),
                              query="OCCLUDED")  # fmt: skip

        return np.concatenate(_over_pool(run, n, threads)) != -1

    def distances_normalized(self, origins32: np.ndarray, directions32: np.ndarray, threads: int | None = 1) -> np.ndarray:
        """Raw Embree distance query in the normalised frame: the t of the first hit along ``o + t·d``, t ≥ 0.

        origins32, directions32 : (N, 3) float32, C-contiguous
        returns                 : (N,) float32, in units of each direction's length; about 1e37 where nothing is hit
        """
        n = origins32.shape[0]
        if n == 0:
            return np.zeros(0, dtype=np.float32)
        embree = self._embree
        parts = _over_pool(lambda a, b: embree.run(origins32[a:b], directions32[a:b], query="DISTANCE"), n, threads)
        return np.concatenate(parts)

    @cached_property
    def face_normals(self) -> np.ndarray:
        """Unit normals of the faces (by their winding), ``(F, 3) float64``."""
        tri = self.vertices[self.faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    @cached_property
    def closed_parts(self) -> tuple:
        """The closed (watertight: each edge shared by exactly two of its faces) connected parts of the mesh, after
        merging duplicate vertices: ``(merged trimesh.Trimesh, [(F_k,) int64 face indices], (K, 2, 3) bounds)``.
        Open surfaces (a ground plane, terrain, a panel without thickness) enclose nothing and are left out."""
        import trimesh
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        merged = trimesh.Trimesh(self.vertices, self.faces, process=True)
        faces = np.asarray(merged.faces)
        n_faces = faces.shape[0]
        edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        _, edge_idx, counts = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
        edge_idx = edge_idx.ravel()
        # Faces and edges as one graph (a face joined to its three edges): its components are the mesh's parts.
        face_of = np.repeat(np.arange(n_faces), 3)
        graph = coo_matrix((np.ones(face_of.size), (face_of, n_faces + edge_idx)),
                           shape=(n_faces + counts.size,) * 2)  # fmt: skip
        _, labels = connected_components(graph, directed=False)
        face_label = labels[:n_faces]
        open_part = np.zeros(labels.max() + 1, dtype=bool)
        open_part[face_label[face_of[counts[edge_idx] != 2]]] = True
        order = np.argsort(face_label, kind="stable")
        groups = np.split(order, np.flatnonzero(np.diff(face_label[order])) + 1)
        closed = [g for g in groups if not open_part[face_label[g[0]]]]
        corners = np.asarray(merged.vertices)
        bounds = np.array([[corners[faces[g]].reshape(-1, 3).min(0), corners[faces[g]].reshape(-1, 3).max(0)]
                           for g in closed]).reshape(-1, 2, 3)  # fmt: skip
        return merged, closed, bounds

    @cached_property
    def _part_meshes(self) -> dict:
        return {}

    def inside_closed(self, points) -> np.ndarray:
        """Whether each point lies inside a closed part of the mesh (:attr:`closed_parts`), by ray parity on that
        part alone (no orientation of the faces is assumed).

        points  : (P, 3) float64, world
        returns : (P,) bool
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        inside = np.zeros(points.shape[0], dtype=bool)
        if points.shape[0] == 0:
            return inside
        merged, closed, bounds = self.closed_parts
        if not closed:
            return inside
        step = max(1, (1 << 22) // len(closed))  # the (parts, points) box tests in blocks of about 4 M
        for a in range(0, points.shape[0], step):
            block = points[a : a + step]
            in_box = np.all((block[None] >= bounds[:, None, 0]) & (block[None] <= bounds[:, None, 1]), axis=2)
            for k in np.flatnonzero(in_box.any(axis=1)):
                candidate = np.flatnonzero(in_box[k] & ~inside[a : a + step])
                if candidate.size == 0:
                    continue
                part = self._part_meshes.get(k)
                if part is None:  # built on first need (a benign race between threads builds it twice)
                    part = self._part_meshes[k] = merged.submesh([closed[k]], append=True)
                inside[a + candidate] = part.contains(block[candidate])
        return inside

    def first_hits(self, origins, directions, threads: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The first surface each ray hits.

        origins    : (N, 3) float64, world
        directions : (N, 3) float64, world; any length: distances are in units of it (so a direction with unit
                     z in a camera frame gives z-depths)
        returns    : t (N,) float64, inf where nothing is hit; face (N,) int64, -1 where nothing is hit
        """
        origins = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        directions = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        n = origins.shape[0]
        o32 = self.normalized(origins)
        d32 = np.ascontiguousarray(directions / self.diameter, dtype=np.float32)
        embree = self._embree

        def run(a: int, b: int):
            out = embree.run(o32[a:b], d32[a:b], query="INTERSECT", output=1)
            return out["tfar"], out["primID"]

        parts = _over_pool(run, n, threads)
        face = np.concatenate([p[1] for p in parts]).astype(np.int64) if n else np.zeros(0, np.int64)
        t = np.concatenate([p[0] for p in parts]).astype(np.float64) if n else np.zeros(0)
        t[face < 0] = np.inf
        return t, face

    def normalized(self, points: np.ndarray) -> np.ndarray:
        """World points in the ray caster's frame: ``(P, 3) float64`` → ``(P, 3) float32``."""
        return np.ascontiguousarray(
            (np.asarray(points, dtype=np.float64) - self.center) / self.diameter, dtype=np.float32
        )

    def submit_normalized(self, origins32: np.ndarray, directions32: np.ndarray, tfar32: np.ndarray):
        """Start an occlusion query on the pool, split over every core; returns a function that waits for the
        ``(N,) bool`` answer. Lets the caller prepare the next batch while Embree works."""
        n = origins32.shape[0]
        embree = self._embree
        if n < _PARALLEL_MIN_RAYS:
            # A small batch: handing it to a pool thread costs more than casting it here.
            hit = embree.run(origins32, directions32, dists=tfar32, query="OCCLUDED") != -1 if n else np.zeros(0, bool)
            return lambda: hit
        parts = max(1, min(worker_count(), n // 4096))
        bounds = np.linspace(0, n, parts + 1).astype(int)
        futures = [
            thread_pool().submit(
                embree.run, origins32[a:b], directions32[a:b], dists=np.ascontiguousarray(tfar32[a:b]), query="OCCLUDED"
            )  # fmt: skip
            for a, b in zip(bounds[:-1], bounds[1:])
            if b > a
        ]
        return lambda: np.concatenate([f.result() for f in futures]) != -1 if futures else np.zeros(0, dtype=bool)

    def segment_rays(self, starts: np.ndarray, ends: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Normalised float32 rays for segments from ``starts`` to ``ends``, skipping the first epsilon.

        starts, ends : (N, 3) float64, world frame (starts are the landmarks)
        returns      : origins (N, 3) float32, directions (N, 3) float32, tfar (N,) float32
        """
        inv = 1.0 / self.diameter
        span = ends - starts
        length = np.sqrt(np.einsum("ij,ij->i", span, span))
        with np.errstate(divide="ignore", invalid="ignore"):
            skip = np.where(length > 0, self.surface_epsilon / length, 1.0)
        origins = (starts - self.center + span * skip[:, None]) * inv
        return (
            np.ascontiguousarray(origins, dtype=np.float32),
            np.ascontiguousarray(span * inv, dtype=np.float32),
            np.maximum(1.0 - skip, 0.0).astype(np.float32),
        )

    def occluded_segments(self, starts, ends, threads: int | None = None) -> np.ndarray:
        """Whether the segment from each start (a landmark) to its end (a camera, a light) hits the mesh.

        starts, ends : (N, 3) float64, world frame, metres
        returns      : (N,) bool
        """
        starts = np.asarray(starts, dtype=np.float64).reshape(-1, 3)
        ends = np.asarray(ends, dtype=np.float64).reshape(-1, 3)
        return self.run_normalized(*self.segment_rays(starts, ends), threads=threads)

    def occluded_rays(self, origins, directions, length: float | np.ndarray, threads: int | None = None) -> np.ndarray:
        """Whether the ray from each origin (a landmark) along its unit direction hits the mesh within ``length``.

        origins    : (N, 3) float64, world frame
        directions : (N, 3) or (3,) float64, unit
        length     : metres, scalar or (N,)
        returns    : (N,) bool
        """
        origins = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        directions = np.broadcast_to(np.asarray(directions, dtype=np.float64), origins.shape)
        return self.occluded_segments(origins, origins + directions * np.reshape(length, (-1, 1)), threads=threads)
