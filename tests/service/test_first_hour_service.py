"""The service says what the CLI says: no-light warnings, and the built-in map that cannot be removed."""

from __future__ import annotations

import json
import time

import httpx
import pytest

from lidia_service.settings import Settings
from tests.helpers.http import assert_problem
from tests.service.conftest import free_port, running, write_zenoh_config, zenoh_peer_config

POSE = {"position": {"x": 14, "y": 0, "z": 4}, "orientation": {"x": -0.5, "y": -0.5, "z": 0.5, "w": 0.5}}
SUN = {"type": "sun", "direction": [-1, 0, 0]}


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("svc")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = Settings(store=tmp / "store", demo=True, zenoh_config=write_zenoh_config(tmp / "z.json5", [endpoint]),
                        instance="lidia_first_hour")  # fmt: skip
    with running(settings) as srv, httpx.Client(base_url=srv.url, timeout=60) as http:
        import zenoh

        with zenoh.open(zenoh_peer_config(connect=[endpoint])) as session:
            deadline = time.monotonic() + 10
            while not any(r.ok for r in session.get("lidia/v1/maps", timeout=1.0)) and time.monotonic() < deadline:
                time.sleep(0.05)
            yield http, session


def test_rest_quality_without_lights_warns_and_with_lights_does_not(service):
    http, _ = service
    dark = http.post("/v1/maps/demo/quality", json={"poses": [POSE]}).json()
    assert dark["warnings"] == ["no light: nothing is lit"] and dark["results"][0]["lidia"] == 0
    lit = http.post("/v1/maps/demo/quality", json={"poses": [POSE], "lights": [SUN]}).json()
    assert lit["warnings"] == [] and lit["results"][0]["lidia"] > 0


def test_rest_best_view_without_lights_warns(service):
    http, _ = service
    body = http.post("/v1/maps/demo/best-view", json={"position": {"x": 14, "y": 0, "z": 4}, "n_directions": 10})
    assert body.json()["warnings"] == ["no light: nothing is lit"]


def test_zenoh_quality_without_lights_warns_like_rest(service):
    _, session = service
    (reply,) = list(session.get("lidia/v1/maps/demo/quality", payload=json.dumps({"poses": [POSE]}).encode(),
                                timeout=30))  # fmt: skip
    assert json.loads(reply.ok.payload.to_bytes())["warnings"] == ["no light: nothing is lit"]


def test_rest_delete_demo_is_409_built_in(service):
    http, _ = service
    body = assert_problem(http.delete("/v1/maps/demo"), 409, "map-builtin")
    assert "built-in" in body["detail"] and "no map named" not in body["detail"]
    assert "demo" in [m["name"] for m in http.get("/v1/maps").json()]  # still there
    assert_problem(http.delete("/v1/maps/nothing-here"), 404, "map-not-found")


BAD_Y = {"poses": [{"position": {"x": 1, "y": "a", "z": 2}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}]}
BAD_YZ = {"poses": [POSE, {"position": {"x": 1, "y": "a", "z": None}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}]}


@pytest.mark.parametrize(("body", "field"), [(BAD_Y, "poses[0].position.y"), (BAD_YZ, "poses[1].position.y")])
def test_one_field_path_over_rest_zenoh_and_the_cli(service, tmp_path, body, field):
    from typer.testing import CliRunner

    from lidia_cli.main import app

    http, session = service
    rest = assert_problem(http.post("/v1/maps/demo/quality", json=body), 422, "invalid-input")
    (reply,) = list(session.get("lidia/v1/maps/demo/quality", payload=json.dumps(body).encode(), timeout=30))
    zen = json.loads(reply.err.payload.to_bytes())
    assert rest["field"] == zen["field"] == field
    assert rest["detail"].startswith(f"{field}: ") and zen["detail"].startswith(f"{field}: ")
    (tmp_path / "p.json").write_text(json.dumps(body))
    r = CliRunner().invoke(app, ["score", "demo", "--poses", str(tmp_path / "p.json")])
    assert r.exit_code == 3 and f"p.json: {field}: " in r.stderr


