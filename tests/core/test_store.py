"""The map store: round trips, slugs, atomic writes and replaces, corrupted entries that hide nothing."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from lidia_core import Camera, InvalidInput, MapNotFound
from lidia_core.errors import MapCorrupt, MapExists
from lidia_core.store import MapBundle, MapStore
from tests.helpers.store import bundle


def test_store_round_trip_keeps_everything(tmp_path):
    store = MapStore(tmp_path)
    original = bundle()
    manifest = store.save("craft-1", original)
    loaded = store.load("craft-1")
    np.testing.assert_array_equal(loaded.landmarks.points, original.landmarks.points)
    np.testing.assert_array_equal(loaded.landmarks.ids, original.landmarks.ids)
    assert loaded.landmarks.sigma == 0.002
    assert loaded.camera == original.camera
    np.testing.assert_array_equal(loaded.scene.vertices, original.scene.vertices)
    np.testing.assert_array_equal(loaded.scene.faces, original.scene.faces)
    assert loaded.scene.checksum == original.scene.checksum
    np.testing.assert_array_equal(loaded.normals, original.normals)
    assert loaded.checksum == original.landmarks.checksum == manifest["map_checksum"]
    assert manifest["format_version"] == 1 and manifest["counts"]["landmarks"] == 200
    assert manifest["units"] == {"length": "metre", "angle": "radian"} and manifest["created_at"]
    assert set(manifest["checksums"]) == {"landmarks.npy", "landmark_ids.npy", "mesh_vertices.npy", "mesh_faces.npy",
                                          "landmark_normals.npy"}  # fmt: skip


def test_store_map_without_mesh_says_so(tmp_path):
    store = MapStore(tmp_path)
    store.save("points-only", bundle(with_mesh=False))
    loaded = store.load("points-only")
    assert loaded.scene is None and loaded.normals is None and loaded.manifest["has_mesh"] is False


@pytest.mark.parametrize("name", ["../evil", "a/b", "Upper", "", "-lead", "x" * 65, ".hidden", "sp ace", "é"])
def test_store_refuses_names_that_are_not_slugs_before_touching_disk(tmp_path, name):
    store = MapStore(tmp_path / "root")
    with pytest.raises(InvalidInput) as err:
        store.save(name, bundle(20))
    assert err.value.field == "name"
    assert not (tmp_path / "root").exists()
    for op in (store.load, store.delete, store.manifest):
        with pytest.raises(InvalidInput):
            op(name)


def test_store_demo_name_is_reserved(tmp_path):
    with pytest.raises(InvalidInput):
        MapStore(tmp_path).save("demo", bundle(20))


def test_store_existing_name_needs_replace(tmp_path):
    store = MapStore(tmp_path)
    store.save("m", bundle(20, seed=1))
    with pytest.raises(MapExists):
        store.save("m", bundle(30, seed=2))
    assert len(store.load("m").landmarks) == 20
    store.save("m", bundle(30, seed=2), replace=True)
    assert len(store.load("m").landmarks) == 30
    assert list((tmp_path / ".staging").iterdir()) == [] and list((tmp_path / ".trash").iterdir()) == []


def test_store_failed_write_leaves_nothing_behind(tmp_path, monkeypatch):
    store = MapStore(tmp_path)
    store.save("keep", bundle(20))
    import lidia_core.store as store_module

    real = store_module._write_array
    calls = {"n": 0}

    def failing(directory, filename, array):
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError("disk full")
        real(directory, filename, array)

    monkeypatch.setattr(store_module, "_write_array", failing)
    with pytest.raises(OSError):
        store.save("half", bundle(20))
    with pytest.raises(OSError):
        calls["n"] = 0
        store.save("keep", bundle(40), replace=True)
    assert [e.name for e in store.list()] == ["keep"]
    assert len(store.load("keep").landmarks) == 20
    assert list((tmp_path / ".staging").iterdir()) == []


def test_store_corrupted_entry_is_reported_and_hides_nothing(tmp_path):
    store = MapStore(tmp_path)
    for name in ("alpha", "beta", "gamma"):
        store.save(name, bundle(20))
    arr = tmp_path / "maps" / "beta" / "landmarks.npy"
    arr.write_bytes(arr.read_bytes()[:-16])  # truncated
    (tmp_path / "maps" / "gamma" / "manifest.json").write_text("{not json")
    entries = {e.name: e for e in store.list()}
    assert entries["alpha"].error is None and entries["alpha"].manifest["counts"]["landmarks"] == 20
    # its manifest reads, but list() checks each file's size against the manifest's counts (cheap, no checksum)
    assert entries["beta"].manifest is None and "landmarks.npy is 592 bytes, 608 expected" in entries["beta"].error
    assert "manifest.json" in entries["gamma"].error
    with pytest.raises(MapCorrupt, match="landmarks.npy"):
        store.load("beta")
    with pytest.raises(MapCorrupt, match="manifest"):
        store.load("gamma")
    assert len(store.load("alpha").landmarks) == 20


def test_store_tampered_array_fails_its_checksum(tmp_path):
    store = MapStore(tmp_path)
    store.save("m", bundle(20))
    path = tmp_path / "maps" / "m" / "landmark_ids.npy"
    np.save(path, np.arange(20, dtype=np.int64))  # a valid file with other content
    with pytest.raises(MapCorrupt, match="checksum"):
        store.load("m")


def test_store_manifest_from_a_newer_format_is_refused(tmp_path):
    store = MapStore(tmp_path)
    store.save("m", bundle(20))
    path = tmp_path / "maps" / "m" / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["format_version"] = 99
    path.write_text(json.dumps(manifest))
    with pytest.raises(MapCorrupt, match="version"):
        store.load("m")


def test_store_delete_and_unknown_names(tmp_path):
    store = MapStore(tmp_path)
    store.save("m", bundle(20))
    store.delete("m")
    assert store.list() == []
    with pytest.raises(MapNotFound):
        store.delete("m")
    with pytest.raises(MapNotFound):
        store.load("m")


def test_store_readers_never_see_half_a_map_during_replaces(tmp_path):
    store = MapStore(tmp_path)
    versions = [bundle(50, seed=1), bundle(80, seed=2)]
    checksums = {b.landmarks.checksum for b in versions}
    store.save("m", versions[0])
    stop = threading.Event()
    seen, errors = [], []

    def read():
        while not stop.is_set():
            try:
                m = store.load("m")
                seen.append(m.landmarks.checksum)
                assert m.landmarks.checksum == m.manifest["map_checksum"]
            except Exception as exc:  # any failure is a bug here
                errors.append(exc)

    readers = [threading.Thread(target=read) for _ in range(3)]
    for t in readers:
        t.start()
    for i in range(12):
        store.save("m", versions[i % 2], replace=True)
    stop.set()
    for t in readers:
        t.join()
    assert errors == []
    assert seen and set(seen) <= checksums


def test_camera_survives_the_round_trip_exactly(tmp_path):
    store = MapStore(tmp_path)
    b = bundle(20)
    cam = Camera(fx=512.25, fy=511.75, cx=319.5, cy=241.125, width=641, height=479)
    store.save("m", MapBundle(b.landmarks, cam, None, None, {}))
    assert store.load("m").camera == cam
