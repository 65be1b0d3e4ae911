"""The ``lidia`` command.

Results go to stdout (a table, or one JSON document with ``--json``); messages, warnings and progress go to
stderr. The store is ``--store DIR``, else ``$LIDIA_STORE``, else the user's data directory.

Exit codes
----------
0 success · 1 any other failure · 2 usage error (bad option or argument, from click) · 3 invalid input (a file,
field, flag or value that is refused; the message names it) · 4 unknown map · 5 map name taken (use
``--replace``), or the built-in ``demo`` · 6 a stored map is corrupted · 7 an input is over its size limit ·
8 ``serve``: the HTTP address cannot be listened on · 9 ``serve``: the zenoh session cannot open · 10 ``plan``:
no path was found · 11 ``sweep``: the Dask scheduler cannot be reached. ``lidia --help`` shows the same table (:data:`EXIT_CODES_HELP`).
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

from lidia_cli.startup import EXIT_ADDRESS, EXIT_ZENOH  # noqa: F401 (8 and 9: serve's start failures)
from lidia_core import InvalidInput, LidiaError, MapNotFound
from lidia_core.errors import BuiltinMap, MapCorrupt, MapExists, TooLarge

EXIT_FAILURE = 1
EXIT_INVALID_INPUT = 3
EXIT_MAP_NOT_FOUND = 4
EXIT_MAP_EXISTS = 5
EXIT_MAP_CORRUPT = 6
EXIT_TOO_LARGE = 7
EXIT_NO_PATH = 10  # plan: no path was found (the message says why)
EXIT_CLUSTER_UNAVAILABLE = 11  # sweep: the Dask scheduler cannot be reached

_EXIT_CODES = ((MapNotFound, EXIT_MAP_NOT_FOUND), (MapExists, EXIT_MAP_EXISTS), (BuiltinMap, EXIT_MAP_EXISTS), (MapCorrupt, EXIT_MAP_CORRUPT),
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


EXIT_CODES_HELP = (
    "Exit codes: 0 success · 1 any other failure · 2 usage error · 3 invalid input (the message names the file, "
    "field or flag) · 4 unknown map · 5 map name taken, or the built-in demo · 6 a stored map is corrupted · "
    "7 over a size limit · 8 serve: the address cannot be listened on · 9 serve: zenoh cannot start · "
    "10 plan: no path found · 11 sweep: the Dask scheduler cannot be reached."
)


def _print_version(value: bool) -> None:
    if value:
        from lidia_core import __version__

        typer.echo(f"lidia {__version__}")
        raise typer.Exit(0)


@app.callback(epilog=EXIT_CODES_HELP)
def _root(
    version: Annotated[
        bool, typer.Option("--version", metavar="", is_eager=True, callback=_print_version, help="Print the version.")
    ] = False,
) -> None:
    """LIDIA: illumination-aware localization-quality prediction."""


def warn_response(response) -> None:
    """A response's warnings (e.g. "no light: nothing is lit"), one line each on stderr."""
    for warning in getattr(response, "warnings", None) or []:
        typer.echo(f"lidia: warning: {warning}", err=True)


def fail(message: str, code: int) -> None:
    """Print one line on stderr and exit with ``code``."""
    typer.echo(f"lidia: error: {' '.join(str(message).split())}", err=True)
    raise typer.Exit(code)


def check_choice(value: str | None, allowed: tuple[str, ...], flag: str) -> str | None:
    """``value`` if it is one of ``allowed`` (or None); else InvalidInput naming the flag, not a file."""
    if value is not None and value not in allowed:
        raise InvalidInput(flag, f"must be one of {', '.join(allowed)}; got {value!r}")
    return value


METRIC_CHOICES = ("trace", "logdet", "min_eig")
PERTURBATION_CHOICES = ("world", "camera")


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
            except Exception as exc:
                from pydantic import ValidationError

                if not isinstance(exc, ValidationError) or exc.title != "Settings":
                    raise
                from lidia_service.schemas import validation_message

                loc, msg = validation_message(exc)  # a LIDIA_* variable that does not validate
                fail(f"configuration: LIDIA_{loc.upper()}: {msg}", EXIT_INVALID_INPUT)
            finally:
                from lidia_core.ingest import IngestWarning

                for w in caught:
                    if issubclass(w.category, IngestWarning):
                        typer.echo(f"lidia: warning: {w.message}", err=True)

    return wrapper  # type: ignore[return-value]


