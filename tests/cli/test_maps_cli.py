"""The CLI's map commands: list, show, rm, and their exit codes."""

from __future__ import annotations

import json

from lidia_cli.main import (
    EXIT_INVALID_INPUT,
    EXIT_MAP_CORRUPT,
    EXIT_MAP_EXISTS,
    EXIT_MAP_NOT_FOUND,
)
from tests.helpers.cli import lidia


def test_maps_list_show_rm_and_exit_codes(files):
    d, _, _ = files
    store = d / "store"
    ingest = ("ingest", "points", d / "points.npy", "--camera", d / "camera.json", "--store", store)
    assert lidia(*ingest, "--name", "one").exit_code == 0
    assert lidia(*ingest, "--name", "two").exit_code == 0
    r = lidia(*ingest, "--name", "one")
    assert r.exit_code == EXIT_MAP_EXISTS and "--replace" in r.stderr
    assert lidia(*ingest, "--name", "one", "--replace").exit_code == 0
    r = lidia(*ingest, "--name", "../up")
    assert r.exit_code == EXIT_INVALID_INPUT and not (d / "up").exists()
    listing = json.loads(lidia("maps", "list", "--store", store, "--json").stdout)
    assert [(m["name"], m["ok"], m["has_mesh"]) for m in listing] == [("one", True, False), ("two", True, False)]
    shown = json.loads(lidia("maps", "show", "two", "--store", store).stdout)
    assert shown["counts"]["landmarks"] == 800 and "no mesh" in " ".join(shown["notes"])
    # A corrupted map is reported, the others still listed and usable.
    (store / "maps" / "two" / "landmarks.npy").write_bytes(b"\x93NUMPY broken")
    r = lidia("score", "two", "--poses", d / "poses.json", "--store", store)
    assert r.exit_code == EXIT_MAP_CORRUPT and "landmarks.npy" in r.stderr
    assert lidia("score", "one", "--poses", d / "poses.json", "--store", store).exit_code == 0
    assert lidia("maps", "rm", "two", "--store", store).exit_code == 0
    assert lidia("maps", "rm", "two", "--store", store).exit_code == EXIT_MAP_NOT_FOUND
    r = lidia("score", "nothing", "--poses", d / "poses.json", "--store", store)
    assert r.exit_code == EXIT_MAP_NOT_FOUND and r.stderr.count("\n") == 1
