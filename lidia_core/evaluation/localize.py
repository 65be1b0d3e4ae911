"""Localizing a rendered query image against the map, and the landmark sets of eq. (29)–(30) and (8)–(9).

Pipeline (paper §III): SIFT on the query; ratio-test matches to reference images and fundamental-matrix RANSAC
(eq. 2); 2D–3D correspondences through the references' landmarks (eq. 3–4); PnP with RANSAC and a
Levenberg–Marquardt refinement on the inliers (OpenCV). References are, for the *database range*, the database
images nearest in viewpoint; for the *closer range*, images rendered under the query's light from nearby
viewpoints, whose keypoints are tied to landmarks through the rendered depth (ground truth), as in the paper.

Sets, all evaluated at the ground-truth pose T and restricted to the geometrically visible landmarks:
P_det (29) landmarks projecting within ε_PnP of a detected keypoint; P_match (30) within ε_PnP of a query keypoint
kept by the epipolar test; P_inlier = P* (8–9) the landmarks of the PnP inliers. Q(P) sums the trace of the
per-landmark FIM (eq. 14) at the ground-truth pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lidia_core.evaluation.features import Features, back_project, detect, epipolar_inliers, ratio_matches
from lidia_core.evaluation.mapping import FeatureMap
from lidia_core.evaluation.render import RenderParams, render
from lidia_core.geometry import Camera, look_at_T_cw
from lidia_core.information import pair_trace
from lidia_core.raycast import Scene


@dataclass(frozen=True)
class LocalizeParams:
    ratio: float = 0.8
    epipolar_px: float = 2.0
    pnp_px: float = 2.0
    pnp_iterations: int = 3000
    min_inliers: int = 8
    n_references: int = 4
    reference_offset: float = 0.08
    n_features: int = 2000


@dataclass(frozen=True, eq=False)
class Reference:
    """A reference image's pose, features and each keypoint's landmark index (-1: none)."""

    T_cw: np.ndarray
    features: Features
    landmark_idx: np.ndarray


@dataclass(frozen=True, eq=False)
class Localization:
    success: bool
    T_cw: np.ndarray | None
    det_idx: np.ndarray
    match_idx: np.ndarray
    inlier_idx: np.ndarray
    n_keypoints: int
    n_correspondences: int
    translation_error: float
    rotation_error_deg: float


def _center(T: np.ndarray) -> np.ndarray:
    return -T[:3, :3].T @ T[:3, 3]


def database_references(feature_map: FeatureMap, T_cw: np.ndarray, n: int) -> list[Reference]:
    """The ``n`` database images nearest in viewpoint: closest camera centres, ties by viewing direction."""
    C = _center(T_cw)
    forward = T_cw[2, :3]
    scores = [
        np.linalg.norm(_center(im.T_cw) - C) * (2.0 - float(im.T_cw[2, :3] @ forward)) for im in feature_map.images
    ]
    order = np.argsort(scores, kind="stable")[:n]
    return [
        Reference(feature_map.images[i].T_cw, feature_map.images[i].features, feature_map.images[i].landmark_idx)
        for i in order
    ]


def nearby_references(
    scene: Scene, camera: Camera, T_cw: np.ndarray, lights, feature_map: FeatureMap,
    params: LocalizeParams, render_params: RenderParams, rng: np.random.Generator,
) -> list[Reference]:  # fmt: skip
    """References rendered under the query's light from random nearby viewpoints looking at the same spot;
    their keypoints are tied to landmarks through the rendered depth."""
    from scipy.spatial import cKDTree

    C = _center(T_cw)
    forward = T_cw[2, :3]
    t, _ = scene.first_hits(C[None], forward[None])
    distance = float(t[0]) if np.isfinite(t[0]) else 0.5 * scene.diameter
    target = C + forward * distance
    tree = cKDTree(feature_map.points)
    refs = []
    for k in range(params.n_references):
        offset = rng.normal(size=3)
        offset -= (offset @ forward) * forward
        offset *= params.reference_offset * distance / max(np.linalg.norm(offset), 1e-12)
        T_ref = look_at_T_cw((C + offset)[None], target)[0]
        shot = render(
            scene,
            camera,
            T_ref,
            lights,
            RenderParams(**{**render_params.__dict__, "seed": render_params.seed + 101 + k}),
        )
        features = detect(shot.image, params.n_features)
        xyz, valid = back_project(features.uv, shot.depth, camera, T_ref)
        idx = np.full(len(features), -1, dtype=np.int64)
        if valid.any():
            # Ground truth ties a keypoint to the landmark it sits on: the nearest landmark within the map's merge
            # radius (in pixels at the keypoint's depth).
            where = np.flatnonzero(valid)
            depth = np.linalg.norm(xyz[where] - _center(T_ref), axis=1)
            dist, nearest = tree.query(xyz[where])
            ok = dist <= feature_map.merge_px * depth / min(camera.fx, camera.fy)
            idx[where[ok]] = nearest[ok]
        refs.append(Reference(T_ref, features, idx))
    return refs


def _projections(points: np.ndarray, T_cw: np.ndarray, camera: Camera) -> np.ndarray:
    x_c = points @ T_cw[:3, :3].T + T_cw[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.stack(
            [camera.fx * x_c[:, 0] / x_c[:, 2] + camera.cx, camera.fy * x_c[:, 1] / x_c[:, 2] + camera.cy], 1
        )


def near_keypoints(
    points: np.ndarray, visible: np.ndarray, T_cw: np.ndarray, camera: Camera, uv: np.ndarray, radius: float
) -> np.ndarray:
    """Indices of visible landmarks whose projection lies within ``radius`` px of some keypoint (eq. 29–30)."""
    from scipy.spatial import cKDTree

    idx = np.flatnonzero(visible)
    if idx.size == 0 or uv.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    dist, _ = cKDTree(uv).query(_projections(points[idx], T_cw, camera), distance_upper_bound=radius)
    return idx[np.isfinite(dist)]


def pose_errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """Camera-centre distance (m) and rotation angle (degrees) between two world-to-camera poses."""
    dR = T_est[:3, :3] @ T_true[:3, :3].T
    angle = np.degrees(np.arccos(np.clip((np.trace(dR) - 1.0) / 2.0, -1.0, 1.0)))
    return float(np.linalg.norm(_center(T_est) - _center(T_true))), float(angle)


def localize(
    query_image: np.ndarray, T_true: np.ndarray, camera: Camera, landmarks: np.ndarray, visible: np.ndarray,
    references: list[Reference], params: LocalizeParams, seed: int,
) -> Localization:  # fmt: skip
    """Run the pipeline on one query image; ``visible`` (L,) is P_geo at the true pose."""
    query = detect(query_image, params.n_features)
    det_idx = near_keypoints(landmarks, visible, T_true, camera, query.uv, params.pnp_px)
    matched_query: list[np.ndarray] = []
    corr: dict[int, int] = {}
    for r, ref in enumerate(references):
        pairs = ratio_matches(query, ref.features, params.ratio)
        if pairs.shape[0] == 0:
            continue
        keep = epipolar_inliers(query.uv[pairs[:, 0]], ref.features.uv[pairs[:, 1]], params.epipolar_px, seed + r)
        pairs = pairs[keep]
        matched_query.append(pairs[:, 0])
        for q, k in pairs:
            lm = int(ref.landmark_idx[k])
            if lm >= 0:
                corr.setdefault(int(q), lm)
    matched = np.unique(np.concatenate(matched_query)) if matched_query else np.zeros(0, np.int64)
    match_idx = near_keypoints(landmarks, visible, T_true, camera, query.uv[matched], params.pnp_px)
    failure = Localization(
        False, None, det_idx, match_idx, np.zeros(0, np.int64), len(query), len(corr), np.inf, np.inf
    )
    if len(corr) < max(params.min_inliers, 6):
        return failure
    q_idx = np.fromiter(corr.keys(), dtype=np.int64)
    lm_idx = np.fromiter(corr.values(), dtype=np.int64)
    T_est, inliers = absolute_pose(query.uv[q_idx], landmarks[lm_idx], camera, params, seed)
    if T_est is None or inliers.sum() < params.min_inliers:
        return failure
    t_err, r_err = pose_errors(T_est, T_true)
    inlier_idx = np.unique(lm_idx[inliers])
    return Localization(True, T_est, det_idx, match_idx, inlier_idx, len(query), len(corr), t_err, r_err)


def absolute_pose(uv: np.ndarray, points: np.ndarray, camera: Camera, params: LocalizeParams, seed: int):
    """PnP with LO-RANSAC and a refinement on the inliers (pycolmap); COLMAP's pixel convention, as ours.

    uv : (N, 2) float64 pixels; points : (N, 3) float64 world
    returns : T_cw (4, 4) float64 or None, inlier mask (N,) bool
    """
    import pycolmap

    cam = pycolmap.Camera(model="PINHOLE", width=camera.width, height=camera.height,
                          params=[camera.fx, camera.fy, camera.cx, camera.cy])  # fmt: skip
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = params.pnp_px
    options.ransac.max_num_trials = params.pnp_iterations
    options.ransac.random_seed = int(seed)
    result = pycolmap.estimate_and_refine_absolute_pose(uv.astype(np.float64), points.astype(np.float64), cam, options)
    if result is None:
        return None, np.zeros(uv.shape[0], dtype=bool)
    T = np.eye(4)
    T[:3, :4] = result["cam_from_world"].matrix()
    return T, np.asarray(result["inlier_mask"], dtype=bool)


def quality_of(landmarks: np.ndarray, idx: np.ndarray, T_true: np.ndarray, sigma: float = 1.0) -> float:
    """Q(P) of eq. (15): the summed trace of the per-landmark FIM of the set at the true pose."""
    if idx.size == 0:
        return 0.0
    return float(pair_trace(landmarks[idx], _center(T_true), sigma).sum())
