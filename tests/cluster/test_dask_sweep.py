"""Sweeps on a real Dask LocalCluster (two worker processes on loopback): the same bits as in-process, the map
loaded once per worker, a worker killed mid-run costing nothing but time, and the CLI on the cluster."""

from __future__ import annotations

import logging
import os
import signal
from dataclasses import replace

import numpy as np
import pytest
from typer.testing import CliRunner

from lidia_cli.main import app
from lidia_cluster import ClusterError, sweep_on_cluster
from lidia_core.store import MapStore
from lidia_core.sweep import COLUMNS, concatenate_rows, sweep
from tests.sweep_world import sweep_bundle, sweep_map, sweep_poses, sweep_suns

distributed = pytest.importorskip(
    "distributed", reason='dask[distributed] is not installed (pip install -e ".[cluster]")'
)


@pytest.fixture(scope="module")
def client():
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                       dashboard_address=None, silence_logs=logging.ERROR)  # fmt: skip
    with cluster, distributed.Client(cluster, set_as_default=False) as c:  # nothing may lean on a default client
        c.wait_for_workers(2, timeout=60)
        yield c


@pytest.fixture(scope="module")
def world():
    return sweep_map(600)


@pytest.fixture(scope="module")
def job(world):
    T = sweep_poses(640)
    sets = sweep_suns(6)
    reference = sweep(world.landmarks, world.scene, world.camera, T, sets, normals=world.normals, block_poses=64)
    return T, sets, reference


def assert_rows_identical(got: dict, want: dict) -> None:
    assert set(got) == set(COLUMNS)
    for name in COLUMNS:
        if want[name] is None:
            assert got[name] is None, name
            continue
        assert got[name].dtype == want[name].dtype and got[name].shape == want[name].shape, name
        assert got[name].tobytes() == want[name].tobytes(), name


def loads(client) -> int:
    return sum(client.run(lambda: __import__("lidia_cluster.dask_sweep").dask_sweep.maps_loaded).values())


def test_cluster_scattered_map_gives_the_in_process_bits_and_loads_once_per_worker(client, world, job):
    T, sets, reference = job
    before = loads(client)
    done = []
    runs = list(sweep_on_cluster(client, world, T, sets, block_poses=64, on_block=lambda d, n: done.append((d, n))))
    assert [r["pose"][0] for r in runs] == list(range(0, 640, 64))  # streamed in pose order
    assert_rows_identical(concatenate_rows(runs), reference)
    assert done[-1] == (10, 10) and len(done) == 10
    assert loads(client) - before <= 2  # ten tasks, at most one load per worker process


def test_cluster_map_read_from_a_shared_store(client, world, job, tmp_path):
    T, sets, reference = job
    store = MapStore(tmp_path / "store")
    store.save("boxes", sweep_bundle(world))
    stored = store.load("boxes")
    rows = concatenate_rows(list(sweep_on_cluster(client, stored, T, sets, store_root=str(store.root),
                                                  block_poses=64)))  # fmt: skip
    assert_rows_identical(rows, reference)
    # A worker refuses a map of that name whose checksum is not the client's.
    other = replace(stored, manifest={**stored.manifest, "map_checksum": "0" * 64})
    with pytest.raises(ClusterError, match="checksum"):
        list(sweep_on_cluster(client, other, T[:64], sets, store_root=str(store.root)))


def test_cli_sweep_on_the_cluster_writes_what_in_process_writes(client, world, tmp_path):
    store = MapStore(tmp_path / "store")
    store.save("boxes", sweep_bundle(world))
    np.savez(tmp_path / "poses.npz", T_cw=sweep_poses(200))
    import json

    series = [{"t": f"h{k}", "lights": [{"type": "sun", "direction": list(s[0].direction)}]}
              for k, s in enumerate(sweep_suns(4))]  # fmt: skip
    (tmp_path / "series.json").write_text(json.dumps(series))
    runner = CliRunner()
    common = ["sweep", "boxes", "--store", str(store.root), "--poses", str(tmp_path / "poses.npz"),
              "--lights-series", str(tmp_path / "series.json"), "--block-poses", "64"]  # fmt: skip
    here = runner.invoke(app, [*common, "--out", str(tmp_path / "here.npz")])
    assert here.exit_code == 0, here.stderr
    address = client.scheduler.address
    for extra in ([], ["--shared-store"]):
        there = runner.invoke(app, [*common, "--out", str(tmp_path / "there.npz"), *extra],
                              env={"LIDIA_DASK_SCHEDULER": address})  # fmt: skip
        assert there.exit_code == 0, there.stderr
        assert f"on {address}" in there.stderr
        with np.load(tmp_path / "here.npz") as a, np.load(tmp_path / "there.npz") as b:
            assert a.files == b.files and "graded" in a.files
            for name in a.files:
                assert a[name].dtype == b[name].dtype and a[name].tobytes() == b[name].tobytes(), name


def test_cluster_worker_killed_mid_run_still_gives_every_row(client, world, job):
    # Last in this module: it kills one of the cluster's worker processes (its nanny starts a new one).
    T, sets, reference = job
    pids = client.run(os.getpid)
    victim = next(iter(pids.values()))
    killed = []

    def on_block(done: int, total: int) -> None:
        if done == 2 and not killed:
            os.kill(victim, signal.SIGKILL)
            killed.append(victim)

    rows = concatenate_rows(list(sweep_on_cluster(client, world, T, sets, block_poses=16, on_block=on_block)))
    assert killed, "the worker was not killed during the run"
    assert victim not in client.run(os.getpid).values()  # the cluster runs on without it
    assert_rows_identical(rows, reference)
