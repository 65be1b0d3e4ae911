"""``lidia sweep``: every pose of a poses file under every light set of a series, here or on a Dask cluster.

The series file is a JSON array of light sets, one per time step, ``t`` an optional label::

    [{"t": "2026-06-01T12:00Z", "lights": [{"type": "sun", "direction": [0, 0, -1]}]}, ...]

The result has a row per pose × light set in pose-major order: ``pose`` (index into the poses file), ``t`` (the
step's label, empty when none), ``light_set`` (index into the series), ``lidia``, ``fif``, ``graded`` (maps with
normals), ``n_fov``, ``n_geo``, ``n_lidia``. Files by extension: ``.npz`` (one array per column), ``.csv`` (floats
written so that they read back to the same bits) and ``.parquet`` (needs pyarrow, the ``parquet`` extra); no
``--out`` writes CSV on stdout. A file is written under a temporary name beside it, rows streamed into it in
order as they arrive, and renamed over ``--out`` once complete.
"""

from __future__ import annotations

import csv
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from pydantic import RootModel

from lidia_core import InvalidInput
from lidia_core.sweep import COLUMNS
from lidia_service.schemas import LightSpec, Strict

#: Exit code of ``lidia sweep`` when the Dask scheduler cannot be reached.

OUT_SUFFIXES = (".npz", ".csv", ".parquet")


class LightStep(Strict):
    """One time step of a light series."""

    t: str | None = None
    lights: list[LightSpec]


class LightSeries(RootModel[list[LightStep]]):
    """A JSON array of :class:`LightStep`."""


def read_light_series(path: Path) -> tuple[list[str], list[list]]:
    """The labels (``""`` where a step has none) and light sets (core lights) of a series file."""
    from lidia_core.ingest import check_file
    from lidia_service.schemas import lights_from_specs, parse_model
    from lidia_service.settings import Settings

    path = check_file(Path(path), Settings().max_upload_bytes, "light series")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise InvalidInput(str(path), f"not valid JSON ({exc})") from None
    if not isinstance(doc, list):
        raise InvalidInput(str(path), 'a light series is a JSON array of {"t": ..., "lights": [...]}')
    if not doc:
        raise InvalidInput(str(path), "the light series is empty")
    steps = parse_model(LightSeries, doc, str(path)).root
    sets = [lights_from_specs(step.lights, f"{path}: [{k}].lights") for k, step in enumerate(steps)]
    return [step.t or "" for step in steps], sets


def output_columns(has_graded: bool) -> list[str]:
    names = ["pose", "t", *COLUMNS[1:]]
    return names if has_graded else [c for c in names if c != "graded"]


def check_out(out: Path | None) -> str:
    """The output kind of ``--out`` (refused before any work when it cannot be written)."""
    if out is None:
        return ".csv"
    suffix = out.suffix.lower()
    if suffix not in OUT_SUFFIXES:
        raise InvalidInput("--out", f"unsupported result file type {suffix!r} (use .npz, .csv or .parquet)")
    if suffix == ".parquet":
        try:
            import pyarrow  # noqa: F401
        except ImportError:
            raise InvalidInput(
                "--out", 'writing .parquet needs pyarrow: pip install "lidia[parquet]" (or use .npz or .csv)'
            ) from None
    if not out.parent.is_dir() and str(out.parent):
        raise InvalidInput("--out", f"no directory {out.parent}")
    return suffix


class RowWriter:
    """Rows streamed into a temporary file beside ``out`` (or CSV on stdout), renamed over ``out`` on commit."""

    def __init__(self, out: Path | None, kind: str, labels: list[str], has_graded: bool):
        self.out, self.kind, self.labels = out, kind, np.asarray(labels, dtype=str)
        self.columns = output_columns(has_graded)
        self.n_rows = 0
        self._parts: list[dict] = []
        self._parquet = None
        if out is None:
            self._tmp, self._fh = None, sys.stdout
        else:
            fd, tmp = tempfile.mkstemp(dir=out.parent if str(out.parent) else ".", prefix=f".{out.name}.", suffix=kind)
            os.close(fd)
            self._tmp = Path(tmp)
            self._fh = open(tmp, "w", newline="", encoding="utf-8") if kind == ".csv" else None
        if self._fh is not None:
            self._csv = csv.writer(self._fh)
            self._csv.writerow(self.columns)

    def _table(self, rows: dict) -> dict:
        table = {}
        for name in self.columns:
            table[name] = self.labels[rows["light_set"]] if name == "t" else rows[name]
        return table

    def write(self, rows: dict) -> None:
        table = self._table(rows)
        n = len(rows["pose"])
        self.n_rows += n
        if self.kind == ".csv":
            columns = [table[name].tolist() for name in self.columns]  # floats as repr: they read back exactly
            self._csv.writerows(zip(*columns))
        elif self.kind == ".npz":
            self._parts.append(table)
        else:
            import pyarrow as pa
            import pyarrow.parquet as pq

            batch = pa.table({name: table[name] for name in self.columns})
            if self._parquet is None:
                self._parquet = pq.ParquetWriter(self._tmp, batch.schema)
            self._parquet.write_table(batch)

    def commit(self) -> None:
        if self.kind == ".npz":
            arrays = {name: np.concatenate([p[name] for p in self._parts]) for name in self.columns}
            with open(self._tmp, "wb") as fh:
                np.savez(fh, **arrays)
        elif self.kind == ".parquet":
            if self._parquet is None:  # no rows
                import pyarrow as pa
                import pyarrow.parquet as pq

                pq.write_table(pa.table({name: [] for name in self.columns}), self._tmp)
            else:
                self._parquet.close()
        if self._fh is not None:
            self._fh.flush()
            if self._tmp is not None:
                os.fsync(self._fh.fileno())
                self._fh.close()
        if self._tmp is not None:
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(self._tmp, 0o666 & ~umask)  # mkstemp's 0600 is for the temporary name only
            os.replace(self._tmp, self.out)

    def abort(self) -> None:
        if self._parquet is not None:
            self._parquet.close()
        if self._fh is not None and self._tmp is not None:
            self._fh.close()
        if self._tmp is not None:
            self._tmp.unlink(missing_ok=True)


