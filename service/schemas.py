"""The wire format: JSON requests and responses of the service, also read by the CLI from files.

Poses
-----
A pose is exactly one of

- ``{"position": {"x", "y", "z"}, "orientation": {"x", "y", "z", "w"}}``: ROS ``geometry_msgs/Pose``, the
  camera's pose in the map frame (T_wc);
- ``{"q_cw": [w, x, y, z], "t_cw": [x, y, z]}``: COLMAP's world-to-camera rotation and translation;
- ``{"T_cw": [[...], [...], [...], [...]]}``: the 4 × 4 world-to-camera matrix, row-major.

``camera_frame`` says which camera frame the poses describe: ``"optical"`` (default; z forward, x right, y down)
or ``"body"`` (ROS ``camera_link``: x forward, y left, z up). Quaternions whose norm is off 1 by more than 1e-3
are refused, others normalised. Anything else (two forms at once, unknown keys, a 3 × 4 matrix) is refused.

Lights
------
``{"type": "sun", "direction": [x, y, z]}`` (the way the light travels) or
``{"type": "spot", "position": [...], "direction": [...], "half_angle_deg": θ}``, each with ``"frame": "world"``
(default) or ``"camera"`` (mounted on the camera; position and direction in its optical frame) and an optional
``"intensity"`` (default 1).
"""

from __future__ import annotations

import contextvars
import re
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, field_validator, model_validator

from lidia_core import InvalidInput, Spotlight, Sun
from lidia_core.geometry import (
    invert_pose,
    matrix_to_quat_wxyz,
    pose_matrix,
    quat_wxyz_to_matrix,
    validate_poses_T_cw,
)

#: Coordinates beyond this many metres are refused (they overflow norms long before they mean anything).
MAX_COORDINATE = 1e9

Coordinate = Annotated[float, Field(ge=-MAX_COORDINATE, le=MAX_COORDINATE, allow_inf_nan=False)]
Unit = Annotated[float, Field(ge=-2.0, le=2.0, allow_inf_nan=False)]
Vec3 = Annotated[list[Coordinate], Field(min_length=3, max_length=3)]


def _integral_float(value):
    """JSON Schema's integers include 65536.0: take a float with no fractional part as the integer it is."""
    if isinstance(value, float) and value.is_integer() and abs(value) < 2**63:
        return int(value)
    return value


#: An integer field that also takes a float with no fractional part (65536.0), as JSON Schema's "integer" does.
Integer = Annotated[int, BeforeValidator(_integral_float)]

#: Rotation taking optical-frame vectors into the ROS camera_link (body) frame: optical z = body x, etc.
R_BODY_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


class Strict(BaseModel):
    model_config = ConfigDict(strict=True, extra="forbid")


class Point(Strict):
    x: Coordinate
    y: Coordinate
    z: Coordinate


class Quaternion(Strict):
    x: Unit
    y: Unit
    z: Unit
    w: Unit


class Pose(Strict):
    """One camera pose, in exactly one of three forms (see the module docstring)."""

    position: Point | None = None
    orientation: Quaternion | None = None
    q_cw: Annotated[list[Unit], Field(min_length=4, max_length=4)] | None = Field(
        default=None, description="COLMAP world-to-camera rotation, [w, x, y, z]"
    )
    t_cw: Vec3 | None = Field(default=None, description="COLMAP world-to-camera translation, metres")
    T_cw: (
        Annotated[
            list[Annotated[list[Coordinate], Field(min_length=4, max_length=4)]], Field(min_length=4, max_length=4)
        ]
        | None
    ) = Field(default=None, description="4 × 4 world-to-camera matrix, row-major")

    @model_validator(mode="after")
    def _exactly_one_form(self) -> Pose:
        forms = [
            self.position is not None or self.orientation is not None,
            self.q_cw is not None or self.t_cw is not None,
            self.T_cw is not None,
        ]
        if sum(forms) != 1:
            raise ValueError("give exactly one of {position, orientation}, {q_cw, t_cw} or {T_cw}")
        if forms[0] and (self.position is None or self.orientation is None):
            raise ValueError("a ROS pose needs both position and orientation")
        if forms[1] and (self.q_cw is None or self.t_cw is None):
            raise ValueError("a COLMAP pose needs both q_cw and t_cw")
        return self