def test_broken_json_says_line_and_column_over_rest_and_zenoh_and_puts_no_offset_in_field(service):
    # One formatter: the same field and the same place in the text, whichever parser found it.
    http, session = service
    text = '{\n  "poses": [\n    {"T_cw": [1,, 2]}\n  ]\n}'
    try:
        json.loads(text)
    except json.JSONDecodeError as exc:
        expected = f"line {exc.lineno}, column {exc.colno}"  # Python's own count: line 3, column 17
    rest = assert_problem(http.post("/v1/maps/demo/quality", content=text.encode(),
                                    headers={"content-type": "application/json"}), 422, "invalid-input")  # fmt: skip
    assert rest["field"] == "body" and expected in rest["detail"]
    for key in ("quality", "best-view", "plan"):
        (reply,) = list(session.get(f"lidia/v1/maps/demo/{key}", payload=text.encode(), timeout=30))
        zen = json.loads(reply.err.payload.to_bytes())
        assert zen["status"] == 422 and zen["field"] == "body"
        assert zen["detail"].startswith("body: not valid JSON at ") and expected in zen["detail"], zen["detail"]


def test_zenoh_answers_one_maps_manifest_like_rest(service):
    http, session = service
    (reply,) = list(session.get("lidia/v1/maps/demo", timeout=30))
    manifest = json.loads(reply.ok.payload.to_bytes())
    assert manifest == http.get("/v1/maps/demo").json() and manifest["counts"]["landmarks"] == 3000
    (reply,) = list(session.get("lidia/v1/maps/nothing-here", timeout=30))
    assert json.loads(reply.err.payload.to_bytes())["type"] == "urn:lidia:problem:map-not-found"
    (reply,) = list(session.get("lidia/v1/maps/Bad_Name", timeout=30))
    assert json.loads(reply.err.payload.to_bytes())["status"] == 422


@pytest.mark.parametrize("mode", ["sphere", "box"])
def test_rest_plan_defaults_are_the_clis(service, mode):
    from typer.testing import CliRunner

    from lidia_cli.main import app
    from tests.scenes import EXAMPLES

    http, _ = service
    extra = {"robot_radius": 0.5, "start": {"x": -9, "y": 4, "z": 2}, "goal": {"x": 9, "y": -4, "z": 2}} if mode == "box" else {}
    rest = http.post("/v1/maps/demo/plan", json={"mode": mode, "lights": [SUN], "iterations": 150, **extra})
    assert rest.status_code == 200, rest.text
    args = ["--start=-9,4,2", "--goal=9,-4,2", "--robot-radius", "0.5"] if mode == "box" else []
    r = CliRunner().invoke(app, ["plan", "demo", "--mode", mode, "--lights", str(EXAMPLES / "lights.json"),
                                 "--iterations", "150", "--json", *args])  # fmt: skip
    cli = json.loads(r.stdout)
    assert (cli["found"], cli["cost"], cli["tree_size"]) == (rest.json()["found"], rest.json()["cost"], rest.json()["tree_size"])
    assert [n["T_cw"] for n in cli["nodes"]] == [n["T_cw"] for n in rest.json()["nodes"]]


def test_cli_best_view_rolls_are_rests_rolls_deg(service):
    from typer.testing import CliRunner

    from lidia_cli.main import app

    http, _ = service
    body = {"position": {"x": 14, "y": 0, "z": 4}, "lights": [SUN], "n_directions": 40, "rolls_deg": [0, 30, 90]}
    rest = http.post("/v1/maps/demo/best-view", json=body).json()
    from tests.scenes import EXAMPLES

    r = CliRunner().invoke(app, ["best-view", "demo", "--position", "14,0,4", "--directions", "40", "--rolls",
                                 "0,30,90", "--lights", str(EXAMPLES / "lights.json"), "--json"])  # fmt: skip
    assert r.exit_code == 0, r.output
    cli = json.loads(r.stdout)
    assert cli["n_orientations"] == rest["n_orientations"] == 120  # 40 directions × 3 rolls
    assert cli["best"] == rest["best"] and {v["roll_deg"] for v in cli["best"].values()} <= {0.0, 30.0, 90.0}


