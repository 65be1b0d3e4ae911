"""REST routes under ``/v1``: thin wrappers over the engine. Every CPU-bound route is a plain ``def`` so it runs
in the threadpool, never on the event loop."""

from __future__ import annotations

import shutil
import zipfile
from pathlib import Path, PurePosixPath
from typing import Annotated

from fastapi import APIRouter, Depends, File, Form, Request, Response, UploadFile
from fastapi import Path as PathParam
from fastapi.responses import PlainTextResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from lidia_core import InvalidInput, LidiaError
from lidia_core.errors import TooLarge
from lidia_core.ingest import MESH_SUFFIXES, POINT_SUFFIXES, IngestOptions
from lidia_core.ingest import camera_from_dict as _camera_from_dict
from lidia_core.jsonio import loads
from lidia_core.landmarks import SIGMA_MIN
from lidia_service.auth import token_matches
from lidia_service.engine import Engine, shown_as
from lidia_service.errors import ServiceUnavailable, Unauthorized
from lidia_service.schemas import (
    BestViewRequest,
    BestViewResponse,
    MapListEntry,
    PlanRequest,
    PlanResponse,
    Problem,
    QualityRequest,
    QualityResponse,
)

POSE_CONVENTIONS = (
    "Poses are exactly one of: a ROS geometry_msgs/Pose {position, orientation (x, y, z, w)} giving the camera's "
    "pose in the map frame (T_wc); COLMAP's world-to-camera {q_cw: [w, x, y, z], t_cw}; or {T_cw: 4 × 4 "
    "row-major}. camera_frame 'optical' (default: z forward, x right, y down) or 'body' (ROS camera_link: x "
    "forward, y left, z up). Metres, radians; half_angle_deg in degrees. A sun's direction is the way its light "
    "travels; lights with frame 'camera' are mounted on the camera."
)


def _problem(description: str) -> dict:
    return {
        "description": description,
        "content": {"application/problem+json": {"schema": Problem.model_json_schema()}},
    }


PROBLEMS = {
    404: _problem("unknown map (urn:lidia:problem:map-not-found) or route"),
    413: _problem("body or batch over its limit (urn:lidia:problem:too-large)"),
    422: _problem("invalid input (urn:lidia:problem:invalid-input); field names the culprit"),
    500: _problem("internal error or a corrupted stored map (urn:lidia:problem:map-corrupt)"),
}
#: What a heavy operation may also answer.
HEAVY_PROBLEMS = {
    415: _problem("a body that is not application/json (urn:lidia:problem:unsupported-media-type)"),
    503: _problem("every slot for heavy operations is taken, with Retry-After (urn:lidia:problem:busy)"),
    504: _problem("the operation ran past LIDIA_OPERATION_TIMEOUT_S (urn:lidia:problem:deadline-exceeded)"),
}
WRITE_PROBLEMS = {
    401: _problem("missing or wrong bearer token (urn:lidia:problem:unauthorized)"),
    409: _problem("map name taken (urn:lidia:problem:map-exists)"),
}

router = APIRouter(responses=PROBLEMS)

MapId = Annotated[str, PathParam(pattern=r"^[a-z0-9][a-z0-9_-]{0,63}$", description="map name (a slug), or 'demo'")]


async def get_engine(request: Request) -> Engine:
    # async: FastAPI runs a plain-def dependency in the threadpool, a thread hop per request for an attribute read.
    return request.app.state.engine


EngineDep = Annotated[Engine, Depends(get_engine)]


def require_token(request: Request, engine: EngineDep) -> None:
    """Creating and deleting maps needs ``Authorization: Bearer <LIDIA_API_TOKEN>`` when a token is set."""
    token = engine.settings.api_token
    if token is None:
        return
    if not token_matches(token, request.headers.get("authorization")):
        raise Unauthorized("this operation needs a valid bearer token")


def _gone(request: Request):
    """``is_set`` of the event the ClientWatch middleware sets when the client goes away (None without it)."""
    event = getattr(request.state, "client_gone", None)
    return event.is_set if event is not None else None


def _timed(engine: Engine, operation: str, work):
    """``work()`` timed and counted under the operation's fixed name (:meth:`Engine.timed`)."""
    with engine.timed(operation, "rest"):
        return work()


def _json_response(model) -> Response:
    """A response model of ours (valid by construction) encoded once, here, in the route's worker thread. Returned
    as a model, FastAPI would validate it again and encode it in a second trip through the threadpool; the route's
    ``response_model`` still documents it in the OpenAPI document."""
    return Response(model.model_dump_json(), media_type="application/json")


@router.get("/healthz", operation_id="healthz", tags=["health"], summary="The process is up")
def healthz() -> dict:
    return {"status": "ok"}


@router.get(
    "/readyz",
    operation_id="readyz",
    tags=["health"],
    summary="Ready: the store is readable and the zenoh session (if enabled) is up; 503 otherwise",
    responses={503: _problem("not ready (urn:lidia:problem:unavailable)")},
)
def readyz(engine: EngineDep) -> dict:
    store_ok = engine.store.readable()
    zenoh_ok = engine.zenoh_up() if engine.zenoh_up is not None else None
    if not store_ok or zenoh_ok is False:
        raise ServiceUnavailable(f"store readable: {store_ok}; zenoh session up: {zenoh_ok}")
    return {"status": "ready", "store": store_ok, "zenoh": "disabled" if zenoh_ok is None else zenoh_ok}