class SunLight(Strict):
    type: Literal["sun"]
    direction: Vec3 = Field(description="the way the light travels")
    frame: Literal["world", "camera"] = "world"
    intensity: Annotated[float, Field(ge=0.0, le=1e12, allow_inf_nan=False)] = 1.0


class SpotLight(Strict):
    type: Literal["spot"]
    position: Vec3
    direction: Vec3 = Field(description="the cone's axis")
    half_angle_deg: Annotated[float, Field(gt=0.0, le=180.0, allow_inf_nan=False)]
    frame: Literal["world", "camera"] = "world"
    intensity: Annotated[float, Field(ge=0.0, le=1e12, allow_inf_nan=False)] = 1.0


LightSpec = Annotated[SunLight | SpotLight, Field(discriminator="type")]
Metric = Literal["trace", "logdet", "min_eig"]
Perturbation = Literal["world", "camera"]
Visibility = Literal["exact", "fast"]
Lighting = Literal["side", "paper"]
PERTURBATION_HELP = (
    "camera (default): the FIM about the camera centre, independent of where the map's origin is; "
    "world: the paper's, whose trace grows with |X|^2"
)
LIGHTING_HELP = (
    "side (default): a light lights a landmark only where it reaches the side of its surface the camera sees; "
    "paper: the paper's eq. (22)-(26), a free segment to the light is enough. Maps without normals (no mesh) "
    "can only apply the paper's rule"
)
CameraFrame = Literal["optical", "body"]


class Options(Strict):
    metric: Metric = "trace"
    perturbation: Perturbation = Field(default="camera", description=PERTURBATION_HELP)
    include_landmark_ids: bool = False
    lighting: Lighting = Field(default="side", description=LIGHTING_HELP)
    visibility: Visibility = "exact"


class PosesFile(Strict):
    """A file of poses: the ``poses`` of a request, with their ``camera_frame``."""

    poses: list[Pose]
    camera_frame: CameraFrame = "optical"


class LightsFile(Strict):
    lights: list[LightSpec]


#: The most poses a request may hold, set by the service around the validation of a request (None: no limit).
#: Checked on the raw list before any pose is validated, so an over-long batch costs no model building.
POSE_LIMIT: contextvars.ContextVar[int | None] = contextvars.ContextVar("lidia_pose_limit", default=None)


class PoseKeyCounter:
    """A lower bound of the poses in a JSON body, counted on its raw bytes as they arrive, before any parsing.

    Every pose has exactly one of the keys ``"orientation"``, ``"q_cw"`` or ``"T_cw"``, and no light has any of
    them, so their count is the pose count of a well-formed request (a key written with escapes is missed: the
    exact count, on the parsed list, still follows in :func:`check_pose_count`).
    """

    KEYS = (b'"orientation"', b'"q_cw"', b'"T_cw"')

    def __init__(self):
        self.count = 0
        self._tail = b""

    def feed(self, chunk: bytes) -> int:
        joined = self._tail + chunk
        # Keys wholly inside the carried tail were counted with the previous chunk.
        self.count += sum(joined.count(key) - self._tail.count(key) for key in self.KEYS)
        self._tail = joined[-12:]  # one byte shorter than the longest key: a key split by a chunk is found
        return self.count


def check_pose_count(poses):
    """Refuse (BatchOverLimit, a 413) a raw ``poses`` list longer than :data:`POSE_LIMIT`."""
    from lidia_service.errors import BatchOverLimit

    limit = POSE_LIMIT.get()
    if limit is not None and isinstance(poses, list) and len(poses) > limit:
        raise BatchOverLimit(f"{len(poses)} poses in one request; the limit is {limit}")
    return poses