def test_rest_upload_takes_the_clis_ingest_options(service, tmp_path):
    import io
    import zipfile

    import numpy as np
    import trimesh
    from typer.testing import CliRunner

    from lidia_cli.main import app
    from tests.scenes import EXAMPLES

    http, _ = service
    T = trimesh.transformations.rotation_matrix(0.4, (0, 0, 1))
    T[:3, 3] = (2.0, -1.0, 0.5)
    moved = trimesh.load(EXAMPLES / "craft.ply", force="mesh")
    moved.apply_transform(np.linalg.inv(T))  # the mesh in its own frame: T takes it back onto the landmarks
    moved.export(tmp_path / "moved.ply")
    numbers = ",".join(repr(float(v)) for v in T.ravel())
    form = {"name": "moved", "camera": (EXAMPLES / "camera.json").read_text(), "transform": numbers, "delta": "0.05"}
    files = {"landmarks": ("landmarks.csv", (EXAMPLES / "landmarks.csv").read_bytes()),
             "mesh": ("moved.ply", (tmp_path / "moved.ply").read_bytes())}  # fmt: skip
    r = http.post("/v1/maps", data=form, files=files)
    assert r.status_code == 201, r.text
    rest = r.json()
    cli = CliRunner().invoke(app, ["ingest", "points", str(EXAMPLES / "landmarks.csv"), "--camera",
                                   str(EXAMPLES / "camera.json"), "--mesh", str(tmp_path / "moved.ply"), "--transform",
                                   numbers, "--delta", "0.05", "--name", "moved", "--store", str(tmp_path / "s"), "--json"])  # fmt: skip
    assert cli.exit_code == 0, cli.output
    cli = json.loads(cli.stdout)
    assert rest["mesh_checksum"] == cli["mesh_checksum"] and rest["map_checksum"] == cli["map_checksum"]
    assert rest["consistency"]["delta_m"] == 0.05 and rest["consistency"]["share_within_delta"] == 1.0  # aligned
    bad = http.post("/v1/maps", data={**form, "name": "bad", "transform": "1,2,3"}, files=files)
    assert bad.status_code == 422 and bad.json()["field"] == "transform"

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for f in (EXAMPLES / "colmap" / "text").iterdir():
            zf.write(f, arcname=f.name)
    errors = [float(ln.split()[7]) for ln in (EXAMPLES / "colmap" / "text" / "points3D.txt").read_text().splitlines()
              if not ln.startswith("#")]  # fmt: skip
    limit = float(np.median(errors))
    r = http.post("/v1/maps", data={"name": "lab-err", "max_reprojection_error": repr(limit)},
                  files={"landmarks": ("model.zip", buf.getvalue())})  # fmt: skip
    assert r.status_code == 201, r.text
    assert r.json()["counts"]["landmarks"] == sum(e <= limit for e in errors)


def test_zenoh_binary_quality_without_lights_warns_in_its_header(service):
    import numpy as np
    import zenoh

    from lidia_core import look_at_T_cw
    from lidia_service.binary import POSE_BATCH_ENCODING, decode_quality_batch, encode_pose_batch

    _, session = service
    T = look_at_T_cw([[14.0, 0.0, 4.0]], [0.0, 0.0, 0.0])
    for lights, warnings in (([], ["no light: nothing is lit"]), ([SUN], [])):
        payload = encode_pose_batch("T_cw", T.reshape(1, 16), lights=lights)
        (reply,) = list(session.get("lidia/v1/maps/demo/quality", payload=payload,
                                    encoding=zenoh.Encoding(POSE_BATCH_ENCODING), timeout=30))  # fmt: skip
        header, table = decode_quality_batch(reply.ok.payload.to_bytes())
        assert header["warnings"] == warnings and (table[0, 0] == 0) == (not lights) and np.isfinite(table).all()