@router.get("/metrics", operation_id="metrics", tags=["health"], response_class=PlainTextResponse,
            summary="Prometheus metrics: cache hits, misses, evictions; request latencies")  # fmt: skip
def metrics(engine: EngineDep) -> Response:
    return Response(generate_latest(engine.registry), media_type=CONTENT_TYPE_LATEST)


@router.get("/v1/maps", operation_id="list_maps", tags=["maps"], response_model=list[MapListEntry],
            summary="Every map: stored ones (a corrupted one is listed with its error) and the demo if served")  # fmt: skip
def list_maps(engine: EngineDep) -> list[dict]:
    return _timed(engine, "list_maps", engine.list_maps)


@router.get("/v1/maps/{map_id}", operation_id="get_map", tags=["maps"], response_model=dict,
            summary="A map's manifest: sources, counts, checksums, consistency figures")  # fmt: skip
def get_map(map_id: MapId, engine: EngineDep) -> dict:
    return _timed(engine, "get_map", lambda: engine.manifest(map_id))


@router.delete("/v1/maps/{map_id}", operation_id="delete_map", tags=["maps"], status_code=204,
               dependencies=[Depends(require_token)], responses=WRITE_PROBLEMS, summary="Remove a map (bearer token when one is set)")  # fmt: skip
def delete_map(map_id: MapId, engine: EngineDep) -> Response:
    _timed(engine, "delete_map", lambda: engine.delete_map(map_id))
    return Response(status_code=204)


def _save_upload(upload: UploadFile, directory: Path, stem: str, allowed: tuple[str, ...], limit: int) -> Path:
    """Copy an upload to ``directory/stem.<suffix>``: the client's file name only lends its suffix."""
    suffix = PurePosixPath(upload.filename or "").suffix.lower()
    if suffix not in allowed:
        raise InvalidInput(stem, f"file type {suffix or '(none)'!r} is not accepted (use {', '.join(allowed)})")
    target = directory / f"{stem}{suffix}"
    written = 0
    with open(target, "wb") as out:
        while chunk := upload.file.read(1 << 20):
            written += len(chunk)
            if written > limit:
                raise TooLarge(f"{stem} upload is over the limit of {limit} bytes")
            out.write(chunk)
    return target


def _extract_colmap_zip(archive: Path, directory: Path, limit: int) -> Path:
    """Extract a zipped COLMAP model safely: only cameras/images/points3D .bin/.txt, no paths, bounded size."""
    wanted = {f"{n}.{k}" for n in ("cameras", "images", "points3D") for k in ("bin", "txt")}
    try:
        with zipfile.ZipFile(archive) as zf:
            members = [m for m in zf.infolist() if not m.is_dir() and PurePosixPath(m.filename).name in wanted]
            if not members:
                raise InvalidInput("landmarks", "the zip holds no cameras/images/points3D .bin or .txt files")
            if sum(m.file_size for m in members) > limit:
                raise TooLarge(f"the COLMAP model unzips to more than {limit} bytes")
            names = [PurePosixPath(m.filename).name for m in members]
            if len(set(names)) != len(names):
                raise InvalidInput("landmarks", "the zip holds more than one COLMAP model")
            model = directory / "model"
            model.mkdir()
            for m in members:
                with zf.open(m) as src, open(model / PurePosixPath(m.filename).name, "wb") as dst:
                    shutil.copyfileobj(src, dst)
            return model
    except zipfile.BadZipFile:
        raise InvalidInput("landmarks", "not a valid zip archive") from None


