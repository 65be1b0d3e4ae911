"""One handler per operation, called by the REST routes, the zenoh queryables and the CLI alike.

A handler takes a loaded map and a validated request model, calls the core and returns the response model, so
the transports cannot drift apart.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from lidia_core import ScoreResult, best_view, score
from lidia_core.store import StoredMap
from lidia_service.schemas import (
    BestViewRequest,
    BestViewResponse,
    Options,
    PlanNode,
    PlanRequest,
    PlanResponse,
    PoseQuality,
    QualityRequest,
    QualityResponse,
    T_cw_to_wire,
    ViewChoiceOut,
    lights_from_specs,
    poses_to_T_cw,
)

MaskProvider = Callable | None


def _finite_or_none(value: float) -> float | None:
    return float(value) if value == value and abs(value) != float("inf") else None


def score_arrays(
    stored: StoredMap, T_cw: np.ndarray, light_specs: list, options: Options, light_masks: MaskProvider = None
) -> ScoreResult:
    """The core's scores of world-to-camera poses ``(B, 4, 4)`` under wire light specs."""
    return score(
        stored.landmarks, stored.scene, stored.camera, T_cw, lights_from_specs(light_specs),
        metric=options.metric, perturbation=options.perturbation,
        include_landmark_ids=options.include_landmark_ids, light_masks=light_masks,
        normals=stored.normals if stored.scene is not None else None,
    )  # fmt: skip


def quality_response(stored: StoredMap, result: ScoreResult, options: Options, camera_frame: str) -> QualityResponse:
    ids = result.lidia_ids if options.include_landmark_ids else [None] * len(result)
    lidia, fif = result.lidia.tolist(), result.fif.tolist()
    graded = result.graded.tolist() if result.graded is not None else [None] * len(result)
    n_fov, n_geo, n_lidia = result.n_fov.tolist(), result.n_geo.tolist(), result.n_lidia.tolist()
    results = [
        PoseQuality(
            lidia=_finite_or_none(lidia[i]),
            fif=_finite_or_none(fif[i]),
            graded=_finite_or_none(graded[i]) if graded[i] is not None else None,
            n_fov=n_fov[i],
            n_geo=n_geo[i],
            n_lidia=n_lidia[i],
            landmark_ids=ids[i].tolist() if ids[i] is not None else None,
        )
        for i in range(len(result))
    ]
    return QualityResponse(
        map_id=stored.name,
        map_checksum=stored.checksum,
        occlusion_modelled=result.occlusion_modelled,
        options=options,
        camera_frame=camera_frame,
        results=results,
    )


def request_options(request) -> Options:
    return Options(metric=request.metric, perturbation=request.perturbation,
                   include_landmark_ids=request.include_landmark_ids)  # fmt: skip


def score_request(stored: StoredMap, request: QualityRequest, light_masks: MaskProvider = None) -> QualityResponse:
    """Score the request's poses on a map."""
    options = request_options(request)
    T_cw = poses_to_T_cw(request.poses, request.camera_frame)
    result = score_arrays(stored, T_cw, request.lights, options, light_masks)
    return quality_response(stored, result, options, request.camera_frame)


def best_view_request(
    stored: StoredMap, request: BestViewRequest, light_masks: MaskProvider = None, stop: Callable | None = None
) -> BestViewResponse:
    """The best orientation at the request's position under each predictor."""
    p = request.position
    rolls = np.deg2rad(request.rolls_deg) if request.rolls_deg is not None else None
    view = best_view(
        stored.landmarks, stored.scene, stored.camera, [p.x, p.y, p.z], lights_from_specs(request.lights),
        n_directions=request.n_directions, rolls=rolls, metric=request.metric,
        perturbation=request.perturbation, light_masks=light_masks,
        normals=stored.normals if stored.scene is not None else None, stop=stop,
    )  # fmt: skip
    best = {
        name: ViewChoiceOut(
            quality=_finite_or_none(choice.quality),
            direction=[float(v) for v in choice.direction],
            roll_deg=float(np.rad2deg(choice.roll)),
            **T_cw_to_wire(choice.T_cw),
        )
        for name, choice in view.best.items()
    }
    return BestViewResponse(
        map_id=stored.name,
        map_checksum=stored.checksum,
        occlusion_modelled=stored.scene is not None,
        metric=request.metric,
        perturbation=request.perturbation,
        n_directions=int(view.directions.shape[0]),
        n_orientations=int(view.lidia.size),
        best=best,
    )


def _xyz(p) -> list[float]:
    return [p.x, p.y, p.z]


def plan_request(stored: StoredMap, request: PlanRequest, stop: Callable | None = None) -> PlanResponse:
    """Plan a path on a map under the request's lights."""
    from lidia_core.planning import plan_in_box, plan_on_sphere

    lights = lights_from_specs(request.lights)
    common = {"model": request.model, "metric": request.metric, "iterations": request.iterations,
              "epsilon": request.epsilon, "seed": request.seed,
              "normals": stored.normals if request.model == "graded" else None, "stop": stop}  # fmt: skip
    args = (stored.landmarks, stored.scene, stored.camera, lights)
    if request.mode == "sphere":
        result = plan_on_sphere(*args, _xyz(request.sphere.center), request.sphere.radius, _xyz(request.start),
                                _xyz(request.goal), step=float(np.deg2rad(request.step_deg)), **common)  # fmt: skip
    else:
        result = plan_in_box(
            *args, _xyz(request.box.min), _xyz(request.box.max), _xyz(request.start), _xyz(request.goal),
            orientation=request.orientation, target=_xyz(request.target) if request.target else None,
            robot_radius=request.robot_radius, quality_floor=request.quality_floor, step=request.step_m, **common,
        )  # fmt: skip
    nodes = [PlanNode(quality=float(q), **T_cw_to_wire(T)) for q, T in zip(result.qualities, result.T_cw)]
    return PlanResponse(
        map_id=stored.name, map_checksum=stored.checksum, found=result.found, model=result.model,
        cost=_finite_or_none(result.cost), length_m=_finite_or_none(result.length), tree_size=result.tree_size,
        iterations=result.iterations, seconds=round(result.seconds, 4), nodes=nodes,
    )  # fmt: skip