StoreOption = Annotated[
    Path | None, typer.Option("--store", help="Map store root (default $LIDIA_STORE or the user data dir).")
]
JsonOption = Annotated[bool, typer.Option("--json", metavar="", help="Print one JSON document on stdout.")]
PerturbationOption = Annotated[
    str, typer.Option(help="camera (default: independent of the map's origin) or world (the paper's).")
]
LightingOption = Annotated[
    str, typer.Option(help="side (default: a light reaches one side of a surface) or paper (eq. 22-26 as written).")
]


def read_lights_file(path: Path) -> list:
    from lidia_cli.files import read_lights_file as read

    return read(path)


def _store(path: Path | None):
    from lidia_core.store import MapStore

    if path is None:
        from lidia_service.settings import default_store_root  # pydantic-settings: only when the default is needed

        path = default_store_root()
    return MapStore(path)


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


def check_out_path(path: Path) -> Path:
    """An output file whose folder exists (InvalidInput, exit 3, otherwise): checked before the work starts."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise InvalidInput(str(path), f"the folder {folder} does not exist")
    if path.is_dir():
        raise InvalidInput(str(path), "is a folder; give a file name")
    return path


def _write_atomic(path: Path, write: Callable[[Path], None]) -> None:
    """Write through a temporary file in the same directory, then rename over ``path``."""
    path = check_out_path(path)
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
    perturbation: PerturbationOption = "camera",
    lighting: LightingOption = "side",
) -> None:
    """Score a ring of poses around the built-in spacecraft under several suns; pick the best view at one spot."""
    check_choice(metric, METRIC_CHOICES, "--metric")
    from lidia_core import best_view, score
    from lidia_core.demo import demo_map, demo_ring, demo_suns
    from lidia_core.geometry import camera_centers

    scene = demo_map()  # with the landmarks' normals: the side-aware rule applies
    T_cw = demo_ring(n_poses)
    position = camera_centers(T_cw[:1])[0]
    options = {"metric": metric, "perturbation": perturbation, "lighting": lighting, "normals": scene.normals}
    rows = []
    for name, sun in demo_suns().items():
        result = score(scene.landmarks, scene.scene, scene.camera, T_cw, [sun], **options)
        view = best_view(scene.landmarks, scene.scene, scene.camera, position, [sun], n_directions=n_directions,
                         **options)  # fmt: skip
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
        "perturbation": perturbation,
        "lighting": lighting,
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
        f"{doc['n_poses']} poses on a ring looking at its centre; metric {doc['metric']}, perturbation "
        f"{doc['perturbation']}, lighting {doc['lighting']}."
    )
    ring = Table(title="Ring of poses: mean over poses, per sun")
    for col in ("sun", "LIDIA", "FIF", "LIDIA/FIF", "|P_FoV|", "|P_geo|", "|P_LIDIA|"):
        ring.add_column(col, justify="right" if col != "sun" else "left")
    for row in doc["suns"]:
        r = row["ring"]
        # A ratio of log-dets means nothing (and a rank-deficient mean is -inf): ratios of trace and min_eig only.
        meaningful = doc["metric"] != "logdet" and r["lidia_mean"] is not None and r["fif_mean"]
        ratio = f"{r['lidia_mean'] / r['fif_mean']:.2f}" if meaningful else "–"
        ring.add_row(
            row["sun"], _fmt(r["lidia_mean"]), _fmt(r["fif_mean"]), ratio,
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
    return "rank-deficient" if value is None else f"{value:.3f}"  # None: a log-det of -inf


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
        from lidia_core.jsonio import loads

        matrix = loads(path.read_bytes(), str(path))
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

    settings = Settings()
    return IngestOptions(
        scale=scale,
        transform=_parse_transform(transform),
        sigma=sigma,
        min_track_length=min_track_length,
        max_reprojection_error=float("inf") if max_reprojection_error is None else max_reprojection_error,
        consistency_delta=delta,
        max_file_bytes=settings.max_upload_bytes,
        max_landmarks=settings.max_landmarks,
        max_faces=settings.max_faces,
    )


def _ingest(kind: str, source: Path, name: str, store: Path | None, replace: bool, inputs: Callable[[], dict]):
    """Ingest through the engine (:meth:`Engine.create_map`), refusing a bad or taken name before any file is read;
    one line per stage on stderr when it is not a terminal. ``inputs()`` reads the options and the camera: the
    keyword arguments of ``create_map``."""
    engine = local_engine(store)
    engine.check_new_map(name, replace, "--replace")
    lines = _log_lines("ingest")
    manifest = engine.create_map(name, kind, source, replace=replace, progress=lines, **inputs())
    if lines is not None:
        lines.finish()
    return manifest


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


NameOption = Annotated[str, typer.Option("--name", help="Map name, a slug: \\[a-z0-9]\\[a-z0-9_-]{0,63}.")]
MeshOption = Annotated[Path | None, typer.Option("--mesh", help="Scene mesh: PLY, OBJ, STL, GLB/glTF or OFF.")]
ScaleOption = Annotated[float, typer.Option("--scale", help="Multiply landmarks and mesh by this (model units → m).")]
TransformOption = Annotated[str | None, typer.Option("--transform", help="4 × 4 similarity taking the mesh into the map frame: a JSON file or 16 comma-separated numbers.")]  # fmt: skip
SigmaOption = Annotated[float, typer.Option("--sigma", help="Bearing noise σ, radians.")]
DeltaOption = Annotated[float | None, typer.Option("--delta", help="δ of the map/mesh consistency check, m (default 1% of the mesh diagonal).")]  # fmt: skip
ReplaceOption = Annotated[bool, typer.Option("--replace", metavar="", help="Overwrite a map of the same name.")]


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
    from lidia_core.ingest import read_camera_json

    manifest = _ingest("colmap", model_dir, name, store, replace, lambda: dict(
        options=_options(scale, transform, sigma, min_track_length, max_reprojection_error, delta), mesh_path=mesh,
        camera=read_camera_json(camera) if camera is not None else None, camera_id=camera_id))  # fmt: skip
    _report_ingest(name, manifest, as_json)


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
    from lidia_core.ingest import read_camera_json

    manifest = _ingest("points", points, name, store, replace, lambda: dict(
        options=_options(scale, transform, sigma, delta=delta), mesh_path=mesh, camera=read_camera_json(camera)))
    _report_ingest(name, manifest, as_json)


def _log_lines(command: str):
    """One line per stage on stderr when it is not a terminal (a log); None on a terminal."""
    if _stderr_console().is_terminal:
        return None
    from lidia_cli.progress import StageLines

    return StageLines(command)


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
    from lidia_core.jsonio import loads

    return loads(path.read_bytes(), str(path))


@app.command("score")
@translate_errors
def score_cmd(
    name: Annotated[str, typer.Argument(help="Map name (or 'demo').")],
    poses: Annotated[Path | None, typer.Option("--poses", help="Poses: the wire JSON, CSV or NPZ.")] = None,
    poses_from_colmap: Annotated[
        Path | None,
        typer.Option("--poses-from-colmap", help="Score the registered images of a COLMAP model folder instead."),
    ] = None,  # fmt: skip
    lights: Annotated[
        Path | None, typer.Option("--lights", help='Lights JSON ({"lights": [...]}); default: the poses file\'s.')
    ] = None,  # fmt: skip
    metric: Annotated[str | None, typer.Option(help="trace, logdet or min_eig.")] = None,
    perturbation: Annotated[
        str | None, typer.Option(help="camera (default: independent of the map's origin) or world (the paper's).")
    ] = None,
    lighting: Annotated[
        str | None, typer.Option(help="side (default: lights reach one side of a surface) or paper.")
    ] = None,
    camera_frame: Annotated[
        str | None, typer.Option("--camera-frame", help="optical or body (CSV / NPZ poses).")
    ] = None,
    include_landmark_ids: Annotated[bool, typer.Option("--include-landmark-ids", metavar="", help="Report P_LIDIA's ids.")] = False,
    visibility: Annotated[
        str, typer.Option("--visibility", help="exact, or fast: cull hidden landmarks in bulk first (large open maps).")
    ] = "exact",
    out: Annotated[Path | None, typer.Option("--out", help="Write results to FILE (.json, .csv or .npz).")] = None,
    store: StoreOption = None,
    as_json: JsonOption = False,
) -> None:
    """Score a batch of poses on a map; a summary table on stderr, results to --out or stdout."""
    check_choice(metric, METRIC_CHOICES, "--metric")
    check_choice(perturbation, PERTURBATION_CHOICES, "--perturbation")
    check_choice(camera_frame, ("optical", "body"), "--camera-frame")
    from lidia_cli.files import read_pose_arrays, write_results
    from lidia_service.handlers import quality_response, request_options
    from lidia_service.schemas import QualityRequest, parse_model

    if out is not None:
        check_out_path(out)
    if (poses is None) == (poses_from_colmap is None):
        raise InvalidInput("--poses", "give exactly one of --poses FILE or --poses-from-colmap DIR")
    if poses_from_colmap is not None:
        from lidia_core.ingest import read_colmap

        if camera_frame not in (None, "optical"):
            raise InvalidInput("--camera-frame", "COLMAP poses are of the optical frame (cam_from_world)")

        model = read_colmap(poses_from_colmap)
        if not model.image_names:
            raise InvalidInput(str(poses_from_colmap), "the COLMAP model has no registered image")
        T_cw, request_doc = np.asarray(model.image_T_cw, dtype=np.float64).reshape(-1, 4, 4), {"camera_frame": "optical"}
        typer.echo(f"scoring the {len(model.image_names)} registered images of {poses_from_colmap} "
                   f"({model.image_names[0]} ... {model.image_names[-1]}), in image-id order", err=True)  # fmt: skip
        poses = poses_from_colmap
    else:
        T_cw, request_doc = read_pose_arrays(poses, camera_frame)
    if lights is not None:
        request_doc["lights"] = read_lights_file(lights)
    for key, value in (("metric", metric), ("perturbation", perturbation), ("lighting", lighting)):
        if value is not None:
            request_doc[key] = value
    request_doc["visibility"] = visibility
    if include_landmark_ids:
        request_doc["include_landmark_ids"] = True
    request = parse_model(QualityRequest, {**request_doc, "poses": []}, str(poses))  # the lights and options
    options = request_options(request)
    stored, result = _score_with_progress(local_engine(store), name, T_cw, request.lights, options)
    response = quality_response(stored, result, options, request.camera_frame, request.lights)
    _summary(response)
    warn_response(response)
    if out is not None:
        _write_atomic(out, lambda tmp: write_results(response, tmp, out.suffix.lower()))
        typer.echo(f"wrote {len(response.results)} results to {out}", err=True)
    if as_json or out is None:
        typer.echo(response.model_dump_json(indent=2))


PROGRESS_CHUNK = 2000


def _score_with_progress(engine, name: str, T_cw: np.ndarray, lights: list, options):
    """The engine's scores of poses ``T_cw (B, 4, 4)`` in chunks of PROGRESS_CHUNK poses (the light masks cast once
    for all of them), with a progress bar on a terminal, else one line at the start and one at the end."""
    from rich.progress import Progress

    n = int(T_cw.shape[0])
    if n <= PROGRESS_CHUNK:
        return engine.score_poses(name, T_cw, lights, options)
    console = _stderr_console()
    if not console.is_terminal:  # a log: one line at the start and one at the end
        from lidia_cli.progress import StageLines

        lines = StageLines("score")
        lines(f"scoring {n} poses", 0, n)
        scored = engine.score_poses(name, T_cw, lights, options, chunk_poses=PROGRESS_CHUNK)
        lines(f"scoring {n} poses", n, n)
        return scored
    with Progress(console=console, transient=True) as progress:
        task = progress.add_task(f"scoring {n} poses", total=n)
        return engine.score_poses(name, T_cw, lights, options, chunk_poses=PROGRESS_CHUNK,
                                  progress=lambda done, total: progress.update(task, completed=done))  # fmt: skip


def local_engine(store: Path | None):
    """The engine over the local store, with the built-in demo map and without the service's request limits (a
    user's own machine and files): what the CLI's scoring, best-view and plan commands call."""
    from lidia_service.engine import Engine
    from lidia_service.settings import Settings, default_store_root

    unlimited = 1 << 62
    return Engine(Settings(store=store if store is not None else default_store_root(), demo=True, zenoh=False,
                           max_poses=unlimited, max_score_work=unlimited, max_view_work=unlimited,
                           max_orientations=unlimited, max_plan_work=unlimited, operation_timeout_s=1e9))  # fmt: skip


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
    if response.lighting_applied != response.options.lighting:
        console.print("note: this map has no normals: the paper's lighting rule applies (a light behind an open "
                      "surface lights it)")  # fmt: skip
    inside = [i for i, r in enumerate(response.results) if r.inside_mesh]
    if inside:
        console.print(f"warning: {len(inside)} poses have their camera inside a closed part of the mesh (the first "
                      f"is pose {inside[0]}): they see only the inside of a body")  # fmt: skip


@app.command("best-view")
@translate_errors
def best_view_cmd(
    name: Annotated[str, typer.Argument(help="Map name (or 'demo').")],
    position: Annotated[str, typer.Option("--position", help="Camera position X,Y,Z in the map frame, metres.")],
    lights: Annotated[Path | None, typer.Option("--lights", help='Lights JSON ({"lights": [...]}).')] = None,
    directions: Annotated[int, typer.Option("--directions", min=1, max=200_000, help="Fibonacci directions (1 to 200,000).")] = 1000,
    metric: Annotated[str, typer.Option(help="trace, logdet or min_eig.")] = "trace",
    perturbation: PerturbationOption = "camera",
    lighting: LightingOption = "side",
    visibility: Annotated[
        str, typer.Option("--visibility", help="exact, or fast: cull hidden landmarks in bulk first (large open maps).")
    ] = "exact",
    rolls: Annotated[
        str | None,
        typer.Option("--rolls", help="Rolls to try, degrees, comma-separated (default 0 for a square image, else 0,45,90,135)."),
    ] = None,  # fmt: skip
    store: StoreOption = None,
    as_json: JsonOption = False,
) -> None:
    """The best viewing direction from a position, under LIDIA and under FIF."""
    check_choice(metric, METRIC_CHOICES, "--metric")
    check_choice(perturbation, PERTURBATION_CHOICES, "--perturbation")
    from lidia_service.schemas import BestViewRequest, parse_model

    try:
        xyz = [float(v) for v in position.split(",")]
    except ValueError:
        raise InvalidInput("--position", f"expected X,Y,Z, got {position!r}") from None
    if len(xyz) != 3:
        raise InvalidInput("--position", f"expected three numbers X,Y,Z, got {len(xyz)}")
    doc = {"position": dict(zip("xyz", xyz)), "lights": read_lights_file(lights) if lights else [],
           "n_directions": directions, "metric": metric, "perturbation": perturbation,
           "lighting": lighting, "visibility": visibility}  # fmt: skip
    if rolls is not None:
        try:
            doc["rolls_deg"] = [float(v) for v in rolls.split(",")]
        except ValueError:
            raise InvalidInput("--rolls", f"expected comma-separated degrees, got {rolls!r}") from None
    request = parse_model(BestViewRequest, doc, "best-view")
    response = local_engine(store).best_view(name, request)
    warn_response(response)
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
    no_zenoh: Annotated[bool, typer.Option("--no-zenoh", metavar="", help="Serve REST only.")] = False,
    demo_map_: Annotated[bool, typer.Option("--demo", metavar="", help="Serve the built-in demo map as 'demo'.")] = False,
    view: Annotated[str | None, typer.Option("--view", help="Also show this map's 3D view (needs [view]).")] = None,
    view_port: Annotated[int, typer.Option("--view-port", min=0, max=65535, help="Port of the 3D view.")] = 8080,
    allow_open_writes: Annotated[
        bool, typer.Option("--allow-open-writes", metavar="", help="Listen beyond loopback without LIDIA_API_TOKEN (writes open).")
    ] = False,  # fmt: skip
) -> None:
    """Run the REST API (uvicorn) and the zenoh queryables in one process over one engine.

    A --host other than loopback needs LIDIA_API_TOKEN (creating and deleting maps), unless --allow-open-writes.
    """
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
    if settings.api_token is None and not allow_open_writes and not _is_loopback(settings.host):
        raise InvalidInput("--host", f"{settings.host} is reachable from other machines: set LIDIA_API_TOKEN so "
                           "that only its holders create and delete maps (or pass --allow-open-writes)")  # fmt: skip
    from lidia_cli.startup import StartupError, bind_http, http_address, open_zenoh

    sock = session = None
    try:  # everything that can refuse to start, before any "serving" line
        sock = bind_http(settings.host, settings.port)
        session, locators = open_zenoh(settings) if settings.zenoh else (None, [])
    except StartupError as exc:
        if sock is not None:
            sock.close()
        fail(str(exc), exc.code)
    address = http_address(sock)
    typer.echo(f"lidia: REST on {address} (OpenAPI {address}/openapi.json; /docs and /redoc need a network)", err=True)
    if session is not None:
        where = ", ".join(locators) if locators else "no endpoint of its own (it connects out)"
        typer.echo(f"lidia: zenoh {settings.zenoh_mode} session listening on {where}; keys lidia/v1/maps/**", err=True)
    typer.echo(f"lidia: serving on {address} (zenoh {'on' if settings.zenoh else 'off'}, store {settings.store})",
               err=True)  # fmt: skip
    engine = None
    if view is not None:  # the read-only 3D view, on its own port, over the service's engine and cache
        from lidia_service.engine import Engine
        from lidia_view.app import View

        engine = Engine(settings)
        url = View(engine, view, host=settings.host, port=view_port).start().url
        typer.echo(f"lidia: 3D view of {view!r} on {url}", err=True)
    server = uvicorn.Server(uvicorn.Config(create_app(settings, engine, zenoh_session=session), log_level="info"))
    try:
        server.run(sockets=[sock])
    finally:
        sock.close()
        if session is not None:
            session.close()


def _is_loopback(host: str) -> bool:
    """Whether ``host`` is a loopback address (127.0.0.0/8, ::1) or ``localhost``."""
    import ipaddress

    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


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
    orientation: Annotated[
        str | None, typer.Option(help="Box mode: each pose looks at --target ('target', default) or its best view ('best_view').")
    ] = None,  # fmt: skip
    target: Annotated[
        str | None, typer.Option("--target", help="Box mode: the point X,Y,Z every pose looks at (default: the box's centre).")
    ] = None,  # fmt: skip
    step_deg: Annotated[
        float | None, typer.Option("--step-deg", help="Sphere mode: RRT* step, degrees (default 8.6).")
    ] = None,  # fmt: skip
    step_m: Annotated[float | None, typer.Option("--step-m", help="Box mode: RRT* step, m (default 1).")] = None,
    epsilon: Annotated[
        float | None, typer.Option("--epsilon", help="ε of the cost, eq. (31): length / (ε + Σ quality) (default 1e-3).")
    ] = None,  # fmt: skip
    iterations: Annotated[int, typer.Option(min=1, max=20000, help="RRT* iterations (samples drawn), 1 to 20,000.")] = 500,
    seed: Annotated[int, typer.Option(help="Seed of the samples (LIDIA and FIF draw the same ones).")] = 0,
    visibility: Annotated[
        str, typer.Option("--visibility", help="exact, or fast: cull hidden landmarks in bulk first (large open maps).")
    ] = "exact",
    perturbation: PerturbationOption = "camera",
    lighting: LightingOption = "side",
    plot: Annotated[
        Path | None,
        typer.Option(
            "--plot",
            help="Draw the LIDIA and FIF paths under each of the paper's four suns (or the given lights) into this PNG.",
        ),
    ] = None,  # fmt: skip
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Write the path to FILE: .json (nav_msgs/Path-shaped) or .csv (x,y,z,qx,qy,qz,qw,quality)."),
    ] = None,  # fmt: skip
    store: StoreOption = None,
    as_json: JsonOption = False,
) -> None:
    """Plan a path with RRT* that keeps the camera localizable (eq. 31)."""
    if out is not None and out.suffix.lower() not in (".json", ".csv"):
        raise InvalidInput("--out", f"unsupported path file type {out.suffix!r} (use .json or .csv)")
    if out is not None and plot is not None and lights is None:
        raise InvalidInput("--out", "with --plot and no --lights the plot makes eight paths: give --lights for one")
    check_choice(mode, ("sphere", "box"), "--mode")
    check_choice(model, ("lidia", "fif", "graded"), "--model")
    check_choice(orientation, ("target", "best_view"), "--orientation")
    from lidia_service.handlers import resolve_plan_request
    from lidia_service.schemas import PlanRequest, parse_model

    engine = local_engine(store)
    stored = engine.get_map(name)
    # Only what was given: the defaults (sphere, start, goal, box) are the service's (resolve_plan_request).
    given = {"start": start and _xyz_option(start, "--start"), "goal": goal and _xyz_option(goal, "--goal"),
             "target": target and _xyz_option(target, "--target"), "step_deg": step_deg, "step_m": step_m,
             "epsilon": epsilon, "orientation": orientation}  # fmt: skip
    doc = {"mode": mode, "model": model, "iterations": iterations, "seed": seed, "visibility": visibility,
           "perturbation": perturbation, "lighting": lighting,
           "lights": read_lights_file(lights) if lights else [], **{k: v for k, v in given.items() if v is not None}}  # fmt: skip
    sphere = {"center": center and _xyz_option(center, "--center"), "radius": radius}
    if mode == "sphere" and any(v is not None for v in sphere.values()):
        doc["sphere"] = {k: v for k, v in sphere.items() if v is not None}
    if mode == "box":
        if center or radius is not None:  # the sphere still gives the default start and goal
            doc["sphere"] = {k: v for k, v in sphere.items() if v is not None}
        box = {"min": box_min and _xyz_option(box_min, "--box-min"), "max": box_max and _xyz_option(box_max, "--box-max")}
        doc["box"] = {k: v for k, v in box.items() if v}
        doc["robot_radius"] = robot_radius
        if quality_floor is not None:
            doc["quality_floor"] = quality_floor
    request = resolve_plan_request(stored, parse_model(PlanRequest, doc, "plan"))
    if plot is not None:
        check_out_path(plot)
    if plot is not None:
        from lidia_core.evaluation import require_extras

        require_extras("matplotlib", what="lidia plan --plot")
    if plot is not None and lights is None:
        # The figure plans under the paper's four suns: so does the summary (a plan without lights means nothing).
        plans = _plan_plot(stored, request, plot, False)
        if as_json:
            typer.echo(json.dumps([{"lights": title, **r.model_dump(mode="json")} for title, r in plans], indent=2))
        else:
            for title, response in plans:
                typer.echo(f"{title}: {_plan_line(name, response)}")
        return
    response = engine.plan(name, request)
    warn_response(response)
    if plot is not None:
        _plan_plot(stored, request, plot, True)
    if out is not None and response.found:
        from lidia_cli.files import write_path

        _write_atomic(out, lambda tmp: write_path(response, tmp, out.suffix.lower()))
        typer.echo(f"wrote the path's {len(response.nodes)} poses to {out}", err=True)
    if as_json:
        typer.echo(response.model_dump_json(indent=2))
    elif response.found:
        typer.echo(_plan_line(name, response))
    if not response.found:
        fail(f"no path on {name!r}: {response.reason}", EXIT_NO_PATH)


def _plan_line(name: str, response) -> str:
    if not response.found:
        return f"no path on {name!r} under {response.model.upper()}: {response.reason}"
    return (f"path on {name!r} under {response.model.upper()}: {len(response.nodes)} poses, cost {response.cost:.6g}, "
            f"length {response.length_m:.3f} m, tree {response.tree_size} nodes, {response.iterations} iterations, "
            f"{response.seconds:.2f} s")  # fmt: skip


def _plan_plot(stored, request, out: Path, given_lights: bool) -> None:
    from lidia_core import illumination_mask
    from lidia_core.evaluation.plots import plan_figure
    from lidia_service.handlers import plan_request
    from lidia_service.schemas import lights_from_specs

    cases = {"given lights": request.lights} if given_lights else {
        k: [{"type": "sun", "direction": list(v)}] for k, v in PAPER_SUNS.items()}  # fmt: skip
    from lidia_cli.progress import StageLines

    panels, responses = [], []
    lines = StageLines("plan --plot") if not _stderr_console().is_terminal else None
    fif = None  # FIF is geometry alone: no light changes its plan (the same samples, the same qualities)
    for title, specs in cases.items():
        req = request.model_copy(update={"lights": parse_lights(specs)})
        paths = {}
        if lines is not None:
            lines(f"plans under {title}", 0, 2)
        for model in ("fif", "lidia"):
            if model == "fif" and fif is not None:
                res = fif
            else:
                res = plan_request(stored, req.model_copy(update={"model": model}))
            if model == "fif":
                fif = res
            if lines is not None:
                lines(f"plans under {title}", len(paths) + 1, 2)
            responses.append((title, res))
            paths[model.upper()] = np.array([[n.pose["position"][k] for k in "xyz"] for n in res.nodes]).reshape(-1, 3)
        lit = np.zeros(len(stored.landmarks), dtype=bool)
        for light in lights_from_specs(req.lights):
            if light.frame == "world":
                lit |= illumination_mask(stored.landmarks, stored.scene, light)
        center = request.sphere.center if request.sphere else None
        c = [center.x, center.y, center.z] if center else stored.landmarks.points.mean(axis=0)
        panels.append({"title": title, "landmarks": stored.landmarks.points, "lit": lit, "paths": paths, "center": c})
    plan_figure(panels, out, f"RRT* paths, {request.iterations} iterations, seed {request.seed}")
    if lines is not None:
        lines.finish()
    typer.echo(f"wrote {out}", err=True)
    return responses


def parse_lights(specs: list):
    from lidia_service.schemas import LightsFile, parse_model

    return parse_model(LightsFile, {"lights": specs}, "lights").lights


# ----------------------------------------------------------------------------------------------------------------
# view
# ----------------------------------------------------------------------------------------------------------------
@app.command("view")
@translate_errors
def view_cmd(
    name: Annotated[str, typer.Argument(help="Map name (or 'demo').")],
    lights: Annotated[Path | None, typer.Option("--lights", help='Lights JSON ({"lights": [...]}).')] = None,
    poses: Annotated[Path | None, typer.Option("--poses", help="Poses file; default a ring.")] = None,
    best_view: Annotated[str | None, typer.Option("--best-view", help="Show the best views from X,Y,Z.")] = None,
    plan: Annotated[Path | None, typer.Option("--plan", help="A plan (lidia plan --json) or poses JSON.")] = None,
    host: Annotated[str, typer.Option(help="Listen address.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(min=0, max=65535, help="HTTP port of the view.")] = 8080,
    duration: Annotated[float, typer.Option(min=0, help="Stop after this many seconds (0: until Ctrl-C).")] = 0.0,
    store: StoreOption = None,
) -> None:
    """A 3D view in the browser: the map, the lights, what each pose sees, best views, a plan (needs [view])."""
    from lidia_cli.files import read_poses_file
    from lidia_view.model import read_plan
    from lidia_view.run import run_view, view_engine

    doc = read_poses_file(poses) if poses else None
    xyz = _xyz_option(best_view, "--best-view") if best_view else None
    run_view(view_engine(store), name, duration=duration, host=host, port=port,
             poses=doc["poses"] if doc else None, camera_frame=doc.get("camera_frame", "optical") if doc else "optical",
             lights=read_lights_file(lights) if lights else (doc or {}).get("lights", []),
             best_view_at=[xyz[k] for k in "xyz"] if xyz else None, plan=read_plan(plan) if plan else None)  # fmt: skip


# ----------------------------------------------------------------------------------------------------------------
# eval
# ----------------------------------------------------------------------------------------------------------------
@app.command("eval")
@translate_errors
def eval_cmd(
    scene: Annotated[str, typer.Option("--scene", help="'demo' or a mesh file (PLY, OBJ, STL, GLB, OFF).")] = "demo",
    scale: Annotated[float, typer.Option("--scale", help="Multiply the mesh by this (model units → metres).")] = 1.0,
    quick: Annotated[bool, typer.Option("--quick", metavar="", help="A smoke run of every stage, at half the image resolution (about 10 s on two cores).")] = False,
    out: Annotated[Path, typer.Option("--out", help="Output folder: results.json, table.md, PNGs, the map.")] = Path(
        "eval-out"
    ),
    seed: Annotated[int, typer.Option("--seed", help="Seed of every random choice.")] = 0,
) -> None:
    """Reproduce the paper's study: render, build a map, localize, and measure LIDIA against FIF.

    Needs the evaluation extra: pip install 'lidia[eval]' (OpenCV, matplotlib).
    """
    from rich.progress import Progress

    from lidia_core.evaluation import require_extras

    require_extras("cv2", "matplotlib", what="lidia eval")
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
    cfg = EvalConfig.make(quick=quick, seed=seed)
    es = make_scene(name, mesh, demo_camera())
    console = _stderr_console()
    if not console.is_terminal:  # a log: one line per stage (bars on a terminal only)
        from lidia_cli.progress import StageLines

        lines = StageLines("eval")
        results = run(es, cfg, out, progress=lines)
        lines.finish()
        typer.echo((out / "table.md").read_text())
        typer.echo(f"wrote {out / 'results.json'}, {out / 'table.md'} and the plots in {results['seconds']} s", err=True)
        return
    with Progress(console=console, transient=True, disable=not console.is_terminal) as progress:
        tasks: dict[str, int] = {}

        def report(stage: str, i: int, n: int) -> None:
            if stage not in tasks:
                tasks[stage] = progress.add_task(stage, total=n)
            progress.update(tasks[stage], completed=i, total=n)

        results = run(es, cfg, out, progress=report)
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
    from lidia_cli.sweep import sweep_command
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