@router.post(
    "/v1/maps",
    operation_id="create_map",
    tags=["maps"],
    status_code=201,
    dependencies=[Depends(require_token)],
    responses=WRITE_PROBLEMS,
    response_model=dict,
    summary="Ingest a map from an upload: a landmark file (PLY, NPY, CSV) or a zipped COLMAP model, an "
    "optional mesh and a camera JSON (bearer token when one is set); returns the manifest",
)
def create_map(
    engine: EngineDep,
    http: Request,
    name: Annotated[str, Form(description="map name, [a-z0-9][a-z0-9_-]{0,63}", pattern=r"^[a-z0-9][a-z0-9_-]{0,63}$")],
    landmarks: Annotated[UploadFile, File(description="landmarks: .ply/.npy/.csv, or .zip of a COLMAP model")],
    mesh: Annotated[UploadFile | None, File(description="scene mesh: PLY, OBJ, STL, GLB/glTF, OFF")] = None,
    camera: Annotated[str | None, Form(description="camera JSON: fx, fy, cx, cy, width, height (or K)")] = None,
    camera_id: Annotated[int | None, Form(description="COLMAP camera id giving the intrinsics")] = None,
    scale: Annotated[float, Form(gt=0, le=1e6)] = 1.0,
    sigma: Annotated[float, Form(ge=SIGMA_MIN, le=10)] = 1.0,
    min_track_length: Annotated[int, Form(ge=0, le=100000)] = 0,
    replace: Annotated[bool, Form()] = False,
    transform: Annotated[
        str | None, Form(description="4 × 4 similarity taking the mesh into the map frame: JSON or 16 numbers, row-major")
    ] = None,  # fmt: skip
    delta: Annotated[
        float | None, Form(gt=0, le=1e6, description="δ of the map/mesh consistency check, m (default 1% of the mesh diagonal)")
    ] = None,  # fmt: skip
    max_reprojection_error: Annotated[
        float | None, Form(gt=0, le=1e6, description="COLMAP: drop points with a larger mean reprojection error, px")
    ] = None,  # fmt: skip
) -> dict:
    engine.check_new_map(name, replace)
    limit = engine.settings.max_upload_bytes

    settings = engine.settings

    def work():
        cam = None
        if camera is not None:
            cam = _camera_from_dict(loads(camera, "camera"))
        with engine.heavy("create_map", _gone(http), settings.ingest_timeout_s) as stop, \
                engine.store.upload_folder() as directory:  # fmt: skip
            from lidia_core.ingest import similarity_from_text

            options = IngestOptions(
                scale=scale, sigma=sigma, min_track_length=min_track_length, max_file_bytes=limit,
                max_landmarks=settings.max_landmarks, max_faces=settings.max_faces, stop=stop,
                consistency_delta=delta, transform=similarity_from_text(transform) if transform is not None else None,
                max_reprojection_error=max_reprojection_error if max_reprojection_error is not None else float("inf"),
            )  # fmt: skip
            # What the client called its files: the only names error messages and the manifest show.
            names = {str(directory): "upload"}
            try:
                source = _save_upload(landmarks, directory, "landmarks", POINT_SUFFIXES + (".zip",), limit)
                names[str(source)] = _client_name(landmarks, source)
                mesh_path = None
                if mesh is not None:
                    mesh_path = _save_upload(mesh, directory, "mesh", MESH_SUFFIXES, limit)
                    names[str(mesh_path)] = _client_name(mesh, mesh_path)
                kind = "colmap" if source.suffix == ".zip" else "points"
                if kind == "colmap":
                    model = _extract_colmap_zip(source, directory, limit)
                    names[str(model)] = names[str(source)]
                    source = model
                return engine.create_map(name, kind, source, options=options, mesh_path=mesh_path, camera=cam,
                                         camera_id=camera_id, replace=replace, client_names=names)  # fmt: skip
            except LidiaError as exc:
                raise _without_paths(exc, names) from None

    return _timed(engine, "create_map", work)


def _client_name(upload: UploadFile, saved: Path) -> str:
    """The client's file name (its last component, at most 200 characters), else the saved file's name."""
    name = PurePosixPath((upload.filename or "").replace("\\", "/")).name[:200]
    return name or saved.name


def _without_paths(exc: LidiaError, names: dict[str, str]) -> LidiaError:
    """The same error with the server's upload paths replaced in its field and message."""
    if isinstance(exc, InvalidInput):
        message = str(exc)[len(exc.field) + 2 :]
        return InvalidInput(shown_as(exc.field, names), shown_as(message, names))
    try:
        return type(exc)(shown_as(str(exc), names))
    except TypeError:  # pragma: no cover - every LidiaError takes its message
        return exc


@router.post(
    "/v1/maps/{map_id}/quality",
    operation_id="score_poses",
    responses=HEAVY_PROBLEMS,
    tags=["quality"],
    response_model=QualityResponse,
    summary="Predict the localization quality of a batch of poses (LIDIA and FIF)",
    description=POSE_CONVENTIONS,
)
def score_poses(map_id: MapId, request: QualityRequest, engine: EngineDep, http: Request) -> Response:
    return _json_response(_timed(engine, "quality", lambda: engine.score(map_id, request, _gone(http))))


@router.post(
    "/v1/maps/{map_id}/best-view",
    operation_id="best_view",
    responses=HEAVY_PROBLEMS,
    tags=["quality"],
    response_model=BestViewResponse,
    summary="The best viewing direction from a position under LIDIA and under FIF",
    description=POSE_CONVENTIONS,
)
def best_view(map_id: MapId, request: BestViewRequest, engine: EngineDep, http: Request) -> Response:
    return _json_response(_timed(engine, "best_view", lambda: engine.best_view(map_id, request, _gone(http))))


@router.post(
    "/v1/maps/{map_id}/plan",
    operation_id="plan_path",
    responses=HEAVY_PROBLEMS,
    tags=["planning"],
    response_model=PlanResponse,
    summary="Plan a path with RRT* that keeps the camera localizable (cost eq. 31), under LIDIA or FIF",
    description=POSE_CONVENTIONS + " step_deg applies to the sphere mode, step_m to the box mode.",
)
def plan_path(map_id: MapId, request: PlanRequest, engine: EngineDep, http: Request) -> Response:
    return _json_response(_timed(engine, "plan", lambda: engine.plan(map_id, request, _gone(http))))
