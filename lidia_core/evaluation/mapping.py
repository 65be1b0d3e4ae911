"""Building a landmark map like the paper's: database images under favourable light, SIFT keypoints
back-projected with the rendered depth (ground-truth geometry), merged across images into landmarks that
carry descriptors and their database observations.

Frames and units: world frame, metres; database cameras sit on a Fibonacci sphere around the scene's centre and
look at it; their light is a sun travelling along the viewing direction (everything they see is lit).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lidia_core.evaluation.features import Features, back_project, detect
from lidia_core.evaluation.render import RenderParams, render
from lidia_core.geometry import Camera, fibonacci_sphere, look_at_T_cw
from lidia_core.lights import Sun
from lidia_core.raycast import Scene


@dataclass(frozen=True)
class MapBuildParams:
    """n_images database images at each of ``radii`` (metres) around ``center``; keypoints of different images merge
    when their back-projected points lie within ``merge_px`` pixels (at their depth) and their descriptors
    within ``max_descriptor_distance``; landmarks need ``min_track`` images."""

    n_images: int = 40
    radii: tuple[float, ...] = (14.0, 6.3)
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    n_features: int = 2000
    merge_px: float = 1.5
    max_descriptor_distance: float = 250.0
    min_track: int = 2


@dataclass(frozen=True, eq=False)
class DatabaseImage:
    """A database image's pose ``T_cw (4, 4)``, its features and each keypoint's landmark index (-1: none)."""

    T_cw: np.ndarray
    features: Features
    landmark_idx: np.ndarray


@dataclass(frozen=True, eq=False)
class FeatureMap:
    """points : (L, 3) float64 landmarks; descriptors : (L, 128) float32 (mean of the observations);
    track_lengths : (L,) int64; images : the database images with their observations."""

    points: np.ndarray
    descriptors: np.ndarray
    track_lengths: np.ndarray
    images: list[DatabaseImage]
    merge_px: float


class _UnionFind:
    def __init__(self, n: int):
        self.parent = np.arange(n)

    def find(self, i: int) -> int:
        root = i
        while self.parent[root] != root:
            root = self.parent[root]
        while self.parent[i] != root:
            self.parent[i], i = root, self.parent[i]
        return root

    def union(self, a: int, b: int) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.parent[max(ra, rb)] = min(ra, rb)


def database_poses(params: MapBuildParams) -> np.ndarray:
    """The database cameras: ``(n_images · len(radii), 4, 4)`` T_cw on Fibonacci spheres, looking at the centre
    (the sphere of each radius turned a little, so that the radii do not share directions)."""
    center = np.asarray(params.center, dtype=np.float64)
    poses = []
    for k, radius in enumerate(params.radii):
        dirs = fibonacci_sphere(params.n_images)
        c, s = np.cos(0.7 * k), np.sin(0.7 * k)
        dirs = dirs @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T
        poses.append(look_at_T_cw(center + radius * dirs, center))
    return np.concatenate(poses)


def build_feature_map(
    scene: Scene, camera: Camera, params: MapBuildParams, render_params: RenderParams = RenderParams()
) -> FeatureMap:
    """Render the database, detect, back-project and merge into landmarks."""
    from scipy.spatial import cKDTree

    poses = database_poses(params)
    headlight = [Sun((0.0, 0.0, 1.0), frame="camera")]
    per_image, points, image_of, depth_of = [], [], [], []
    for i, T in enumerate(poses):
        shot = render(scene, camera, T, headlight, render_params)
        features = detect(shot.image, params.n_features)
        xyz, valid = back_project(features.uv, shot.depth, camera, T)
        per_image.append((features, valid))
        points.append(xyz[valid])
        image_of.append(np.full(int(valid.sum()), i))
        C = -T[:3, :3].T @ T[:3, 3]
        depth_of.append(np.linalg.norm(xyz[valid] - C, axis=1))
    obs_points = np.concatenate(points) if points else np.zeros((0, 3))
    obs_image = np.concatenate(image_of).astype(np.int64)
    obs_depth = np.concatenate(depth_of)
    obs_desc = np.concatenate([f.descriptors[v] for f, v in per_image]) if per_image else np.zeros((0, 128), np.float32)

    radius = params.merge_px * obs_depth / min(camera.fx, camera.fy)
    tree = cKDTree(obs_points)
    pairs = tree.query_pairs(float(radius.max()) if radius.size else 0.0, output_type="ndarray")
    if pairs.size:
        a, b = pairs[:, 0], pairs[:, 1]
        close = np.linalg.norm(obs_points[a] - obs_points[b], axis=1) <= np.minimum(radius[a], radius[b])
        similar = np.linalg.norm(obs_desc[a] - obs_desc[b], axis=1) <= params.max_descriptor_distance
        other_image = obs_image[a] != obs_image[b]
        pairs = pairs[close & similar & other_image]
    uf = _UnionFind(obs_points.shape[0])
    for a, b in pairs:
        uf.union(int(a), int(b))
    roots = np.array([uf.find(i) for i in range(obs_points.shape[0])], dtype=np.int64)
    _, cluster = np.unique(roots, return_inverse=True)
    n_clusters = int(cluster.max()) + 1 if cluster.size else 0
    # Track length = distinct images per cluster.
    distinct = np.unique(np.stack([cluster, obs_image], axis=1), axis=0) if cluster.size else np.zeros((0, 2), int)
    tracks = np.bincount(distinct[:, 0], minlength=n_clusters)
    keep = tracks >= params.min_track
    new_index = np.full(n_clusters, -1, dtype=np.int64)
    new_index[keep] = np.arange(int(keep.sum()))
    landmark_of_obs = new_index[cluster] if cluster.size else np.zeros(0, np.int64)
    L = int(keep.sum())
    counts = np.bincount(landmark_of_obs[landmark_of_obs >= 0], minlength=L).astype(np.float64)
    sel = landmark_of_obs >= 0
    lm_points = np.zeros((L, 3))
    np.add.at(lm_points, landmark_of_obs[sel], obs_points[sel])
    lm_points /= np.maximum(counts, 1)[:, None]
    lm_desc = np.zeros((L, 128), np.float32)
    np.add.at(lm_desc, landmark_of_obs[sel], obs_desc[sel])
    lm_desc /= np.maximum(counts, 1)[:, None].astype(np.float32)

    images, start = [], 0
    for (features, valid), T in zip(per_image, poses):
        idx = np.full(len(features), -1, dtype=np.int64)
        n_valid = int(valid.sum())
        idx[np.flatnonzero(valid)] = landmark_of_obs[start : start + n_valid]
        start += n_valid
        images.append(DatabaseImage(T, features, idx))
    return FeatureMap(lm_points, lm_desc, tracks[keep].astype(np.int64), images, params.merge_px)
