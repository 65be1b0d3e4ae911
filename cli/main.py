"""The ``lidia`` command.

Results go to stdout (a table, or one JSON document with ``--json``); messages and progress go to stderr.

Exit codes
----------
0 success · 2 usage error (bad option or argument, from click) · 3 invalid input (a file, field or value
that the core refuses; the message names it) · 4 unknown map · 1 any other failure.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Callable
from typing import Annotated, TypeVar

import numpy as np
import typer

from lidia_core import InvalidInput, LidiaError, MapNotFound

EXIT_INVALID_INPUT = 3
EXIT_MAP_NOT_FOUND = 4
EXIT_FAILURE = 1

app = typer.Typer(
    name="lidia",
    help="Predict how well a camera will localize from a pose, under a given light.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _root() -> None:
    """LIDIA: illumination-aware localization-quality prediction. Exit codes: 0 ok, 1 failure, 2 usage,
    3 invalid input, 4 unknown map."""


def fail(message: str, code: int) -> None:
    """Print one line on stderr and exit with ``code``."""
    typer.echo(f"lidia: error: {message}", err=True)
    raise typer.Exit(code)


F = TypeVar("F", bound=Callable)


def translate_errors(command: F) -> F:
    """Turn the core's errors into one line on stderr and the documented exit code."""

    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        try:
            return command(*args, **kwargs)
        except MapNotFound as exc:
            fail(str(exc), EXIT_MAP_NOT_FOUND)
        except InvalidInput as exc:
            fail(str(exc), EXIT_INVALID_INPUT)
        except LidiaError as exc:
            fail(str(exc), EXIT_FAILURE)

    return wrapper  # type: ignore[return-value]


def _float(value: float) -> float | None:
    """JSON has no infinity: −inf (a rank-deficient log-det) travels as null."""
    return float(value) if np.isfinite(value) else None


@app.command()
@translate_errors
def demo(
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON document instead of tables.")] = False,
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
                    "lidia_mean": _float(np.mean(result.lidia)),
                    "fif_mean": _float(np.mean(result.fif)),
                    "n_fov_mean": float(np.mean(result.n_fov)),
                    "n_geo_mean": float(np.mean(result.n_geo)),
                    "n_lidia_mean": float(np.mean(result.n_lidia)),
                    "lidia": [_float(q) for q in result.lidia],
                    "fif": [_float(q) for q in result.fif],
                },
                "best_view": {
                    name_: {
                        "direction": choice.direction.tolist(),
                        "roll": choice.roll,
                        "quality": _float(choice.quality),
                        "T_cw": choice.T_cw.tolist(),
                    }
                    for name_, choice in view.best.items()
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
        typer.echo(json.dumps(document, indent=2))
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
            row["sun"],
            _fmt(r["lidia_mean"]),
            _fmt(r["fif_mean"]),
            f"{ratio:.2f}",
            f"{r['n_fov_mean']:.0f}",
            f"{r['n_geo_mean']:.0f}",
            f"{r['n_lidia_mean']:.0f}",
        )
    console.print(ring)
    pos = ", ".join(f"{x:.1f}" for x in doc["best_view_position"])
    views = Table(title=f"Best of {doc['n_directions']} view directions at ({pos})")
    for col in ("sun", "LIDIA picks", "Q_LIDIA", "FIF picks", "Q_FIF"):
        views.add_column(col)
    for row in doc["suns"]:
        b = row["best_view"]
        views.add_row(
            row["sun"],
            _vec(b["lidia"]["direction"]),
            _fmt(b["lidia"]["quality"]),
            _vec(b["fif"]["direction"]),
            _fmt(b["fif"]["quality"]),
        )
    console.print(views)


def _fmt(value: float | None) -> str:
    return "-inf" if value is None else f"{value:.3f}"


def _vec(v) -> str:
    return "(" + ", ".join(f"{x:+.2f}" for x in v) + ")"


def main() -> None:
    """Console entry point."""
    app()


if __name__ == "__main__":
    main()
