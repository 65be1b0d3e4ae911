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
    QualityResponse,
    T_cw_to_wire,
    ViewChoiceOut,
    lights_from_specs,
)

MaskProvider = Callable | None


NO_LIGHT = "no light: nothing is lit"


def light_warnings(light_specs: list) -> list[str]:
    """The warnings a response carries about its lights: none at all means every LIDIA and graded value is 0."""
    return [NO_LIGHT] if not light_specs else []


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
        normals=stored.normals if stored.scene is not None else None, lighting=options.lighting,
        visibility=options.visibility,
    )  # fmt: skip


def quality_response(
    stored: StoredMap, result: ScoreResult, options: Options, camera_frame: str, light_specs: list
) -> QualityResponse:
    """The wire response of scored poses, with the warnings about its lights."""
    ids = result.lidia_ids if options.include_landmark_ids else [None] * len(result)
    lidia, fif = result.lidia.tolist(), result.fif.tolist()
    graded = result.graded.tolist() if result.graded is not None else [None] * len(result)
    n_fov, n_geo, n_lidia = result.n_fov.tolist(), result.n_geo.tolist(), result.n_lidia.tolist()
    inside = result.inside_mesh.tolist() if result.inside_mesh is not None else [False] * len(result)
    results = [
        PoseQuality(
            lidia=_finite_or_none(lidia[i]),
            fif=_finite_or_none(fif[i]),
            graded=_finite_or_none(graded[i]) if graded[i] is not None else None,
            n_fov=n_fov[i],
            n_geo=n_geo[i],
            n_lidia=n_lidia[i],
            landmark_ids=ids[i].tolist() if ids[i] is not None else None,
            inside_mesh=inside[i],
        )
        for i in range(len(result))
    ]
    return QualityResponse(
        map_id=stored.name,
        map_checksum=stored.checksum,
        occlusion_modelled=result.occlusion_modelled,
        options=options,
        camera_frame=camera_frame,
        lighting_applied=result.lighting,
        n_inside_mesh=int(sum(inside)),
        results=results,
        warnings=light_warnings(light_specs),
    )


def request_options(request) -> Options:
    return Options(metric=request.metric, perturbation=request.perturbation,
                   include_landmark_ids=request.include_landmark_ids, lighting=request.lighting,
                   visibility=request.visibility)  # fmt: skip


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
        normals=stored.normals if stored.scene is not None else None, lighting=request.lighting,
        visibility=request.visibility, stop=stop,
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
        lighting_applied=view.lighting,
        n_directions=int(view.directions.shape[0]),
        n_orientations=int(view.lidia.size),
        best=best,
        warnings=light_warnings(request.lights),
    )


def _xyz(p) -> list[float]:
    return [p.x, p.y, p.z]


def resolve_plan_request(stored: StoredMap, request: PlanRequest) -> PlanRequest:
    """The request with every default filled from the map: the one place the planner's defaults live.

    With ``lo``, ``hi`` the map's box and ``d`` its diagonal: the sphere's centre is the box centre moved 1.5 m
    along +x (the paper's Fig. 7), its radius 0.9 d; start and goal are centre ± radius · e_y; the box (box mode)
    is ``[lo − d/2, hi + d/2]``.
    """
    from lidia_service.schemas import BoxSpec, Point, SphereSpec

    lo, hi = stored.landmarks.points.min(axis=0), stored.landmarks.points.max(axis=0)
    diag = float(np.linalg.norm(hi - lo))

    def point(v) -> Point:
        return Point.model_validate(dict(zip("xyz", (float(x) for x in v))))

    sphere = request.sphere or SphereSpec()
    center = _xyz(sphere.center) if sphere.center is not None else ((lo + hi) / 2 + [1.5, 0.0, 0.0]).tolist()
    radius = sphere.radius if sphere.radius is not None else 0.9 * diag
    update = {
        "start": request.start or point(np.add(center, [0.0, radius, 0.0])),
        "goal": request.goal or point(np.subtract(center, [0.0, radius, 0.0])),
    }
    if request.mode == "sphere":
        update["sphere"] = SphereSpec(center=point(center), radius=radius)
    else:
        box = request.box or BoxSpec()
        update["box"] = BoxSpec(min=box.min or point(lo - 0.5 * diag), max=box.max or point(hi + 0.5 * diag))
    return request.model_copy(update=update)


def plan_request(
    stored: StoredMap, request: PlanRequest, light_masks: MaskProvider = None, stop: Callable | None = None
) -> PlanResponse:
    """Plan a path on a map under the request's lights (defaults filled by :func:`resolve_plan_request`)."""
    from lidia_core.planning import plan_in_box, plan_on_sphere

    request = resolve_plan_request(stored, request)
    lights = lights_from_specs(request.lights)
    common = {"model": request.model, "metric": request.metric, "iterations": request.iterations,
              "epsilon": request.epsilon, "seed": request.seed,
              "normals": stored.normals if stored.scene is not None else None,
              "perturbation": request.perturbation, "lighting": request.lighting,
              "visibility": request.visibility, "light_masks": light_masks, "stop": stop}  # fmt: skip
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
        warnings=light_warnings(request.lights),
        reason=None if result.found else result.reason,
    )  # fmt: skip
