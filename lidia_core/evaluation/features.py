"""Features of rendered images: SIFT keypoints (OpenCV), back-projection with the rendered depth, matching.

Pixel convention: OpenCV puts pixel centres at integers, COLMAP (and this project) at half-integers; keypoints are
converted to this project's convention (``u = x_opencv + 0.5``) as soon as they are detected.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lidia_core.geometry import Camera


@dataclass(frozen=True, eq=False)
class Features:
    """uv : (K, 2) float64 keypoints in pixels (this project's convention); descriptors : (K, 128) float32."""

    uv: np.ndarray
    descriptors: np.ndarray

    def __len__(self) -> int:
        return int(self.uv.shape[0])


def detect(image: np.ndarray, n_features: int = 2000) -> Features:
    """SIFT keypoints and descriptors of an 8-bit image."""
    import cv2

    sift = cv2.SIFT_create(nfeatures=n_features)
    keypoints, descriptors = sift.detectAndCompute(image, None)
    if not keypoints:
        return Features(np.zeros((0, 2)), np.zeros((0, 128), np.float32))
    uv = np.array([kp.pt for kp in keypoints], dtype=np.float64) + 0.5
    return Features(uv, np.asarray(descriptors, dtype=np.float32))


def back_project(uv: np.ndarray, depth: np.ndarray, camera: Camera, T_cw: np.ndarray, max_step: float = 0.03):
    """World points under keypoints, from the z-depth image; keypoints on the background or on a depth edge
    (the 3 × 3 neighbourhood's depth varies by more than ``max_step`` of the depth) give no point.

    uv      : (K, 2) float64 pixels; depth : (H, W) float64 z-depths, inf on the background
    returns : points (K, 3) float64 world (NaN where none), valid (K,) bool
    """
    H, W = depth.shape
    col = np.clip(np.floor(uv[:, 0]).astype(int), 0, W - 1)
    row = np.clip(np.floor(uv[:, 1]).astype(int), 0, H - 1)
    padded = np.pad(depth, 1, mode="edge")
    window = np.stack([padded[row + 1 + dr, col + 1 + dc] for dr in (-1, 0, 1) for dc in (-1, 0, 1)], axis=1)
    z = depth[row, col]
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(window).all(axis=1) & ((window.max(axis=1) - window.min(axis=1)) <= max_step * z)
    z = np.where(valid, z, 0.0)
    x_c = np.stack([(uv[:, 0] - camera.cx) / camera.fx * z, (uv[:, 1] - camera.cy) / camera.fy * z, z], axis=1)
    R_wc = T_cw[:3, :3].T
    points = (x_c - T_cw[:3, 3]) @ R_wc.T
    points[~valid] = np.nan
    return points, valid


def ratio_matches(query: Features, reference: Features, ratio: float = 0.8) -> np.ndarray:
    """Lowe's ratio test on nearest neighbours; returns (M, 2) int64 index pairs (query, reference)."""
    import cv2

    if len(query) < 2 or len(reference) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(query.descriptors, reference.descriptors, k=2)
    pairs = [(m.queryIdx, m.trainIdx) for m, n in (p for p in knn if len(p) == 2) if m.distance < ratio * n.distance]
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def epipolar_inliers(uv_query: np.ndarray, uv_reference: np.ndarray, threshold_px: float, seed: int) -> np.ndarray:
    """Eq. (2): matches consistent with a fundamental matrix found by RANSAC; (M,) bool."""
    import cv2

    if uv_query.shape[0] < 8:
        return np.zeros(uv_query.shape[0], dtype=bool)
    cv2.setRNGSeed(seed)
    _, mask = cv2.findFundamentalMat(uv_query, uv_reference, cv2.FM_RANSAC, threshold_px, 0.999, 5000)
    if mask is None:
        return np.zeros(uv_query.shape[0], dtype=bool)
    return mask.ravel().astype(bool)
