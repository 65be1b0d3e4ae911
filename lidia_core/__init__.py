"""LIDIA: illumination-aware prediction of visual-localization quality (the pure algorithms).

The public API, all world frame, metres, radians, float64 at the boundary::

    from lidia_core import Camera, LandmarkMap, Scene, Sun, Spotlight, score, best_view
"""

from lidia_core.errors import InvalidInput, LidiaError, MapNotFound
from lidia_core.geometry import Camera, fibonacci_sphere, invert_pose, look_at_T_cw, look_poses_T_cw
from lidia_core.information import METRICS, PERTURBATIONS
from lidia_core.landmarks import LandmarkMap
from lidia_core.lights import Spotlight, Sun, illumination_cache_key, illumination_mask
from lidia_core.quality import ScoreResult, score
from lidia_core.raycast import Scene
from lidia_core.viewpoint import BestViewResult, ViewChoice, best_view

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