class QualityRequest(Strict):
    """Score a batch of poses under the given lights."""

    poses: list[Pose]
    lights: list[LightSpec] = []
    camera_frame: CameraFrame = "optical"
    metric: Metric = "trace"
    perturbation: Perturbation = Field(default="camera", description=PERTURBATION_HELP)
    include_landmark_ids: bool = False
    lighting: Lighting = Field(default="side", description=LIGHTING_HELP)
    visibility: Visibility = Field(
        default="exact",
        description="exact: one occlusion ray per landmark in view; fast: landmarks culled in bulk first (see README)",
    )

    _pose_count = field_validator("poses", mode="before")(check_pose_count)


class PoseQuality(BaseModel):
    lidia: float | None = Field(description="Q(P_LIDIA) (eq. 28); null for a rank-deficient log-det (−inf)")
    fif: float | None = Field(description="Q(P_geo), the exact FIF baseline; null for −inf")
    graded: float | None = Field(
        default=None, description="the graded photometric model (maps with a mesh); null without normals or for −inf"
    )
    n_fov: int
    n_geo: int
    n_lidia: int
    landmark_ids: list[int] | None = None
    inside_mesh: bool = Field(
        default=False,
        description="the camera centre lies inside a closed part of the mesh: it sees only the inside of a body, "
        "and its numbers mean nothing",
    )


class QualityResponse(BaseModel):
    map_id: str
    map_checksum: str
    occlusion_modelled: bool = Field(description="False for a map without a mesh: no occlusion, no cast shadows")
    options: Options
    camera_frame: CameraFrame
    lighting_applied: Lighting = Field(
        default="side", description="the lighting rule used: 'paper' where 'side' was asked for on a map without normals"
    )
    n_inside_mesh: int = Field(default=0, description="how many poses have their camera inside a closed part of the mesh")
    results: list[PoseQuality]
    warnings: list[str] = Field(
        default_factory=list, description='what makes the values less than they seem, e.g. "no light: nothing is lit"'
    )


# ----------------------------------------------------------------------------------------------------------------
# Conversions to the core's types
# ----------------------------------------------------------------------------------------------------------------
POSE_LAYOUTS = {"T_cw": 16, "q_cw_t_cw": 7, "ros": 7}


def T_cw_from_layout(layout: str, values: np.ndarray, camera_frame: CameraFrame = "optical", index=None) -> np.ndarray:
    """World-to-camera (optical) matrices from rows of numbers; ``(B, k) float64`` → ``(B, 4, 4) float64``.

    layout ``"T_cw"``: 16 numbers, the matrix row-major; ``"q_cw_t_cw"``: qw qx qy qz tx ty tz (COLMAP);
    ``"ros"``: x y z qx qy qz qw (geometry_msgs/Pose of the camera in the map, T_wc).
    index : (B,) the poses' positions in the request, for error messages
    """
    values = np.asarray(values, dtype=np.float64).reshape(-1, POSE_LAYOUTS[layout])
    index = np.arange(values.shape[0]) if index is None else np.asarray(index)
    if not np.all(np.isfinite(values)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(values), axis=1))[0])
        raise InvalidInput(f"poses[{index[bad]}]", "non-finite number")
    if np.any(np.abs(values) > MAX_COORDINATE):
        bad = int(np.flatnonzero(np.any(np.abs(values) > MAX_COORDINATE, axis=1))[0])
        raise InvalidInput(f"poses[{index[bad]}]", f"a number beyond ±{MAX_COORDINATE:g}")
    # The core's rules for rigid matrices and unit quaternions, naming the request's pose.
    if layout == "T_cw":
        T = validate_poses_T_cw(values.reshape(-1, 4, 4).copy(), row_field=lambda i: f"poses[{index[i]}].T_cw")
    elif layout == "q_cw_t_cw":
        R = quat_wxyz_to_matrix(values[:, :4], row_field=lambda i: f"poses[{index[i]}].q_cw")
        T = pose_matrix(R, values[:, 4:])
    else:
        R = quat_wxyz_to_matrix(values[:, [6, 3, 4, 5]], row_field=lambda i: f"poses[{index[i]}].orientation")
        T = invert_pose(pose_matrix(R, values[:, :3]))
    if camera_frame == "body":
        # The pose given is the body's: T_cw(optical) = T_optical_body · T_body_world.
        T = pose_matrix(R_BODY_FROM_OPTICAL.T, np.zeros(3)) @ T
    return T


