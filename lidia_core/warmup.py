"""Warm-up: what a server does once, at start or when it loads a map, so that no request pays for it."""

from __future__ import annotations

import numpy as np

from lidia_core import culling
from lidia_core.fov import fov_mask
from lidia_core.geometry import Camera, look_at_T_cw
from lidia_core.landmarks import LandmarkMap
from lidia_core.lights import Spotlight, Sun
from lidia_core.quality import scene_constants, score, score_light_sets
from lidia_core.raycast import Scene


def prepare_map(landmarks: LandmarkMap, scene: Scene | None) -> None:
    """Compute now what :func:`score` derives from a map and its mesh on first use (the map's spatial order and
    ordered copy, its points in the mesh's float32 frame, the shadow length), and build the mesh's Embree scene
    and its closed parts' ray tests (:meth:`Scene.inside_closed`):
    a server calls this when it loads a map, so no request pays for it."""
    if scene is not None:
        scene.warm()
        scene.inside_closed(scene.center[None])  # the closed parts and their ray tests, for ScoreResult.inside_mesh
    ordered = landmarks.spatially_ordered
    scene_constants(ordered, scene)
    _ = ordered.sq_norms, landmarks.points_checksum  # the trace's ‖X‖²; the masks' cache key
    if len(landmarks) >= culling.FAST_MIN_LANDMARKS:
        culling.landmark_tree(ordered)  # the fast visibility mode's


def compile_kernels(visibility: tuple[str, ...] = culling.VISIBILITY_MODES) -> None:
    """Compile :mod:`lidia_core.kernels` for the argument types :func:`score` passes them (or load them from
    numba's disk cache), on a four-landmark scene: a server calls this at start so that its first request does
    not wait a few seconds for the compiler.

    visibility : the visibility modes whose kernels to compile; a build may compile each in a process of its own,
                 at once (numba's compiler holds the interpreter), into the same cache
    """
    for mode in visibility:
        culling.check_visibility(mode)
    if "exact" in visibility:
        _compile_exact()
    if "fast" in visibility:
        _compile_fast()


def _warmup_scene() -> tuple:
    """A square of two triangles, four landmarks on and under it, a camera above, a sun and a headlamp."""
    scene = Scene(np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0]]),
                  np.array([[0, 1, 2], [0, 2, 3]]))  # fmt: skip
    landmarks = LandmarkMap(np.array([[0.0, 0.0, 0.0], [0.5, 0.5, 0.0], [-0.5, 0.2, 0.0], [0.0, 0.0, -1.0]]))
    normals = np.tile([0.0, 0.0, 1.0], (4, 1))
    camera = Camera(100.0, 100.0, 50.0, 50.0, 100, 100)
    T = look_at_T_cw([[0.3, 0.2, 4.0]], [0.0, 0.0, 0.0])
    lights = [Sun((0.0, 0.2, -1.0)), Spotlight.from_degrees((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 40.0, frame="camera")]
    return scene, landmarks, normals, camera, T, lights


def _compile_exact() -> None:
    scene, landmarks, normals, camera, T, lights = _warmup_scene()
    for metric in ("trace", "logdet"):
        score(landmarks, scene, camera, T, lights, metric=metric, include_landmark_ids=True)
        score(landmarks, scene, camera, T, lights, metric=metric, normals=normals)
        score(landmarks, None, camera, T, lights[:1], metric=metric)
    # Camera-mounted lights away from the optical centre (a spotlight on an arm, a sun fixed to the camera) and
    # sweeps of several light sets: one call each compiles what every metric and option uses.
    mounted = [Spotlight.from_degrees((0.2, 0.0, 0.0), (0.0, 0.0, 1.0), 40.0, frame="camera"),
               Sun((0.0, 0.0, 1.0), frame="camera")]  # fmt: skip
    score(landmarks, scene, camera, T, lights + mounted, normals=normals)
    score(landmarks, scene, camera, T, mounted)  # without normals: the paper's rule's read-only union
    score(landmarks, None, camera, T, mounted)
    score_light_sets(landmarks, scene, camera, T, [lights[:1], [Sun((0.3, 0.0, -1.0))]], normals=normals)
    fov_mask(landmarks.points, T, camera)  # the view's and the evaluation's field of view


def _compile_fast() -> None:
    """The fast visibility mode's kernels, on a map large enough for it to apply."""
    scene, _, _, camera, T, lights = _warmup_scene()
    grid = np.random.default_rng(0).uniform(-1.0, 1.0, (culling.FAST_MIN_LANDMARKS, 3)) * [1.0, 1.0, 0.0]
    large = LandmarkMap(grid)
    # More poses than the probe that decides whether culling pays (its field-of-view counts have a kernel too).
    score(large, scene, camera, np.repeat(T, culling.PROBE_POSES + 1, axis=0), lights[:1], visibility="fast")
    score(large, None, camera, T, lights[:1], visibility="fast")
    from lidia_core.viewpoint import best_view

    best_view(large, scene, camera, [0.3, 0.2, 4.0], lights[:1], n_directions=4, visibility="fast")
