"""Poses, rotations, the pinhole camera and direction lattices.

Frames and units
----------------
- World frame: the frame of the landmark map, metres.
- Camera frame: the optical frame, x right, y down, z forward (COLMAP and OpenCV).
- ``T_cw`` maps world points into the camera frame, ``x_c = R_cw @ x_w + t_cw`` (COLMAP's ``cam_from_world``);
  ``T_wc`` is its inverse, the camera's pose in the world (ROS). The camera centre is ``C = -R_cwᵀ t_cw``.
- Quaternions are Hamilton, unit norm. Functions say their order in the name: ``_wxyz`` or ``_xyzw``.
- Angles are radians.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from lidia_core.errors import InvalidInput

#: A quaternion whose norm differs from 1 by more than this is refused rather than normalised.
QUATERNION_NORM_TOLERANCE = 1e-3


# ----------------------------------------------------------------------------------------------------------------
# Validation helpers shared by the core's entry points
# ----------------------------------------------------------------------------------------------------------------
def as_finite_array(value, field: str, shape: tuple[int | None, ...], dtype=np.float64) -> np.ndarray:
    """Convert ``value`` to a finite array of the given shape (``None`` = any length) or raise InvalidInput."""
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise InvalidInput(field, f"not a numeric array ({exc})") from None
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise InvalidInput(field, f"expected shape {want}, got {arr.shape}")
    if np.issubdtype(arr.dtype, np.floating) and not np.all(np.isfinite(arr)):
        raise InvalidInput(field, "contains NaN or infinite values")
    return arr


def unit_vector(value, field: str) -> np.ndarray:
    """A finite, non-zero 3-vector normalised to unit length; ``(3,) float64``."""
    vec = as_finite_array(value, field, (3,))
    norm = float(np.linalg.norm(vec))
    if not norm > 1e-12:
        raise InvalidInput(field, "zero-length direction")
    return vec / norm


def read_only(arr: np.ndarray | None) -> np.ndarray | None:
    """``arr`` itself if it is read-only, else a read-only view of it (no copy). The compiled kernels take
    their inputs read-only: numba compiles a kernel once per argument type, and writability is part of it."""
    if arr is None or not arr.flags.writeable:
        return arr
    view = arr.view()
    view.setflags(write=False)
    return view


def frozen(arr: np.ndarray) -> np.ndarray:
    """A read-only, C-contiguous copy, for arrays held by frozen dataclasses."""
    out = np.array(arr, copy=True, order="C")
    out.setflags(write=False)
    return out


# ----------------------------------------------------------------------------------------------------------------
# Camera
# ----------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Camera:
    """A pinhole camera without distortion.

    Pixel coordinates follow COLMAP: the image spans the continuous domain ``[0, width] × [0, height]`` and
    ``u = fx·x/z + cx``, ``v = fy·y/z + cy``. A point is in the field of view when its depth is positive and its
    projection lies in that closed domain.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @cached_property
    def intrinsics(self) -> np.ndarray:
        """``(fx, fy, cx, cy, width, height)``, ``(6,) float64``, read-only."""
        return frozen(np.array([self.fx, self.fy, self.cx, self.cy, self.width, self.height], dtype=np.float64))

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
                raise InvalidInput(f"camera.{name}", f"not a number: {value!r}")
            if not np.isfinite(value):
                raise InvalidInput(f"camera.{name}", "not finite")
            object.__setattr__(self, name, float(value))
        for name in ("fx", "fy"):
            if getattr(self, name) <= 0:
                raise InvalidInput(f"camera.{name}", f"focal length must be positive, got {getattr(self, name)}")
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise InvalidInput(f"camera.{name}", f"image size must be a positive integer, got {value!r}")
            object.__setattr__(self, name, int(value))

    @classmethod
    def from_K(cls, K, width: int, height: int) -> Camera:
        """From a 3 × 3 calibration matrix ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` (skew must be 0)."""
        K = as_finite_array(K, "K", (3, 3))
        if abs(K[0, 1]) > 1e-9 * abs(K[0, 0]) or np.any(K[2] != (0.0, 0.0, 1.0)) or K[1, 0] != 0:
            raise InvalidInput("K", "expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]")
        return cls(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], width=width, height=height)

    def scaled(self, factor: float) -> Camera:
        """The same camera at ``factor`` times its resolution: focal lengths, principal point and image size times
        ``factor`` (pixel edges map to pixel edges, as pixel (i, j) spans ``[i, i+1] × [j, j+1]``), so that a point
        projects to ``factor`` times its pixel coordinates. The scaled size must be whole pixels."""
        width, height = self.width * factor, self.height * factor
        if not (np.isfinite(factor) and factor > 0 and width == round(width) and height == round(height)):
            raise InvalidInput("factor", f"{factor!r} does not give a whole number of pixels from "
                                         f"{self.width} × {self.height}")  # fmt: skip
        return Camera(fx=self.fx * factor, fy=self.fy * factor, cx=self.cx * factor, cy=self.cy * factor,
                      width=int(round(width)), height=int(round(height)))  # fmt: skip

    @property
    def K(self) -> np.ndarray:
        """The calibration matrix, ``(3, 3) float64``."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, points_c: np.ndarray) -> np.ndarray:
        """Pixel coordinates of camera-frame points.

        points_c : (..., 3) float64, camera frame
        returns  : (..., 2) float64 (u, v); meaningless where z <= 0
        """
        z = points_c[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.stack(
                [self.fx * points_c[..., 0] / z + self.cx, self.fy * points_c[..., 1] / z + self.cy], axis=-1
            )

    def to_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width, "height": self.height}


# ----------------------------------------------------------------------------------------------------------------
# Rotations and poses
# ----------------------------------------------------------------------------------------------------------------
def unit_quaternions(q: np.ndarray, field: str = "quaternion", row_field: Callable[[int], str] | None = None):
    """The one rule for quaternions, wherever they come from: a norm within ``QUATERNION_NORM_TOLERANCE`` of 1 is
    normalised, any other refused (InvalidInput naming ``field``, or ``row_field(i)`` of the first bad row i).

    q       : (..., 4) float64
    returns : (..., 4) float64, unit
    """
    norms = np.linalg.norm(q, axis=-1, keepdims=True)
    off = np.abs(norms[..., 0] - 1.0).reshape(-1)
    bad = np.flatnonzero(off > QUATERNION_NORM_TOLERANCE)
    if bad.size:
        where = row_field(int(bad[0])) if row_field is not None else field
        raise InvalidInput(where, f"quaternion norm {float(norms.reshape(-1)[bad[0]]):.6g} is off 1 by more than "
                                  f"{QUATERNION_NORM_TOLERANCE}")  # fmt: skip
    return q / norms


def quat_wxyz_to_matrix(q_wxyz, row_field: Callable[[int], str] | None = None) -> np.ndarray:
    """Rotation matrices from unit quaternions ordered (w, x, y, z) (SciPy's ``Rotation``).

    q_wxyz    : (..., 4) float64; norms within 1e-3 of 1 are normalised, others refused (:func:`unit_quaternions`)
    row_field : names the row of a refused quaternion in the error
    returns   : (..., 3, 3) float64
    """
    q = np.asarray(q_wxyz, dtype=np.float64)
    if q.shape[-1:] != (4,) or not np.all(np.isfinite(q)):
        raise InvalidInput("quaternion", f"expected finite (..., 4), got shape {q.shape}")
    q = unit_quaternions(q, "quaternion", row_field)
    flat = q.reshape(-1, 4)
    if flat.shape[0] == 0:
        return np.zeros(q.shape[:-1] + (3, 3))
    from scipy.spatial.transform import Rotation  # loaded on first use: a third of a second to import

    return Rotation.from_quat(flat, scalar_first=True).as_matrix().reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat_wxyz(R) -> np.ndarray:
    """Unit quaternions (w, x, y, z) with w >= 0 of rotation matrices (SciPy's ``Rotation``, canonical sign).

    R       : (..., 3, 3) float64
    returns : (..., 4) float64
    """
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    if m.shape[0] == 0:
        return np.zeros(R.shape[:-2] + (4,))
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(m).as_quat(canonical=True, scalar_first=True)
    return q.reshape(R.shape[:-2] + (4,))


def pose_matrix(R, t) -> np.ndarray:
    """Homogeneous 4 × 4 transforms from rotations ``(..., 3, 3)`` and translations ``(..., 3)``."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_pose(T) -> np.ndarray:
    """Inverse of rigid transforms; ``(..., 4, 4) float64`` to the same shape (``T_wc`` ↔ ``T_cw``)."""
    T = np.asarray(T, dtype=np.float64)
    R_inv = np.swapaxes(T[..., :3, :3], -1, -2)
    return pose_matrix(R_inv, -np.einsum("...ij,...j->...i", R_inv, T[..., :3, 3]))


#: How far a pose's rotation block may be from orthonormal with determinant +1 (``|R·Rᵀ − I|``, ``|det R − 1|``).
RIGIDITY_TOLERANCE = 1e-6

_POSE_DEFECTS = {
    1: "last row of a pose must be [0, 0, 0, 1]",
    2: "rotation block is not orthonormal with determinant +1",
    3: "contains NaN or infinite values",
}


def validate_poses_T_cw(T_cw, field: str = "poses", row_field: Callable[[int], str] | None = None) -> np.ndarray:
    """Check a batch of world-to-camera transforms and return it as ``(B, 4, 4) float64``: the one rule for the
    rigidity of poses, wherever they come from.

    Accepts ``(4, 4)`` or ``(B, 4, 4)``. The rotation block must be orthonormal with determinant +1 (within
    ``RIGIDITY_TOLERANCE``) and the last row ``[0, 0, 0, 1]``. The result is C-contiguous and writable (a copy
    where the input is not). A defect names ``field`` (``field[i]`` for a rotation), or ``row_field(i)`` of the
    first bad pose i when given.
    """
    try:
        T = np.asarray(T_cw, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInput(field, f"not a numeric array ({exc})") from None
    if T.ndim not in (2, 3) or T.shape[-2:] != (4, 4):
        want = "(N, 4, 4)" if T.ndim == 3 else "(4, 4)"
        raise InvalidInput(field, f"expected shape {want}, got {T.shape}")
    T = T.reshape(-1, 4, 4)
    if not (T.flags.c_contiguous and T.flags.writeable):
        T = np.array(T, order="C")  # one memory layout for the compiled kernels (one compiled version)
    if T.shape[0] == 0:
        return T
    from lidia_core.kernels import first_bad_pose  # numba: loaded when a pose is first checked

    bad, defect = first_bad_pose(T, RIGIDITY_TOLERANCE)
    if defect:
        where = row_field(int(bad)) if row_field is not None else (f"{field}[{bad}]" if defect == 2 else field)
        raise InvalidInput(where, _POSE_DEFECTS[defect])
    return T


def camera_centers(T_cw: np.ndarray) -> np.ndarray:
    """Camera centres in the world, ``C = -R_cwᵀ t_cw``; ``(B, 4, 4)`` to ``(B, 3) float64``."""
    return -np.einsum("bji,bj->bi", T_cw[:, :3, :3], T_cw[:, :3, 3])


# ----------------------------------------------------------------------------------------------------------------
# Looking along directions
# ----------------------------------------------------------------------------------------------------------------
#: The world's "up" used to fix a camera's roll: image up (-y of the camera) points as close to it as it can.
WORLD_UP = np.array([0.0, 0.0, 1.0])
#: Used instead of WORLD_UP when the viewing direction is (anti)parallel to it.
WORLD_UP_FALLBACK = np.array([0.0, 1.0, 0.0])


def look_rotations(directions, rolls=None) -> np.ndarray:
    """World-to-camera rotations of cameras looking along ``directions``.

    Roll convention: at roll 0 the image's up (the camera's -y) is the projection of world +z onto the image
    plane, so the horizon is level; when a direction is within 1e-6 rad of ±z, world +y takes the place of +z.
    A roll ρ turns the camera by ρ about its optical axis: the new x axis is ``cos ρ·x + sin ρ·y``.

    directions : (N, 3) float64, unit or not (normalised here), world frame
    rolls      : (N,) float64 radians, or None for 0
    returns    : (N, 3, 3) float64, rows are the camera's x, y, z axes in the world (R_cw)
    """
    f = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    norms = np.linalg.norm(f, axis=1)
    bad = np.flatnonzero(~(np.isfinite(norms) & (norms >= 1e-12)))
    if bad.size:
        raise InvalidInput(
            "directions", f"{bad.size} viewing directions of zero length or not finite (the first: {bad[0]})"
        )
    f = f / norms[:, None]
    up = np.broadcast_to(WORLD_UP, f.shape).copy()
    near_pole = np.linalg.norm(np.cross(f, up), axis=1) < 1e-6
    up[near_pole] = WORLD_UP_FALLBACK
    down = -(up - np.sum(up * f, axis=1, keepdims=True) * f)
    down /= np.linalg.norm(down, axis=1, keepdims=True)
    right = np.cross(down, f)
    if rolls is not None:
        rolls = np.broadcast_to(np.asarray(rolls, dtype=np.float64), (f.shape[0],))
        c, s = np.cos(rolls)[:, None], np.sin(rolls)[:, None]
        right, down = c * right + s * down, -s * right + c * down
    return np.stack([right, down, f], axis=1)


def look_poses_T_cw(position, directions, rolls=None) -> np.ndarray:
    """World-to-camera poses of cameras at one ``position (3,)`` looking along ``directions (N, 3)``.

    returns : (N, 4, 4) float64 T_cw, with the roll convention of :func:`look_rotations`
    """
    position = np.asarray(position, dtype=np.float64)
    R = look_rotations(directions, rolls)
    return pose_matrix(R, -R @ position)


def look_at_T_cw(positions, target) -> np.ndarray:
    """Poses of cameras at ``positions (B, 3)`` pointing at ``target (3,)``; ``(B, 4, 4) float64`` T_cw."""
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    offsets = np.asarray(target, dtype=np.float64) - positions
    norms = np.linalg.norm(offsets, axis=1)
    bad = np.flatnonzero(~(np.isfinite(norms) & (norms >= 1e-12)))
    if bad.size:
        raise InvalidInput("target", f"the target coincides with camera position {bad[0]} (or is not finite)")
    R = look_rotations(offsets)
    return pose_matrix(R, -np.einsum("bij,bj->bi", R, positions))


def fibonacci_sphere(n: int) -> np.ndarray:
    """``n`` nearly uniform unit vectors on the sphere (the Fibonacci lattice); ``(n, 3) float64``.

    Point i has z = 1 - (2i + 1)/n and azimuth i·π(3 - √5).
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise InvalidInput("n_directions", f"must be a positive integer, got {n!r}")
    i = np.arange(n, dtype=np.float64)
    z = 1.0 - (2.0 * i + 1.0) / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
