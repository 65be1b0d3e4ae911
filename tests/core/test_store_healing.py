"""The store heals after a crash: a replace killed between its two renames is rolled forward or back by the next
reader, leftovers of dead writers are removed at start, and a live writer's folders are left alone. Real
processes, killed with SIGKILL."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from lidia_core.store import MapStore
from tests.helpers.store import bundle, killed_replace

ROOT = Path(__file__).resolve().parents[2]

LEAVE_LEFTOVERS = """
import sys, time
from lidia_core.store import MapStore
store = MapStore(sys.argv[1])
writer = store.writer
for sub in (".staging", ".trash", ".uploads"):
    (store.root / sub / f"{writer}~craft-0123").mkdir(parents=True)
print(writer, flush=True)
if sys.argv[2] == "stay":
    time.sleep(60)
"""


def _python(code: str, *args: str, **kwargs):
    return subprocess.run([sys.executable, "-c", code, *args], cwd=ROOT, capture_output=True, text=True, timeout=120,
                          **kwargs)  # fmt: skip


def test_a_replace_killed_between_its_renames_is_rolled_forward_by_the_next_reader(tmp_path):
    killed_replace(tmp_path)
    loaded = MapStore(tmp_path).load("craft")
    assert loaded.checksum == bundle(seed=1).landmarks.checksum  # the new map, complete before the journal
    assert not (tmp_path / ".journal" / "craft.json").exists()
    assert list((tmp_path / ".trash").iterdir()) == [] and list((tmp_path / ".staging").iterdir()) == []


def test_a_replace_whose_new_map_is_gone_is_rolled_back(tmp_path):
    import shutil

    journal = killed_replace(tmp_path)
    shutil.rmtree(tmp_path / ".staging" / journal["staging"])
    store = MapStore(tmp_path)
    assert store.manifest("craft")["map_checksum"] == bundle(seed=0).landmarks.checksum  # the old map is back
    assert store.load("craft").checksum == bundle(seed=0).landmarks.checksum


def test_heal_at_start_replays_the_journal(tmp_path):
    killed_replace(tmp_path)
    done = MapStore(tmp_path).heal()
    assert done["journals"] == 1
    assert [e.name for e in MapStore(tmp_path).list()] == ["craft"]
    assert list((tmp_path / ".locks").iterdir()) == []  # the dead writer's lock file is gone too


def test_heal_removes_only_what_dead_writers_left(tmp_path):
    dead = _python(LEAVE_LEFTOVERS, str(tmp_path), "exit")
    assert dead.returncode == 0, dead.stderr
    dead_writer = dead.stdout.strip()
    live = subprocess.Popen([sys.executable, "-c", LEAVE_LEFTOVERS, str(tmp_path), "stay"], cwd=ROOT,
                            stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        live_writer = live.stdout.readline().strip()
        assert live_writer and live_writer != dead_writer
        (tmp_path / ".staging" / "craft-legacy").mkdir()  # a folder without a writer: from an older version
        done = MapStore(tmp_path).heal()
        left = {p.name for sub in (".staging", ".trash", ".uploads") for p in (tmp_path / sub).iterdir()}
        assert left == {f"{live_writer}~craft-0123"}
        assert done["removed"] == 4
        assert {p.stem for p in (tmp_path / ".locks").iterdir()} == {live_writer}
    finally:
        live.kill()
        live.wait(timeout=10)
    MapStore(tmp_path).heal()  # now that it is dead, its folders go too
    assert all(not any((tmp_path / sub).iterdir()) for sub in (".staging", ".trash", ".uploads"))


def test_a_reader_waits_out_a_live_writers_two_renames(tmp_path, monkeypatch):
    import threading

    import lidia_core.store as store_module

    store = MapStore(tmp_path)
    store.save("craft", bundle(seed=0))
    monkeypatch.setattr(store_module, "FORCE_RENAME_FALLBACK", True)
    between = threading.Event()
    release = threading.Event()

    def pause():
        between.set()
        release.wait(10)

    monkeypatch.setattr(store_module, "BETWEEN_RENAMES_HOOK", pause)
    writer = threading.Thread(target=lambda: store.save("craft", bundle(seed=1), replace=True))
    writer.start()
    assert between.wait(10)
    threading.Timer(0.2, release.set).start()
    start = time.perf_counter()
    loaded = MapStore(tmp_path).load("craft")  # another store object: sees the journal of a live writer
    assert loaded.checksum == bundle(seed=1).landmarks.checksum and time.perf_counter() - start < 2.0
    writer.join(10)


def test_no_non_finite_number_reaches_a_manifest(tmp_path):
    original = bundle()
    odd = type(original)(original.landmarks, original.camera, original.scene, original.normals,
                         {"sources": {"kind": "test"}, "consistency": {"median_distance_m": float("nan"),
                                                                       "bbox": [float("inf"), -float("inf"), 1.0]}})  # fmt: skip
    manifest = MapStore(tmp_path).save("odd", odd)

    def refuse(constant):
        raise AssertionError(f"{constant} in the manifest")

    on_disk = json.loads((tmp_path / "maps" / "odd" / "manifest.json").read_text(), parse_constant=refuse)
    assert on_disk["consistency"] == {"median_distance_m": None, "bbox": [None, None, 1.0]} == manifest["consistency"]


@pytest.mark.parametrize("sub", [".staging", ".uploads"])
def test_an_upload_folder_is_private_and_removed(tmp_path, sub):
    store = MapStore(tmp_path)
    if sub == ".uploads":
        with store.upload_folder() as folder:
            assert folder.parent == tmp_path / ".uploads" and folder.name.startswith(store.writer + "~")
        assert not folder.exists()
    else:
        store.save("craft", bundle())
        assert list((tmp_path / ".staging").iterdir()) == []