def poses_to_T_cw(poses: list[Pose], camera_frame: CameraFrame = "optical", field: str = "poses") -> np.ndarray:
    """World-to-camera (optical) matrices of a batch of wire poses; ``(B, 4, 4) float64``."""
    T = np.zeros((len(poses), 4, 4))
    groups: dict[str, tuple[list[int], list[list[float]]]] = {k: ([], []) for k in POSE_LAYOUTS}
    for i, pose in enumerate(poses):
        if pose.T_cw is not None:
            layout, row = "T_cw", [v for r in pose.T_cw for v in r]
        elif pose.q_cw is not None:
            layout, row = "q_cw_t_cw", [*pose.q_cw, *pose.t_cw]
        else:
            p, o = pose.position, pose.orientation
            layout, row = "ros", [p.x, p.y, p.z, o.x, o.y, o.z, o.w]
        groups[layout][0].append(i)
        groups[layout][1].append(row)
    for layout, (index, rows) in groups.items():
        if index:
            T[index] = T_cw_from_layout(layout, np.array(rows), camera_frame, np.array(index))
    return T


def T_cw_to_wire(T_cw: np.ndarray) -> dict:
    """One world-to-camera matrix in every wire form: ``pose`` (ROS T_wc), ``q_cw``/``t_cw`` and ``T_cw``."""
    T_wc = invert_pose(T_cw)
    q_wc = matrix_to_quat_wxyz(T_wc[:3, :3])
    return {
        "pose": {
            "position": dict(zip("xyz", map(float, T_wc[:3, 3]))),
            "orientation": {"x": float(q_wc[1]), "y": float(q_wc[2]), "z": float(q_wc[3]), "w": float(q_wc[0])},
        },
        "q_cw": [float(v) for v in matrix_to_quat_wxyz(T_cw[:3, :3])],
        "t_cw": [float(v) for v in T_cw[:3, 3]],
        "T_cw": [[float(v) for v in row] for row in T_cw],
    }


def light_from_spec(spec: SunLight | SpotLight, field: str = "lights") -> Sun | Spotlight:
    try:
        if isinstance(spec, SunLight):
            return Sun(spec.direction, frame=spec.frame, intensity=spec.intensity)
        return Spotlight.from_degrees(spec.position, spec.direction, spec.half_angle_deg, spec.frame, spec.intensity)
    except InvalidInput as exc:
        raise InvalidInput(f"{field}.{exc.field.removeprefix('light.')}", str(exc).split(": ", 1)[-1]) from None


def lights_from_specs(specs: list, field: str = "lights") -> list[Sun | Spotlight]:
    return [light_from_spec(s, f"{field}[{i}]") for i, s in enumerate(specs)]


def field_path(loc) -> str:
    """A pydantic error location as the one field path every transport prints: ``poses[0].position.z``.

    REST's leading ``"body"`` is dropped; list indices (ints, or digit strings in FastAPI's locations) go in
    brackets. ``""`` for an empty location.
    """
    path = ""
    parts = list(loc or ())
    if parts[:1] == ["body"]:
        parts = parts[1:]
    for part in parts:
        if isinstance(part, int) or (isinstance(part, str) and part.isdigit()):
            path += f"[{part}]"
        else:
            path += f".{part}" if path else str(part)
    return path


