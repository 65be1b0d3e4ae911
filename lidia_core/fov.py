"""P_FoV of eq. (20): which landmarks lie in each pose's field of view.

Frames and units: poses are world-to-camera ``T_cw`` (B, 4, 4) float64; world frame, metres. The field of view is
tested as four half-spaces ``n·(X − C) ≥ 0`` whose normals are rows of ``K·R_cw`` (no division, exact at the image
border); :func:`fov_mask` uses the very arithmetic of the scoring kernels, so the two agree on border points.
"""

from __future__ import annotations

import numpy as np

from lidia_core import kernels
from lidia_core.geometry import Camera, read_only


def fov_normals(T_cw: np.ndarray, camera: Camera) -> np.ndarray:
    """Normals of the four half-spaces bounding each pose's field of view, in world axes.

    A world point X is in P_FoV exactly when ``n_k · (X − C) >= 0`` for k = 0…3 and X ≠ C: the rows are
    u >= 0, u <= W, v >= 0, v <= H (multiplied through by the depth z), and the first two imply z > 0 (W > 0).

    T_cw    : (B, 4, 4) float64
    returns : (B, 4, 3) float64
    """
    R = T_cw[:, :3, :3]
    r1, r2, r3 = R[:, 0], R[:, 1], R[:, 2]
    return np.stack(
        [
            camera.fx * r1 + camera.cx * r3,
            (camera.width - camera.cx) * r3 - camera.fx * r1,
            camera.fy * r2 + camera.cy * r3,
            (camera.height - camera.cy) * r3 - camera.fy * r2,
        ],
        axis=1,
    )


def _min_over_planes(S: np.ndarray) -> np.ndarray:
    """Element-wise minimum of ``S[0..3]``; S : (4, B, L) → (B, L)."""
    m = np.minimum(S[0], S[1])
    np.minimum(m, S[2], out=m)
    np.minimum(m, S[3], out=m)
    return m


def fov_mask(points: np.ndarray, T_cw: np.ndarray, camera: Camera) -> np.ndarray:
    """P_FoV of eq. (20) for each pose, in float64, with the very arithmetic :func:`score` uses
    (:func:`lidia_core.kernels.fov_mask`), so the two agree on points on the image border.

    points  : (L, 3) float64, world
    T_cw    : (B, 4, 4) float64
    returns : (B, L) bool; a landmark at the camera centre itself counts as inside (callers drop those with
              d² < ``kernels.MIN_SQ_DISTANCE``)
    """
    # read-only views: one compiled version of the kernel, whoever owns the arrays
    points = read_only(np.ascontiguousarray(points, dtype=np.float64))
    T_cw = read_only(np.ascontiguousarray(T_cw, dtype=np.float64))
    out = np.empty((T_cw.shape[0], points.shape[0]), dtype=bool)
    kernels.fov_mask(points, T_cw, camera.intrinsics, out)
    return out


def fov_mask_relative32(offsets32: np.ndarray, T_cw: np.ndarray, camera: Camera) -> np.ndarray:
    """P_FoV for poses sharing one camera centre, in float32: the fast path of orientation sweeps.

    offsets32 : (L, 3) float32, X − C for the common centre C
    returns   : (B, L) bool; may differ from :func:`fov_mask` only within ~1e-6 rad of the image border
    """
    normals = np.ascontiguousarray(fov_normals(T_cw, camera).transpose(1, 0, 2), dtype=np.float32).reshape(-1, 3)
    S = (normals @ offsets32.T).reshape(4, T_cw.shape[0], offsets32.shape[0])
    return _min_over_planes(S) >= 0

