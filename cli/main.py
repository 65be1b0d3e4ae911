"""The ``lidia`` command.

Results go to stdout (a table, or one JSON document with ``--json``); messages, warnings and progress go to
stderr. The store is ``--store DIR``, else ``$LIDIA_STORE``, else the user's data directory.

Exit codes
----------
0 success · 1 any other failure · 2 usage error (bad option or argument, from click) · 3 invalid input (a file,
field or value that is refused; the message names it) · 4 unknown map · 5 map name taken (use ``--replace``) ·
6 a stored map is corrupted · 7 an input is over its size limit.
"""

from __future__ import annotations

import functools
import json
import os
import re
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, TypeVar

import numpy as np
import typer

from lidia_core import InvalidInput, LidiaError, MapNotFound
from lidia_core.errors import MapCorrupt, MapExists, TooLarge

EXIT_FAILURE = 1
EXIT_INVALID_INPUT = 3
EXIT_MAP_NOT_FOUND = 4
EXIT_MAP_EXISTS = 5
EXIT_MAP_CORRUPT = 6
EXIT_TOO_LARGE = 7

_EXIT_CODES = ((MapNotFound, EXIT_MAP_NOT_FOUND), (MapExists, EXIT_MAP_EXISTS), (MapCorrupt, EXIT_MAP_CORRUPT),
               (TooLarge, EXIT_TOO_LARGE), (InvalidInput, EXIT_INVALID_INPUT), (LidiaError, EXIT_FAILURE))  # fmt: skip

