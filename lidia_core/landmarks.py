"""The landmark map: 3D points in the world frame (metres), their ids and the bearing noise."""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from lidia_core.errors import InvalidInput
from lidia_core.geometry import as_finite_array, frozen


@dataclass(frozen=True, eq=False)
class LandmarkMap:
    """A sparse landmark map.

    points : (L, 3) float64, world frame, metres; L >= 1, all finite
    ids    : (L,) int64, unique; defaults to 0 … L-1
    sigma  : bearing noise standard deviation in radians (at least ``SIGMA_MIN``), the σ of the paper's eq. (14)
    """

    points: np.ndarray
    ids: np.ndarray | None = None
    sigma: float = 1.0
    checksum: str = field(init=False)
    #: Per-map cache of values derived from the points (for a given scene, say), filled through :meth:`cached`.
    derived: dict = field(init=False, repr=False)

    def __post_init__(self) -> None:
        points = as_finite_array(self.points, "landmarks.points", (None, 3))
        if points.shape[0] == 0:
            raise InvalidInput("landmarks.points", "the map has no landmarks")
        if self.ids is None:
            ids = np.arange(points.shape[0], dtype=np.int64)
        else:
            raw = np.asarray(self.ids)
            if raw.shape != (points.shape[0],):
                raise InvalidInput("landmarks.ids", f"expected shape ({points.shape[0]},), got {raw.shape}")
            if not np.issubdtype(raw.dtype, np.integer):
                if not (
                    np.issubdtype(raw.dtype, np.floating) and np.all(np.isfinite(raw)) and np.all(raw == np.round(raw))
                ):
                    raise InvalidInput("landmarks.ids", "ids must be integers")
            limit = float(np.iinfo(np.int64).max)
            if raw.size and (
                (np.issubdtype(raw.dtype, np.unsignedinteger) and int(raw.max()) > np.iinfo(np.int64).max)
                or (np.issubdtype(raw.dtype, np.floating) and not np.all(np.abs(raw) < limit))
            ):
                raise InvalidInput("landmarks.ids", "ids must fit in a signed 64-bit integer")
            ids = raw.astype(np.int64)
            if np.unique(ids).size != ids.size:
                raise InvalidInput("landmarks.ids", "ids must be unique")
        sigma = self.sigma
        if isinstance(sigma, bool) or not isinstance(sigma, (int, float, np.floating, np.integer)):
            raise InvalidInput("landmarks.sigma", f"not a number: {sigma!r}")
        if not (np.isfinite(sigma) and sigma >= SIGMA_MIN):
            raise InvalidInput(
                "landmarks.sigma",
                f"must be a finite number of radians of at least {SIGMA_MIN:g}, got {sigma} (below, the information"
                " σ⁻² overflows and the log-determinant and eigenvalues are undefined)",
            )
        object.__setattr__(self, "points", frozen(points))
        object.__setattr__(self, "ids", frozen(ids))
        object.__setattr__(self, "sigma", float(sigma))
        h = hashlib.sha256()
        h.update(b"lidia.LandmarkMap.v1")
        h.update(np.ascontiguousarray(self.points, dtype="<f8").tobytes())
        h.update(np.ascontiguousarray(self.ids, dtype="<i8").tobytes())
        h.update(np.float64(self.sigma).astype("<f8").tobytes())
        object.__setattr__(self, "checksum", h.hexdigest())
        object.__setattr__(self, "derived", {})

    @classmethod
    def _trusted(cls, points: np.ndarray, ids: np.ndarray, sigma: float, checksum: str) -> LandmarkMap:
        """A map from arrays already checked (read-only, finite, unique ids): no validation, no hashing."""
        landmarks = object.__new__(cls)
        for name, value in (("points", points), ("ids", ids), ("sigma", sigma), ("checksum", checksum)):
            object.__setattr__(landmarks, name, value)
        object.__setattr__(landmarks, "derived", {})
        return landmarks

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def __getstate__(self) -> dict:
        """Pickled (and deep-copied) without :attr:`derived`: caches are rebuilt where the copy is used."""
        state = dict(self.__dict__)
        state["derived"] = {}
        return state

    def __setstate__(self, state: dict) -> None:
        for name, value in state.items():
            object.__setattr__(self, name, value)

    # Derived values are kept through ``cached``, not ``functools.cached_property``: on Python 3.11 the latter
    # holds one lock per property for all maps, so a large map's first computation would stall every other's.
    @property
    def points_checksum(self) -> str:
        """Hash of the points alone: what illumination masks depend on (not ids, not σ)."""
        return self.cached(
            "points_checksum",
            lambda: hashlib.sha256(np.ascontiguousarray(self.points, dtype="<f8").tobytes()).hexdigest(),
        )

    @property
    def bounds(self) -> np.ndarray:
        """Axis-aligned bounding box of the points, ``[[xmin, ymin, zmin], [xmax, ymax, zmax]]``, ``(2, 3) float64``."""
        return self.cached("bounds", lambda: frozen(np.stack([self.points.min(axis=0), self.points.max(axis=0)])))

    @property
    def sq_norms(self) -> np.ndarray:
        """‖X‖² of each point, ``(L,) float64``."""
        return self.cached("sq_norms", lambda: frozen(np.einsum("ij,ij->i", self.points, self.points)))

    @property
    def spatial_order(self) -> np.ndarray:
        """A permutation of the landmarks along a Z-order (Morton) curve over their bounding cube, ``(L,) int64``,
        read-only: landmarks near one another in space come near one another in it (ties keep map order).

        Rays cast from consecutive landmarks are then coherent: Embree answers a pose's occlusion rays in this
        order 1.2–1.5× faster than in an arbitrary one (``bench/bench_score.py``), with the same answers.
        """
        return self.cached("spatial_order", lambda: frozen(np.argsort(morton_codes(self.points), kind="stable")))

    @property
    def spatially_ordered(self) -> LandmarkMap:
        """This map with its landmarks (points and ids) in :attr:`spatial_order`; ``self`` if already so. Its
        ``checksum`` is this map's with ``:spatial`` appended (it is a view of the same map)."""
        ordered = self.cached("spatially_ordered", self._ordered_copy)
        return self if ordered is _ALREADY_ORDERED else ordered

    def _ordered_copy(self):
        order = self.spatial_order
        if np.array_equal(order, np.arange(order.size)):
            return _ALREADY_ORDERED
        return LandmarkMap._trusted(frozen(self.points[order]), frozen(self.ids[order]), self.sigma,
                                    f"{self.checksum}:spatial")  # fmt: skip

    @property
    def nbytes(self) -> int:
        """Approximate memory of the map once scored against a mesh: its points and ids, its spatially ordered copy
        (points, ids, ‖X‖², float32 normalised points) and the permutation: about 92 bytes a landmark."""
        return len(self) * (2 * (24 + 8) + 8 + 12 + 8)

    def cached(self, key, compute: Callable[[], object]):
        """``derived[key]``, computed by ``compute()`` the first time (concurrent first callers may both compute;
        one result is kept)."""
        value = self.derived.get(key)
        if value is None:
            value = self.derived.setdefault(key, compute())
        return value

    def kept(self, name: str, key, anchors: tuple, compute: Callable[[], object], keep: int):
        """``compute()`` kept with the map for the last ``keep`` keys under ``name``: what scoring derives from
        arrays a caller passes again and again (a cache's masks, a stored map's normals). ``key`` holds the ids of
        ``anchors``; a hit needs the very same objects, which are kept alive with their entry, so an id cannot be
        reused by another array while its entry lives."""
        store = self.cached(name, dict)
        with _KEPT_LOCK:
            hit = store.get(key)
        if hit is not None and all(a is b for a, b in zip(hit[0], anchors)):
            return hit[1]
        value = compute()
        with _KEPT_LOCK:
            while len(store) >= keep:
                store.pop(next(iter(store)))
            store[key] = (anchors, value)
        return value