def run_sweep(
    stored,
    T_cw: np.ndarray,
    labels: list[str],
    light_sets: list,
    out: Path | None,
    *,
    scheduler: str | None = None,
    store_root: str | None = None,
    metric: str = "trace",
    perturbation: str = "camera",
    block_poses: int | None = None,
    connect_timeout: float = 10.0,
    on_block: Callable[[int, int], None] | None = None,
) -> RowWriter:
    """Sweep here (``scheduler`` None) or on the cluster and write the rows; returns the committed writer."""
    kind = check_out(out)
    has_graded = stored.normals is not None and stored.scene is not None
    client = None
    if scheduler is None:
        from lidia_core.sweep import sweep_blocks

        runs = sweep_blocks(stored.landmarks, stored.scene, stored.camera, T_cw, light_sets, metric=metric,
                            perturbation=perturbation, normals=stored.normals if has_graded else None,
                            block_poses=block_poses, on_block=on_block)  # fmt: skip
    else:
        from lidia_cluster import connect, sweep_on_cluster

        client = connect(scheduler, connect_timeout)  # fails here, before anything is written
        runs = sweep_on_cluster(client, stored, T_cw, light_sets, store_root=store_root, metric=metric,
                                perturbation=perturbation, block_poses=block_poses, on_block=on_block)  # fmt: skip
    try:
        writer = RowWriter(out, kind, labels, has_graded)
        try:
            for rows in runs:
                writer.write(rows)
            writer.commit()
        except BaseException:
            writer.abort()
            raise
    finally:
        runs.close()
        if client is not None:
            client.close()
    return writer


def sweep_command(
    name: str,
    poses: Path,
    lights_series: Path,
    out: Path | None,
    scheduler: str | None,
    shared_store: bool,
    store: Path | None,
    metric: str | None,
    perturbation: str | None,
    camera_frame: str | None,
    block_poses: int | None,
    connect_timeout: float,
    open_map: Callable,
    store_root: Callable[[Path | None], Path],
) -> None:
    """The body of ``lidia sweep`` (errors travel out to the command's translation)."""
    import typer
    from rich.console import Console
    from rich.progress import Progress

    from lidia_cli.files import read_pose_arrays
    from lidia_service.schemas import QualityRequest, parse_model

    console = Console(stderr=True)
    check_out(out)
    T_cw, request_doc = read_pose_arrays(poses, camera_frame)
    for key, value in (("metric", metric), ("perturbation", perturbation)):
        if value is not None:
            request_doc[key] = value
    request = parse_model(QualityRequest, {**request_doc, "poses": []}, str(poses))
    if request.lights:
        console.print(f"lidia: warning: {poses}: its lights are not used; the light series gives them")
    labels, light_sets = read_light_series(lights_series)
    stored = open_map(name, store)
    root = str(store_root(store).resolve()) if scheduler is not None and shared_store else None
    start = time.perf_counter()
    with Progress(console=console, transient=True, disable=not console.is_terminal) as progress:
        task = progress.add_task(f"sweeping {len(T_cw)} poses × {len(light_sets)} light sets", total=None)

        def on_block(done: int, total: int) -> None:
            progress.update(task, completed=done, total=total)

        writer = run_sweep(stored, T_cw, labels, light_sets, out, scheduler=scheduler, store_root=root,
                           metric=request.metric, perturbation=request.perturbation, block_poses=block_poses,
                           connect_timeout=connect_timeout, on_block=on_block)  # fmt: skip
    seconds = time.perf_counter() - start
    where = f"on {scheduler}" if scheduler else "in-process"
    target = out if out is not None else "stdout"
    typer.echo(f"wrote {writer.n_rows} rows ({len(T_cw)} poses × {len(light_sets)} light sets) to {target} "
               f"in {seconds:.2f} s {where}", err=True)  # fmt: skip
