"""``lidia sweep`` in-process: its files (.npz, .csv, .parquet) hold score()'s bits for every pose × light set,
in pose-major order; bad input and an unreachable scheduler fail in one line with their exit codes."""

from __future__ import annotations

import csv
import importlib.util
import json
import socket
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from lidia_cli.main import EXIT_CLUSTER_UNAVAILABLE, EXIT_INVALID_INPUT, app
from lidia_core import score
from lidia_core.store import MapStore
from tests.sweep_world import sweep_bundle, sweep_map, sweep_poses, sweep_suns

runner = CliRunner()
N_POSES, N_SETS = 70, 3


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep")
    world = sweep_map(500)
    store = MapStore(root / "store")
    store.save("boxes", sweep_bundle(world))
    T = sweep_poses(N_POSES)
    np.savez(root / "poses.npz", T_cw=T)
    suns = sweep_suns(N_SETS)
    series = [{"t": f"2026-06-01T{k:02d}:00Z", "lights": [{"type": "sun", "direction": list(s[0].direction)}]}
              for k, s in enumerate(suns)]  # fmt: skip
    del series[1]["t"]  # a step without a label
    (root / "series.json").write_text(json.dumps(series))
    stored = store.load("boxes")
    want = [score(stored.landmarks, stored.scene, stored.camera, T, s, normals=stored.normals) for s in suns]
    return root, want


def sweep_args(root, *extra):
    return ["sweep", "boxes", "--store", str(root / "store"), "--poses", str(root / "poses.npz"),
            "--lights-series", str(root / "series.json"), *map(str, extra)]  # fmt: skip


def check_columns(columns: dict, want) -> None:
    np.testing.assert_array_equal(columns["pose"], np.repeat(np.arange(N_POSES), N_SETS))
    np.testing.assert_array_equal(columns["light_set"], np.tile(np.arange(N_SETS), N_POSES))
    assert list(columns["t"][:3]) == ["2026-06-01T00:00Z", "", "2026-06-01T02:00Z"]
    for k, result in enumerate(want):
        for name in ("lidia", "fif", "graded", "n_fov", "n_geo", "n_lidia"):
            got = np.asarray(columns[name][k::N_SETS])
            expected = getattr(result, name)
            assert got.dtype == expected.dtype and got.tobytes() == expected.tobytes(), (k, name)


def test_sweep_npz_holds_score_of_every_pose_and_light_set(setup):
    root, want = setup
    r = runner.invoke(app, sweep_args(root, "--out", root / "rows.npz"))
    assert r.exit_code == 0, r.stderr
    assert f"{N_POSES * N_SETS} rows" in r.stderr and "in-process" in r.stderr
    with np.load(root / "rows.npz") as z:
        assert z.files == ["pose", "t", "light_set", "lidia", "fif", "graded", "n_fov", "n_geo", "n_lidia"]
        check_columns({k: z[k] for k in z.files}, want)
    assert not [p for p in root.iterdir() if p.name.startswith(".rows")]  # no temporary file left


def test_sweep_csv_reads_back_to_the_same_bits(setup):
    root, want = setup
    r = runner.invoke(app, sweep_args(root, "--out", root / "rows.csv"))
    assert r.exit_code == 0, r.stderr
    with open(root / "rows.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    columns = {name: [row[name] for row in rows] for name in rows[0]}
    columns = {name: (np.array(v, dtype=np.int64) if name in ("pose", "light_set", "n_fov", "n_geo", "n_lidia")
                      else v if name == "t" else np.array(v, dtype=np.float64)) for name, v in columns.items()}  # fmt: skip
    check_columns(columns, want)


def test_sweep_without_out_writes_csv_on_stdout(setup):
    root, _ = setup
    r = runner.invoke(app, sweep_args(root))
    assert r.exit_code == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    assert lines[0] == "pose,t,light_set,lidia,fif,graded,n_fov,n_geo,n_lidia" and len(lines) == 1 + N_POSES * N_SETS


@pytest.mark.skipif(importlib.util.find_spec("pyarrow") is None, reason='pyarrow is not installed ("lidia[parquet]")')
def test_sweep_parquet_holds_the_same_rows(setup):
    import pyarrow.parquet as pq

    root, want = setup
    r = runner.invoke(app, sweep_args(root, "--out", root / "rows.parquet", "--block-poses", 20))
    assert r.exit_code == 0, r.stderr
    table = pq.read_table(root / "rows.parquet")
    check_columns({name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names}, want)


def test_sweep_parquet_without_pyarrow_is_refused_before_any_work(setup, monkeypatch):
    root, _ = setup
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # import pyarrow now raises ImportError
    r = runner.invoke(app, sweep_args(root, "--out", root / "none.parquet"))
    assert r.exit_code == EXIT_INVALID_INPUT and "pyarrow" in r.stderr and r.stderr.strip().count("\n") == 0
    assert not (root / "none.parquet").exists()


@pytest.mark.parametrize(
    ("series", "field"),
    [
        ({"lights": []}, "JSON array"),
        ([], "empty"),
        ([{"lights": [{"type": "sun", "direction": [0, 0, 0]}]}], "[0].lights"),
        ([{"t": 3, "lights": []}], "[0].t"),
    ],
)
def test_sweep_bad_series_fails_in_one_line_and_writes_nothing(setup, series, field):
    root, _ = setup
    path = root / "bad.json"
    path.write_text(json.dumps(series))
    args = sweep_args(root, "--out", root / "bad.npz")
    args[args.index("--lights-series") + 1] = str(path)
    r = runner.invoke(app, args)
    assert r.exit_code == EXIT_INVALID_INPUT, r.stderr
    assert field in r.stderr and r.stderr.strip().count("\n") == 0
    assert not (root / "bad.npz").exists()


@pytest.mark.skipif(importlib.util.find_spec("distributed") is None, reason="dask[distributed] is not installed")
def test_sweep_unreachable_scheduler_fails_in_one_line_with_its_exit_code(setup):
    root, _ = setup
    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    r = runner.invoke(app, sweep_args(root, "--out", root / "never.npz", "--scheduler", f"tcp://127.0.0.1:{port}",
                                      "--connect-timeout", 1))  # fmt: skip
    assert r.exit_code == EXIT_CLUSTER_UNAVAILABLE
    assert r.stderr.startswith("lidia: error: cannot reach the Dask scheduler") and r.stderr.strip().count("\n") == 0
    assert not (root / "never.npz").exists()
