"""LIDIA: illumination-aware prediction of visual-localization quality (the pure algorithms).

The public API, all world frame, metres, radians, float64 at the boundary::

    from lidia_core import Camera, LandmarkMap, Scene, Sun, Spotlight, score, best_view
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from lidia_core.errors import InvalidInput, LidiaError, MapNotFound
    from lidia_core.geometry import Camera, fibonacci_sphere, invert_pose, look_at_T_cw, look_poses_T_cw
    from lidia_core.information import METRICS, PERTURBATIONS
    from lidia_core.landmarks import LandmarkMap
    from lidia_core.lights import Spotlight, Sun, illumination_cache_key, illumination_mask
    from lidia_core.quality import ScoreResult, score
    from lidia_core.raycast import Scene
    from lidia_core.viewpoint import BestViewResult, ViewChoice, best_view

#: Where each public name lives. Names load on first use (PEP 562), so that ``import lidia_core.errors`` or the
#: CLI's ``--help`` does not load numba, Embree or SciPy.
_PUBLIC = {
    "InvalidInput": "errors", "LidiaError": "errors", "MapNotFound": "errors",
    "Camera": "geometry", "fibonacci_sphere": "geometry", "invert_pose": "geometry", "look_at_T_cw": "geometry",
    "look_poses_T_cw": "geometry",
    "METRICS": "information", "PERTURBATIONS": "information",
    "LandmarkMap": "landmarks",
    "Spotlight": "lights", "Sun": "lights", "illumination_cache_key": "lights", "illumination_mask": "lights",
    "ScoreResult": "quality", "score": "quality",
    "Scene": "raycast",
    "BestViewResult": "viewpoint", "ViewChoice": "viewpoint", "best_view": "viewpoint",
}  # fmt: skip


def __getattr__(name: str):
    module = _PUBLIC.get(name)
    if module is None:
        raise AttributeError(f"module 'lidia_core' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"lidia_core.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_PUBLIC))


__version__ = "0.1.0"

__all__ = [
    "METRICS",
    "PERTURBATIONS",
    "BestViewResult",
    "Camera",
    "InvalidInput",
    "LandmarkMap",
    "LidiaError",
    "MapNotFound",
    "Scene",
    "ScoreResult",
    "Spotlight",
    "Sun",
    "ViewChoice",
    "best_view",
    "fibonacci_sphere",
    "illumination_cache_key",
    "illumination_mask",
    "invert_pose",
    "look_at_T_cw",
    "look_poses_T_cw",
    "score",
]