def invalid_json(line: int, column: int, reason: str) -> tuple[str, str]:
    """A body that is not JSON, as (field, message): the one wording of every transport."""
    return "body", f"not valid JSON at line {line}, column {column} ({reason})"


_AT_LINE = re.compile(r"^(?P<reason>.*?) at line (?P<line>\d+) column (?P<column>\d+)$")


def validation_message(exc: ValidationError) -> tuple[str, str]:
    """The first error of a pydantic ValidationError as (field path, message), for one-line reports; a body that
    is not JSON (``model_validate_json``) says where it breaks (:func:`invalid_json`)."""
    err = exc.errors()[0]
    if err.get("type") == "json_invalid" and not err.get("loc"):
        where = _AT_LINE.match(str((err.get("ctx") or {}).get("error", "")))
        if where:
            reason = "nested too deeply" if where["reason"].startswith("recursion limit") else where["reason"]
            return invalid_json(int(where["line"]), int(where["column"]), reason)
    return field_path(err.get("loc", ())) or "body", err.get("msg", "invalid")


def parse_model(model: type[BaseModel], document, source: str):
    """Validate ``document`` (already parsed JSON) against ``model``; InvalidInput naming the source and field."""
    try:
        return model.model_validate(document)
    except ValidationError as exc:
        loc, msg = validation_message(exc)
        raise InvalidInput(f"{source}: {loc}", msg) from None


class BestViewRequest(Strict):
    """Pick the best viewing direction from one camera position."""

    position: Point = Field(description="camera position in the map frame, metres")
    lights: list[LightSpec] = []
    n_directions: Annotated[Integer, Field(ge=1, le=200_000)] = 1000
    rolls_deg: (
        Annotated[
            list[Annotated[float, Field(ge=-360.0, le=360.0, allow_inf_nan=False)]], Field(min_length=1, max_length=36)
        ]
        | None
    ) = Field(default=None, description="rolls tried per direction; default 0 (square image) or 0, 45, 90, 135")
    metric: Metric = "trace"
    perturbation: Perturbation = Field(default="camera", description=PERTURBATION_HELP)
    lighting: Lighting = Field(default="side", description=LIGHTING_HELP)
    visibility: Visibility = Field(
        default="exact",
        description="exact: one occlusion ray per landmark in view; fast: landmarks culled in bulk first (see README)",
    )


class ViewChoiceOut(BaseModel):
    quality: float | None = Field(description="the predictor's quality of this view; null for −inf")
    direction: list[float] = Field(description="unit viewing direction (camera +z) in the map frame")
    roll_deg: float
    pose: dict = Field(description="ROS geometry_msgs/Pose of the optical frame in the map frame (T_wc)")
    q_cw: list[float] = Field(description="COLMAP world-to-camera rotation [w, x, y, z]")
    t_cw: list[float]
    T_cw: list[list[float]]


class BestViewResponse(BaseModel):
    map_id: str
    map_checksum: str
    occlusion_modelled: bool
    metric: Metric
    perturbation: Perturbation
    lighting_applied: Lighting = Field(
        default="side", description="the lighting rule used: 'paper' where 'side' was asked for on a map without normals"
    )
    n_directions: int
    n_orientations: int
    best: dict[str, ViewChoiceOut]
    warnings: list[str] = Field(
        default_factory=list, description='what makes the values less than they seem, e.g. "no light: nothing is lit"'
    )


class MapListEntry(BaseModel):
    name: str
    ok: bool = Field(description="False when the stored map cannot be read; see error")
    error: str | None = None
    builtin: bool = False
    counts: dict | None = None
    has_mesh: bool | None = None
    map_checksum: str | None = None
    created_at: str | None = None