_KEPT_LOCK = threading.Lock()

#: Smallest bearing noise a map may have, radians: far below any camera's (a pixel of a 10,000 px focal length is
#: 1e-4 rad), and far enough above the point where σ⁻²/d² overflows float64.
SIGMA_MIN = 1e-12

#: What :attr:`LandmarkMap.spatially_ordered` keeps for a map already in spatial order (not the map itself: no
#: reference cycle).
_ALREADY_ORDERED = object()

#: Bits per axis of :func:`morton_codes` (3 × 21 = 63 bits in a uint64).
MORTON_BITS = 21


def _spread_bits(x: np.ndarray) -> np.ndarray:
    """Bits 0…20 of each uint64 moved to bits 0, 3, 6, …, 60."""
    x = x & np.uint64(0x1FFFFF)
    for shift, mask in ((32, 0x1F00000000FFFF), (16, 0x1F0000FF0000FF), (8, 0x100F00F00F00F00F),
                        (4, 0x10C30C30C30C30C3), (2, 0x1249249249249249)):  # fmt: skip
        x = (x | (x << np.uint64(shift))) & np.uint64(mask)
    return x


def morton_codes(points: np.ndarray) -> np.ndarray:
    """Z-order (Morton) codes of points quantised on a 2²¹-cell grid over their bounding cube.

    points  : (L, 3) float64, finite
    returns : (L,) uint64; bits 3k, 3k + 1, 3k + 2 hold bit k of the x, y, z cell indices
    """
    top = (1 << MORTON_BITS) - 1
    with np.errstate(invalid="ignore", over="ignore"):
        span = points - points.min(axis=0)  # inf for spans beyond 1.8e308: those land in the last cell
        extent = float(np.max(span))
        unit = span / extent if extent > 0 else np.zeros_like(span)  # in [0, 1] (a subnormal extent included)
    cells = np.clip(np.floor(np.nan_to_num(unit, nan=1.0) * top), 0, top).astype(np.uint64)
    return (
        _spread_bits(cells[:, 0])
        | (_spread_bits(cells[:, 1]) << np.uint64(1))
        | (_spread_bits(cells[:, 2]) << np.uint64(2))
    )