app = typer.Typer(
    name="lidia",
    help="Predict how well a camera will localize from a pose, under a given light.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
ingest_app = typer.Typer(help="Bring a map into the store: a COLMAP model or a point file, with an optional mesh.",
                         no_args_is_help=True)  # fmt: skip
maps_app = typer.Typer(help="List, show and remove stored maps.", no_args_is_help=True)
app.add_typer(ingest_app, name="ingest")
app.add_typer(maps_app, name="maps")


@app.callback()
def _root() -> None:
    """LIDIA: illumination-aware localization-quality prediction.

    Exit codes: 0 ok, 1 failure, 2 usage, 3 invalid input, 4 unknown map, 5 name taken, 6 corrupted map,
    7 over a size limit.
    """


def fail(message: str, code: int) -> None:
    """Print one line on stderr and exit with ``code``."""
    typer.echo(f"lidia: error: {' '.join(str(message).split())}", err=True)
    raise typer.Exit(code)


F = TypeVar("F", bound=Callable)


def translate_errors(command: F) -> F:
    """Turn the core's errors into one line on stderr and the documented exit code; show warnings on stderr."""

    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                return command(*args, **kwargs)
            except LidiaError as exc:
                code = next(c for cls, c in _EXIT_CODES if isinstance(exc, cls))
                fail(str(exc), code)
            finally:
                from lidia_core.ingest import IngestWarning

                for w in caught:
                    if issubclass(w.category, IngestWarning):
                        typer.echo(f"lidia: warning: {w.message}", err=True)

    return wrapper  # type: ignore[return-value]


StoreOption = Annotated[
    Path | None, typer.Option("--store", help="Map store root (default $LIDIA_STORE or the user data dir).")
]
JsonOption = Annotated[bool, typer.Option("--json", help="Print one JSON document on stdout.")]


def read_lights_file(path: Path) -> list:
    from lidia_cli.files import read_lights_file as read

    return read(path)


def _store(path: Path | None):
    from lidia_core.store import MapStore
    from lidia_service.settings import default_store_root

    return MapStore(path if path is not None else default_store_root())


def open_map(name: str, store: Path | None):
    """A stored map by name; ``demo`` is the built-in demo map."""
    if name == "demo":
        from lidia_core.demo import demo_map

        return demo_map()
    return _store(store).load(name)


def _jsonable(value):
    """JSON has no infinity: −inf (a rank-deficient log-det) travels as null."""
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def _echo_json(document) -> None:
    typer.echo(json.dumps(document, indent=2, allow_nan=False, default=_jsonable))


def _stderr_console():
    from rich.console import Console

    return Console(stderr=True)


def _write_atomic(path: Path, write: Callable[[Path], None]) -> None:
    """Write through a temporary file in the same directory, then rename over ``path``."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(
        dir=path.parent if str(path.parent) else ".", prefix=f".{path.name}.", suffix=path.suffix
    )
    os.close(fd)
    try:
        write(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# ----------------------------------------------------------------------------------------------------------------
# demo
# ----------------------------------------------------------------------------------------------------------------
@app.command()
@translate_errors
def demo(
    as_json: JsonOption = False,
    n_poses: Annotated[int, typer.Option(min=1, max=10000, help="Poses on the ring around the spacecraft.")] = 24,
    n_directions: Annotated[
        int, typer.Option(min=1, max=200000, help="Fibonacci directions for the best view.")
    ] = 1000,
    metric: Annotated[str, typer.Option(help="trace (the paper's), logdet or min_eig.")] = "trace",
) -> None:
    """Score a ring of poses around the built-in spacecraft under several suns; pick the best view at one spot."""
    from lidia_core import best_view, score
    from lidia_core.demo import demo_ring, demo_scene, demo_suns
    from lidia_core.geometry import camera_centers

    scene = demo_scene()
    T_cw = demo_ring(n_poses)
    position = camera_centers(T_cw[:1])[0]
    rows = []
    for name, sun in demo_suns().items():
        result = score(scene.landmarks, scene.scene, scene.camera, T_cw, [sun], metric=metric)
        view = best_view(
            scene.landmarks, scene.scene, scene.camera, position, [sun], n_directions=n_directions, metric=metric
        )
        rows.append(
            {
                "sun": name,
                "sun_direction": sun.direction.tolist(),
                "ring": {
                    "lidia_mean": _jsonable(float(np.mean(result.lidia))),
                    "fif_mean": _jsonable(float(np.mean(result.fif))),
                    "n_fov_mean": float(np.mean(result.n_fov)),
                    "n_geo_mean": float(np.mean(result.n_geo)),
                    "n_lidia_mean": float(np.mean(result.n_lidia)),
                    "lidia": [_jsonable(float(q)) for q in result.lidia],
                    "fif": [_jsonable(float(q)) for q in result.fif],
                },
                "best_view": {
                    predictor: {
                        "direction": choice.direction.tolist(),
                        "roll": choice.roll,
                        "quality": _jsonable(choice.quality),
                        "T_cw": choice.T_cw.tolist(),
                    }
                    for predictor, choice in view.best.items()
                },
            }
        )
    document = {
        "scene": "demo spacecraft",
        "n_landmarks": len(scene.landmarks),
        "n_faces": scene.scene.n_faces,
        "camera": scene.camera.to_dict(),
        "metric": metric,
        "n_poses": n_poses,
        "best_view_position": position.tolist(),
        "n_directions": n_directions,
        "suns": rows,
    }
    if as_json:
        _echo_json(document)
        return
    _print_demo(document)


def _print_demo(doc: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    console.print(
        f"Demo spacecraft: {doc['n_landmarks']} landmarks, {doc['n_faces']} faces; "
        f"{doc['n_poses']} poses on a ring looking at its centre; metric {doc['metric']}."
    )
    ring = Table(title="Ring of poses: mean over poses, per sun")
    for col in ("sun", "LIDIA", "FIF", "LIDIA/FIF", "|P_FoV|", "|P_geo|", "|P_LIDIA|"):
        ring.add_column(col, justify="right" if col != "sun" else "left")
    for row in doc["suns"]:
        r = row["ring"]
        ratio = r["lidia_mean"] / r["fif_mean"] if r["lidia_mean"] is not None and r["fif_mean"] else float("nan")
        ring.add_row(
            row["sun"], _fmt(r["lidia_mean"]), _fmt(r["fif_mean"]), f"{ratio:.2f}",
            f"{r['n_fov_mean']:.0f}", f"{r['n_geo_mean']:.0f}", f"{r['n_lidia_mean']:.0f}",
        )  # fmt: skip
    console.print(ring)
    pos = ", ".join(f"{x:.1f}" for x in doc["best_view_position"])
    views = Table(title=f"Best of {doc['n_directions']} view directions at ({pos})")
    for col in ("sun", "LIDIA picks", "Q_LIDIA", "FIF picks", "Q_FIF"):
        views.add_column(col)
    for row in doc["suns"]:
        b = row["best_view"]
        views.add_row(
            row["sun"], _vec(b["lidia"]["direction"]), _fmt(b["lidia"]["quality"]),
            _vec(b["fif"]["direction"]), _fmt(b["fif"]["quality"]),
        )  # fmt: skip
    console.print(views)


def _fmt(value: float | None) -> str:
    return "-inf" if value is None else f"{value:.3f}"


def _vec(v) -> str:
    return "(" + ", ".join(f"{x:+.2f}" for x in v) + ")"


# ----------------------------------------------------------------------------------------------------------------
# ingest
# ----------------------------------------------------------------------------------------------------------------
def _parse_transform(value: str | None):
    """A 4 × 4 from a JSON file (nested lists) or 16 comma-separated numbers, row-major."""
    if value is None:
        return None
    path = Path(value)
    if path.is_file():
        try:
            matrix = json.loads(path.read_text(encoding="utf-8"))
        except (UnicodeDecodeError, ValueError) as exc:
            raise InvalidInput(str(path), f"transform file is not JSON ({exc})") from None
    else:
        try:
            numbers = [float(x) for x in value.split(",")]
        except ValueError:
            raise InvalidInput("--transform", "expected a JSON file or 16 comma-separated numbers") from None
        if len(numbers) != 16:
            raise InvalidInput("--transform", f"expected 16 numbers (a 4 × 4, row-major), got {len(numbers)}")
        matrix = np.array(numbers).reshape(4, 4)
    from lidia_core.ingest import check_similarity

    return check_similarity(matrix)


def _options(scale, transform, sigma, min_track_length=0, max_reprojection_error=None, delta=None, store=None):
    from lidia_core.ingest import IngestOptions
    from lidia_service.settings import Settings

    return IngestOptions(
        scale=scale,
        transform=_parse_transform(transform),
        sigma=sigma,
        min_track_length=min_track_length,
        max_reprojection_error=float("inf") if max_reprojection_error is None else max_reprojection_error,
        consistency_delta=delta,
        max_file_bytes=Settings().max_upload_bytes,
    )


def _ingest_target(name: str, store: Path | None, replace: bool):
    """The store to ingest into, refusing a bad or taken name before any file is read."""
    from lidia_core.store import check_name

    check_name(name)
    target = _store(store)
    if target.exists(name) and not replace:
        raise MapExists(f"a map named {name!r} already exists (use --replace to overwrite it)")
    return target


def _report_ingest(name: str, manifest: dict, as_json: bool) -> None:
    if as_json:
        _echo_json(manifest)
        return
    c = manifest["counts"]
    line = f"ingested {name!r}: {c['landmarks']} landmarks"
    if manifest["has_mesh"]:
        cons = manifest["consistency"]
        line += (f", mesh of {c['mesh_faces']} faces; {100 * cons['share_within_delta']:.1f}% of landmarks within "
                 f"{cons['delta_m']:.3g} m of the mesh")  # fmt: skip
    else:
        line += ", no mesh (no occlusion or shadows)"
    typer.echo(line)


NameOption = Annotated[str, typer.Option("--name", help="Map name: [a-z0-9][a-z0-9_-]{0,63}.")]
MeshOption = Annotated[Path | None, typer.Option("--mesh", help="Scene mesh: PLY, OBJ, STL, GLB/glTF or OFF.")]
ScaleOption = Annotated[float, typer.Option("--scale", help="Multiply landmarks and mesh by this (model units → m).")]
TransformOption = Annotated[str | None, typer.Option("--transform", help="4 × 4 similarity taking the mesh into the map frame: a JSON file or 16 comma-separated numbers.")]  # fmt: skip
SigmaOption = Annotated[float, typer.Option("--sigma", help="Bearing noise σ, radians.")]
DeltaOption = Annotated[float | None, typer.Option("--delta", help="δ of the map/mesh consistency check, m (default 1% of the mesh diagonal).")]  # fmt: skip
ReplaceOption = Annotated[bool, typer.Option("--replace", help="Overwrite a map of the same name.")]


@ingest_app.command("colmap")
@translate_errors
def ingest_colmap_cmd(
    model_dir: Annotated[Path, typer.Argument(help="COLMAP sparse model folder (text or binary).")],
    name: NameOption,
    mesh: MeshOption = None,
    camera_id: Annotated[
        int | None, typer.Option("--camera-id", help="Which COLMAP camera gives the intrinsics.")
    ] = None,
    camera: Annotated[Path | None, typer.Option("--camera", help="Camera JSON instead of a COLMAP camera.")] = None,
    scale: ScaleOption = 1.0,
    transform: TransformOption = None,
    sigma: SigmaOption = 1.0,
    min_track_length: Annotated[
        int, typer.Option("--min-track-length", min=0, help="Drop points seen in fewer images.")
    ] = 0,
    max_reprojection_error: Annotated[
        float | None, typer.Option("--max-reprojection-error", help="Drop points with a larger mean error, px.")
    ] = None,  # fmt: skip
    delta: DeltaOption = None,
    replace: ReplaceOption = False,
    store: StoreOption = None,
    as_json: JsonOption = False,
) -> None:
    """Ingest a COLMAP model (points3D as landmarks, a COLMAP camera or a camera JSON)."""
    from lidia_core.ingest import ingest_colmap, read_camera_json

    target = _ingest_target(name, store, replace)
    options = _options(scale, transform, sigma, min_track_length, max_reprojection_error, delta)
    cam = read_camera_json(camera) if camera is not None else None
    bundle = ingest_colmap(model_dir, mesh_path=mesh, camera=cam, camera_id=camera_id, options=options)
    _report_ingest(name, target.save(name, bundle, replace=replace), as_json)


@ingest_app.command("points")
@translate_errors
def ingest_points_cmd(
    points: Annotated[Path, typer.Argument(help="Landmarks: PLY point cloud, .npy (L, 3) or CSV x,y,z[,id].")],
    camera: Annotated[Path, typer.Option("--camera", help="Camera JSON: fx, fy, cx, cy, width, height (or K).")],
    name: NameOption,
    mesh: MeshOption = None,
    scale: ScaleOption = 1.0,
    transform: TransformOption = None,
    sigma: SigmaOption = 1.0,
    delta: DeltaOption = None,
    replace: ReplaceOption = False,
    store: StoreOption = None,
    as_json: JsonOption = False,
) -> None:
    """Ingest a point file and a camera, with an optional mesh."""
    from lidia_core.ingest import ingest_points, read_camera_json

    target = _ingest_target(name, store, replace)
    options = _options(scale, transform, sigma, delta=delta)
    bundle = ingest_points(points, camera=read_camera_json(camera), mesh_path=mesh, options=options)
    _report_ingest(name, target.save(name, bundle, replace=replace), as_json)


# ----------------------------------------------------------------------------------------------------------------
# maps
# ----------------------------------------------------------------------------------------------------------------
@maps_app.command("list")
@translate_errors
def maps_list(store: StoreOption = None, as_json: JsonOption = False) -> None:
    """List stored maps; a corrupted entry is listed with its error."""
    entries = _store(store).list()
    if as_json:
        _echo_json([
            {"name": e.name, "ok": e.error is None, "error": e.error,
             "counts": e.manifest["counts"] if e.manifest else None,
             "has_mesh": e.manifest["has_mesh"] if e.manifest else None,
             "created_at": e.manifest.get("created_at") if e.manifest else None}
            for e in entries
        ])  # fmt: skip
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title="Stored maps (plus the built-in 'demo')")
    for col in ("name", "landmarks", "mesh faces", "created", "status"):
        table.add_column(col)
    for e in entries:
        if e.manifest:
            c = e.manifest["counts"]
            table.add_row(e.name, str(c["landmarks"]), str(c["mesh_faces"]) if e.manifest["has_mesh"] else "-",
                          e.manifest.get("created_at", ""), "ok")  # fmt: skip
        else:
            table.add_row(e.name, "", "", "", f"[red]corrupted[/red]: {e.error}")
    Console().print(table)
    for e in entries:
        if e.error:
            typer.echo(f"lidia: warning: {e.error}", err=True)


@maps_app.command("show")
@translate_errors
def maps_show(name: str, store: StoreOption = None) -> None:
    """Print a map's manifest as JSON."""
    if name == "demo":
        _echo_json(open_map("demo", store).manifest)
        return
    _echo_json(_store(store).manifest(name))


@maps_app.command("rm")
@translate_errors
def maps_rm(name: str, store: StoreOption = None) -> None:
    """Remove a stored map."""
    _store(store).delete(name)
    typer.echo(f"removed {name!r}", err=True)


# ----------------------------------------------------------------------------------------------------------------
# score and best-view
# ----------------------------------------------------------------------------------------------------------------
def _read_json_file(path: Path):
    from lidia_core.ingest import check_file
    from lidia_service.settings import Settings

    path = check_file(path, Settings().max_upload_bytes, "JSON")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise InvalidInput(str(path), f"not valid JSON ({exc})") from None


@app.command("score")
@translate_errors
def score_cmd(
    name: Annotated[str, typer.Argument(help="Map name (or 'demo').")],
    poses: Annotated[Path, typer.Option("--poses", help="Poses: the wire JSON, CSV or NPZ.")],
    lights: Annotated[
        Path | None, typer.Option("--lights", help='Lights JSON ({"lights": [...]}); default: the poses file\'s.')
    ] = None,  # fmt: skip
    metric: Annotated[str | None, typer.Option(help="trace, logdet or min_eig.")] = None,
    perturbation: Annotated[str | None, typer.Option(help="world (the paper's) or camera.")] = None,
    camera_frame: Annotated[
        str | None, typer.Option("--camera-frame", help="optical or body (CSV / NPZ poses).")
    ] = None,
    include_landmark_ids: Annotated[bool, typer.Option("--include-landmark-ids", help="Report P_LIDIA's ids.")] = False,
    out: Annotated[Path | None, typer.Option("--out", help="Write results to FILE (.json, .csv or .npz).")] = None,
    store: StoreOption = None,
    as_json: JsonOption = False,
) -> None:
    """Score a batch of poses on a map; a summary table on stderr, results to --out or stdout."""
    from lidia_cli.files import read_poses_file, write_results
    from lidia_service.handlers import score_request
    from lidia_service.schemas import QualityRequest

    request_doc = read_poses_file(poses, camera_frame)
    if lights is not None:
        request_doc["lights"] = read_lights_file(lights)
    for key, value in (("metric", metric), ("perturbation", perturbation)):
        if value is not None:
            request_doc[key] = value
    if include_landmark_ids:
        request_doc["include_landmark_ids"] = True
    from lidia_service.schemas import parse_model

    request = parse_model(QualityRequest, request_doc, str(poses))
    stored = open_map(name, store)
    response = _score_with_progress(stored, request, score_request)
    _summary(response)
    if out is not None:
        _write_atomic(out, lambda tmp: write_results(response, tmp, out.suffix.lower()))
        typer.echo(f"wrote {len(response.results)} results to {out}", err=True)
    if as_json or out is None:
        typer.echo(response.model_dump_json(indent=2))


PROGRESS_CHUNK = 2000


def _score_with_progress(stored, request, handler):
    """Score in chunks of poses with a progress bar on stderr (shown only on a terminal)."""
    from rich.progress import Progress

    n = len(request.poses)
    if n <= PROGRESS_CHUNK:
        return handler(stored, request)
    console = _stderr_console()
    parts = []
    with Progress(console=console, transient=True, disable=not console.is_terminal) as progress:
        task = progress.add_task(f"scoring {n} poses", total=n)
        for a in range(0, n, PROGRESS_CHUNK):
            chunk = request.model_copy(update={"poses": request.poses[a : a + PROGRESS_CHUNK]})
            parts.append(handler(stored, chunk))
            progress.advance(task, len(chunk.poses))
    return parts[0].model_copy(update={"results": [r for p in parts for r in p.results]})


def _summary(response) -> None:
    from rich.table import Table

    keys = ("lidia", "fif", "graded", "n_fov", "n_geo", "n_lidia")
    values = {k: np.array([getattr(r, k) if getattr(r, k) is not None else -np.inf for r in response.results], float)
              for k in keys if k != "graded" or any(r.graded is not None for r in response.results)}  # fmt: skip
    table = Table(title=f"{len(response.results)} poses on {response.map_id!r} ({response.options.metric})")
    for col in ("", "min", "median", "max"):
        table.add_column(col, justify="right")
    for key, arr in values.items():
        if arr.size:
            table.add_row(key, f"{arr.min():.4g}", f"{np.median(arr):.4g}", f"{arr.max():.4g}")
    console = _stderr_console()
    console.print(table)
    if not response.occlusion_modelled:
        console.print("note: this map has no mesh: occlusion and cast shadows are not modelled")


@app.command("best-view")
@translate_errors
def best_view_cmd(
    name: Annotated[str, typer.Argument(help="Map name (or 'demo').")],
    position: Annotated[str, typer.Option("--position", help="Camera position X,Y,Z in the map frame, metres.")],
    lights: Annotated[Path | None, typer.Option("--lights", help='Lights JSON ({"lights": [...]}).')] = None,
    directions: Annotated[int, typer.Option("--directions", min=1, max=1_000_000, help="Fibonacci directions.")] = 1000,
    metric: Annotated[str, typer.Option(help="trace, logdet or min_eig.")] = "trace",
    perturbation: Annotated[str, typer.Option(help="world or camera.")] = "world",
    store: StoreOption = None,
    as_json: JsonOption = False,
) -> None:
    """The best viewing direction from a position, under LIDIA and under FIF."""
    from lidia_service.handlers import best_view_request
    from lidia_service.schemas import BestViewRequest, parse_model

    try:
        xyz = [float(v) for v in position.split(",")]
    except ValueError:
        raise InvalidInput("--position", f"expected X,Y,Z, got {position!r}") from None
    if len(xyz) != 3:
        raise InvalidInput("--position", f"expected three numbers X,Y,Z, got {len(xyz)}")
    doc = {"position": dict(zip("xyz", xyz)), "lights": read_lights_file(lights) if lights else [],
           "n_directions": directions, "metric": metric, "perturbation": perturbation}  # fmt: skip
    request = parse_model(BestViewRequest, doc, "best-view")
    response = best_view_request(open_map(name, store), request)
    if as_json:
        typer.echo(response.model_dump_json(indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"Best of {response.n_orientations} orientations at ({position}) on {response.map_id!r}")
    for col in ("predictor", "quality", "looking along", "roll °", "ROS orientation (x, y, z, w)"):
        table.add_column(col)
    for predictor, choice in response.best.items():
        o = choice.pose["orientation"]
        table.add_row(predictor, _fmt(choice.quality), _vec(choice.direction), f"{choice.roll_deg:.0f}",
                      _vec([o["x"], o["y"], o["z"], o["w"]]))  # fmt: skip
    Console().print(table)


# ----------------------------------------------------------------------------------------------------------------
# serve
# ----------------------------------------------------------------------------------------------------------------
@app.command()
@translate_errors
def serve(
    host: Annotated[str | None, typer.Option(help="Listen address (LIDIA_HOST, default 127.0.0.1).")] = None,
    port: Annotated[int | None, typer.Option(min=0, max=65535, help="HTTP port (LIDIA_PORT, default 8000).")] = None,
    store: StoreOption = None,
    zenoh_config: Annotated[Path | None, typer.Option("--zenoh-config", help="zenoh JSON5 config file.")] = None,
    zenoh_listen: Annotated[
        list[str] | None, typer.Option("--zenoh-listen", help="zenoh endpoint to listen on (repeatable).")
    ] = None,  # fmt: skip
    zenoh_connect: Annotated[
        list[str] | None, typer.Option("--zenoh-connect", help="zenoh endpoint to connect to (repeatable).")
    ] = None,  # fmt: skip
    zenoh_mode: Annotated[str | None, typer.Option("--zenoh-mode", help="peer, client or router.")] = None,
    no_zenoh: Annotated[bool, typer.Option("--no-zenoh", help="Serve REST only.")] = False,
    demo_map_: Annotated[bool, typer.Option("--demo", help="Serve the built-in demo map as 'demo'.")] = False,
) -> None:
    """Run the REST API (uvicorn) and the zenoh queryables in one process over one engine."""
    import uvicorn
    from pydantic import ValidationError

    from lidia_service.app import create_app
    from lidia_service.settings import Settings

    given = sum(x is not None and x != [] for x in (zenoh_config, zenoh_listen, zenoh_connect))
    if zenoh_config is not None and given > 1:
        raise InvalidInput("--zenoh-config", "give either a zenoh config file or --zenoh-listen / --zenoh-connect")
    overrides = {k: v for k, v in {
        "host": host, "port": port, "store": store, "zenoh_config": zenoh_config, "zenoh_listen": zenoh_listen or None,
        "zenoh_connect": zenoh_connect or None, "zenoh_mode": zenoh_mode,
        "zenoh": False if no_zenoh else None, "demo": True if demo_map_ else None}.items() if v is not None}  # fmt: skip
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:
        from lidia_service.schemas import validation_message

        loc, msg = validation_message(exc)
        raise InvalidInput(loc, msg) from None
    if settings.zenoh_config is not None and not settings.zenoh_config.is_file():
        raise InvalidInput(str(settings.zenoh_config), "zenoh config file does not exist")
    typer.echo(f"lidia: serving on http://{settings.host}:{settings.port} (zenoh {'on' if settings.zenoh else 'off'}, "
               f"store {settings.store})", err=True)  # fmt: skip
    uvicorn.run(create_app(settings), host=settings.host, port=settings.port, log_level="info")


# ----------------------------------------------------------------------------------------------------------------
# plan
# ----------------------------------------------------------------------------------------------------------------
def _xyz_option(value: str, name: str) -> dict:
    try:
        xyz = [float(v) for v in value.split(",")]
    except ValueError:
        raise InvalidInput(name, f"expected X,Y,Z, got {value!r}") from None
    if len(xyz) != 3:
        raise InvalidInput(name, f"expected three numbers X,Y,Z, got {len(xyz)}")
    return dict(zip("xyz", xyz))


#: The paper's planning experiment (§VI.C): start +y, goal -y, the sphere moved along +x, suns along ±x and ±z.
PAPER_SUNS = {"sun from +x": (-1.0, 0.0, 0.0), "sun from -x": (1.0, 0.0, 0.0), "sun from +z": (0.0, 0.0, -1.0),
              "sun from -z": (0.0, 0.0, 1.0)}  # fmt: skip


@app.command("plan")
@translate_errors
def plan_cmd(
    name: Annotated[str, typer.Argument(help="Map name (or 'demo').")],
    start: Annotated[
        str | None, typer.Option("--start", help="Start position X,Y,Z (default: centre + radius·e_y).")
    ] = None,
    goal: Annotated[
        str | None, typer.Option("--goal", help="Goal position X,Y,Z (default: centre − radius·e_y).")
    ] = None,
    lights: Annotated[Path | None, typer.Option("--lights", help='Lights JSON ({"lights": [...]}).')] = None,
    mode: Annotated[str, typer.Option(help="sphere (the paper's: poses look at the centre) or box.")] = "sphere",
    center: Annotated[
        str | None,
        typer.Option("--center", help="Sphere centre X,Y,Z (default: the map's centre moved 1.5 m along +x)."),
    ] = None,  # fmt: skip
    radius: Annotated[
        float | None, typer.Option("--radius", help="Sphere radius, m (default: 0.9 × the map's diagonal).")
    ] = None,  # fmt: skip
    box_min: Annotated[str | None, typer.Option("--box-min", help="Box mode: X,Y,Z.")] = None,
    box_max: Annotated[str | None, typer.Option("--box-max", help="Box mode: X,Y,Z.")] = None,
    robot_radius: Annotated[float, typer.Option("--robot-radius", help="Box mode: clearance from the mesh, m.")] = 0.0,
    quality_floor: Annotated[
        float | None, typer.Option("--quality-floor", help="Box mode: least quality of every pose.")
    ] = None,  # fmt: skip
    model: Annotated[str, typer.Option(help="lidia, fif or graded.")] = "lidia",
    iterations: Annotated[int, typer.Option(min=1, max=20000)] = 500,
    seed: Annotated[int, typer.Option()] = 0,
    plot: Annotated[
        Path | None,
        typer.Option(
            "--plot",
            help="Draw the LIDIA and FIF paths under each of the paper's four suns (or the given lights) into this PNG.",
        ),
    ] = None,  # fmt: skip
    store: StoreOption = None,
    as_json: JsonOption = False,
) -> None:
    """Plan a path with RRT* that keeps the camera localizable (eq. 31)."""
    from lidia_service.handlers import plan_request
    from lidia_service.schemas import PlanRequest, parse_model

    stored = open_map(name, store)
    lo, hi = stored.landmarks.points.min(axis=0), stored.landmarks.points.max(axis=0)
    mid = (lo + hi) / 2
    diag = float(np.linalg.norm(hi - lo))
    c = _xyz_option(center, "--center") if center else dict(zip("xyz", (mid + [1.5, 0.0, 0.0]).tolist()))
    r = radius if radius is not None else 0.9 * diag
    c_arr = np.array([c["x"], c["y"], c["z"]])
    doc = {
        "mode": mode, "model": model, "iterations": iterations, "seed": seed,
        "lights": read_lights_file(lights) if lights else [],
        "start": _xyz_option(start, "--start") if start else dict(zip("xyz", (c_arr + [0, r, 0]).tolist())),
        "goal": _xyz_option(goal, "--goal") if goal else dict(zip("xyz", (c_arr - [0, r, 0]).tolist())),
    }  # fmt: skip
    if mode == "sphere":
        doc["sphere"] = {"center": c, "radius": r}
    else:
        doc["box"] = {"min": _xyz_option(box_min or ",".join(map(str, lo - 0.5 * diag)), "--box-min"),
                      "max": _xyz_option(box_max or ",".join(map(str, hi + 0.5 * diag)), "--box-max")}  # fmt: skip
        doc["robot_radius"] = robot_radius
        if quality_floor is not None:
            doc["quality_floor"] = quality_floor
    request = parse_model(PlanRequest, doc, "plan")
    response = plan_request(stored, request)
    if plot is not None:
        _plan_plot(stored, request, plot, lights is not None)
    if as_json:
        typer.echo(response.model_dump_json(indent=2))
        return
    typer.echo(f"{'found' if response.found else 'no'} path on {name!r} under {model.upper()}: {len(response.nodes)} "
               f"poses, cost {response.cost}, length {response.length_m} m, tree {response.tree_size} nodes, "
               f"{response.iterations} iterations, {response.seconds:.2f} s")  # fmt: skip


def _plan_plot(stored, request, out: Path, given_lights: bool) -> None:
    from lidia_core import illumination_mask
    from lidia_core.evaluation.plots import plan_figure
    from lidia_service.handlers import plan_request
    from lidia_service.schemas import lights_from_specs

    cases = {"given lights": request.lights} if given_lights else {
        k: [{"type": "sun", "direction": list(v)}] for k, v in PAPER_SUNS.items()}  # fmt: skip
    panels = []
    for title, specs in cases.items():
        req = request.model_copy(update={"lights": parse_lights(specs)})
        paths = {}
        for model in ("fif", "lidia"):
            res = plan_request(stored, req.model_copy(update={"model": model}))
            paths[model.upper()] = np.array([[n.pose["position"][k] for k in "xyz"] for n in res.nodes]).reshape(-1, 3)
        lit = np.zeros(len(stored.landmarks), dtype=bool)
        for light in lights_from_specs(req.lights):
            if light.frame == "world":
                lit |= illumination_mask(stored.landmarks, stored.scene, light)
        center = request.sphere.center if request.sphere else None
        c = [center.x, center.y, center.z] if center else stored.landmarks.points.mean(axis=0)
        panels.append({"title": title, "landmarks": stored.landmarks.points, "lit": lit, "paths": paths, "center": c})
    plan_figure(panels, out, f"RRT* paths, {request.iterations} iterations, seed {request.seed}")
    typer.echo(f"wrote {out}", err=True)


def parse_lights(specs: list):
    from lidia_service.schemas import LightsFile, parse_model

    return parse_model(LightsFile, {"lights": specs}, "lights").lights


# ----------------------------------------------------------------------------------------------------------------
# eval
# ----------------------------------------------------------------------------------------------------------------
@app.command("eval")
@translate_errors
def eval_cmd(
    scene: Annotated[str, typer.Option("--scene", help="'demo' or a mesh file (PLY, OBJ, STL, GLB, OFF).")] = "demo",
    scale: Annotated[float, typer.Option("--scale", help="Multiply the mesh by this (model units → metres).")] = 1.0,
    quick: Annotated[bool, typer.Option("--quick", help="A small run (under two minutes on two cores).")] = False,
    out: Annotated[Path, typer.Option("--out", help="Output folder: results.json, table.md, PNGs, the map.")] = Path(
        "eval-out"
    ),
    seed: Annotated[int, typer.Option("--seed", help="Seed of every random choice.")] = 0,
) -> None:
    """Reproduce the paper's study: render, build a map, localize, and measure LIDIA against FIF."""
    from rich.progress import Progress

    from lidia_core.demo import demo_camera, spacecraft_mesh
    from lidia_core.evaluation.experiments import EvalConfig, make_scene, run
    from lidia_core.ingest import IngestOptions, read_mesh

    if scene == "demo":
        mesh, name = spacecraft_mesh(), "demo"
    else:
        path = Path(scene)
        IngestOptions(scale=scale)  # validates the scale
        mesh = read_mesh(path)
        mesh.apply_scale(scale)
        name = re.sub(r"[^a-z0-9_-]", "-", path.stem.lower()) or "scene"
    es = make_scene(name, mesh, demo_camera())
    console = _stderr_console()
    with Progress(console=console, transient=True, disable=not console.is_terminal) as progress:
        tasks: dict[str, int] = {}

        def report(stage: str, i: int, n: int) -> None:
            if stage not in tasks:
                tasks[stage] = progress.add_task(stage, total=n)
            progress.update(tasks[stage], completed=i, total=n)

        results = run(es, EvalConfig.make(quick=quick, seed=seed), out, progress=report)
    typer.echo((out / "table.md").read_text())
    typer.echo(f"wrote {out / 'results.json'}, {out / 'table.md'} and the plots in {results['seconds']} s", err=True)


# ----------------------------------------------------------------------------------------------------------------
# sweep
# ----------------------------------------------------------------------------------------------------------------
@app.command("sweep")
@translate_errors
def sweep_cmd(
    name: Annotated[str, typer.Argument(help="Map name (or 'demo').")],
    poses: Annotated[Path, typer.Option("--poses", help="Poses: the wire JSON, CSV or NPZ (as for score).")],
    lights_series: Annotated[
        Path, typer.Option("--lights-series", help='JSON array of light sets: [{"t": "...", "lights": [...]}, ...].')
    ],
    out: Annotated[
        Path | None, typer.Option("--out", help="Rows to FILE (.parquet, .npz or .csv); else CSV on stdout.")
    ] = None,
    scheduler: Annotated[
        str | None,
        typer.Option(
            "--scheduler", envvar="LIDIA_DASK_SCHEDULER", help="Dask scheduler (tcp://HOST:8786); default: in-process."
        ),
    ] = None,
    shared_store: Annotated[
        bool,
        typer.Option("--shared-store", help="The workers read the store at the same path: they load the map from it."),
    ] = False,
    store: StoreOption = None,
    metric: Annotated[str | None, typer.Option(help="trace, logdet or min_eig.")] = None,
    perturbation: Annotated[str | None, typer.Option(help="world (the paper's) or camera.")] = None,
    camera_frame: Annotated[
        str | None, typer.Option("--camera-frame", help="optical or body (CSV / NPZ poses).")
    ] = None,
    block_poses: Annotated[
        int | None, typer.Option("--block-poses", min=1, help="Poses per task (default: ~1 s of work).")
    ] = None,
    connect_timeout: Annotated[
        float, typer.Option("--connect-timeout", min=0.1, help="Seconds to wait for the scheduler.")
    ] = 10.0,
) -> None:
    """Score every pose under every light set of a series, here or on a Dask cluster (pip install "lidia[cluster]").

    Rows are pose-major (pose, t, light_set, lidia, fif, graded, n_fov, n_geo, n_lidia); a pose's occlusion rays
    are cast once for all light sets. Exit code 8: the scheduler cannot be reached.
    """
    from lidia_cli.sweep import EXIT_CLUSTER_UNAVAILABLE, sweep_command
    from lidia_cluster import ClusterUnavailable

    try:
        sweep_command(name, poses, lights_series, out, scheduler, shared_store, store, metric, perturbation,
                      camera_frame, block_poses, connect_timeout, open_map, lambda s: _store(s).root)  # fmt: skip
    except ClusterUnavailable as exc:
        fail(str(exc), EXIT_CLUSTER_UNAVAILABLE)


def main() -> None:
    """Console entry point."""
    app()


if __name__ == "__main__":
    main()