class Problem(BaseModel):
    """An RFC 9457 problem detail (``application/problem+json``)."""

    type: str = Field(description="stable URI of the error class, e.g. urn:lidia:problem:map-not-found")
    title: str
    status: int
    detail: str
    instance: str | None = None
    field: str | None = Field(default=None, description="the offending field, for invalid input")
    errors: list[dict] | None = None


class SphereSpec(Strict):
    center: Point | None = Field(default=None, description="default: the map's box centre moved 1.5 m along +x")
    radius: Annotated[float, Field(gt=0.0, le=MAX_COORDINATE, allow_inf_nan=False)] | None = Field(
        default=None, description="default: 0.9 × the diagonal of the map's box"
    )


class BoxSpec(Strict):
    min: Point | None = Field(default=None, description="default: the map's box minus half its diagonal")
    max: Point | None = Field(default=None, description="default: the map's box plus half its diagonal")


class PlanRequest(Strict):
    """Plan a path with RRT* that keeps the camera localizable (cost eq. 31)."""

    mode: Literal["sphere", "box"] = Field(
        description="sphere: the paper's planner (poses look at the centre); box: 3D with collisions"
    )
    model: Literal["lidia", "fif", "graded"] = "lidia"
    lights: list[LightSpec] = []
    start: Point | None = Field(default=None, description="default: the sphere's centre + radius · e_y")
    goal: Point | None = Field(default=None, description="default: the sphere's centre − radius · e_y")
    sphere: SphereSpec | None = Field(default=None, description="the sphere (also gives the default start and goal)")
    box: BoxSpec | None = Field(default=None, description="box mode: the box")
    orientation: Literal["target", "best_view"] = "target"
    target: Point | None = Field(
        default=None, description="box mode: the point every pose looks at (default: the box's centre)"
    )
    robot_radius: Annotated[float, Field(ge=0.0, le=1e6, allow_inf_nan=False)] = 0.0
    quality_floor: Annotated[float, Field(ge=0.0, allow_inf_nan=False)] | None = None
    iterations: Annotated[Integer, Field(ge=1, le=20_000)] = 500
    step_deg: Annotated[float, Field(gt=0.0, le=180.0, allow_inf_nan=False)] = 8.6
    step_m: Annotated[float, Field(gt=0.0, le=1e6, allow_inf_nan=False)] = 1.0
    epsilon: Annotated[float, Field(gt=0.0, le=1e6, allow_inf_nan=False)] = 1e-3
    metric: Metric = "trace"
    perturbation: Perturbation = Field(default="camera", description=PERTURBATION_HELP)
    lighting: Lighting = Field(default="side", description=LIGHTING_HELP)
    seed: Annotated[Integer, Field(ge=0, le=2**31 - 1)] = 0
    visibility: Visibility = Field(
        default="exact",
        description="exact: one occlusion ray per landmark in view; fast: landmarks culled in bulk first (see README)",
    )

    @model_validator(mode="after")
    def _mode_fields(self) -> PlanRequest:
        if self.mode == "sphere" and self.box is not None:
            raise ValueError("mode 'sphere' takes no 'box'")
        return self


class PlanNode(BaseModel):
    quality: float
    pose: dict = Field(description="ROS geometry_msgs/Pose of the optical frame in the map frame (T_wc)")
    q_cw: list[float]
    t_cw: list[float]
    T_cw: list[list[float]]


class PlanResponse(BaseModel):
    map_id: str
    map_checksum: str
    found: bool
    model: str
    cost: float | None = Field(description="eq. (31) of the path; null when none was found")
    length_m: float | None
    tree_size: int
    iterations: int
    seconds: float
    nodes: list[PlanNode]
    warnings: list[str] = Field(
        default_factory=list, description='what makes the values less than they seem, e.g. "no light: nothing is lit"'
    )
    reason: str | None = Field(default=None, description="why no path was found (null when one was)")
