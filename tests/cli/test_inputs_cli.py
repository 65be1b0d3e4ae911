"""The CLI names the file an error comes from, and warns about poses inside the mesh."""

from __future__ import annotations

import json

import numpy as np
from typer.testing import CliRunner

from lidia_cli.main import EXIT_INVALID_INPUT, app
from lidia_core import look_at_T_cw

runner = CliRunner()


def _poses(tmp_path, eyes) -> str:
    T = look_at_T_cw(np.asarray(eyes, dtype=float), [0.0, 0.0, 0.0])
    path = tmp_path / "p1.json"
    path.write_text(json.dumps({"poses": [{"T_cw": t.tolist()} for t in T]}))
    return str(path)


def test_errors_in_the_lights_file_name_the_lights_file(tmp_path):
    poses = _poses(tmp_path, [[13.0, 0.0, 3.0]])
    spot = {"type": "spot", "position": [0, 0, 0], "direction": [0, 0, 1], "half_angle_deg": 200.0}
    for light, field in ((spot, "half_angle_deg"), ({"type": "sun", "direction": [0.0, 0.0, 0.0]}, "direction")):
        lights = tmp_path / "l1.json"
        lights.write_text(json.dumps({"lights": [light]}))
        r = runner.invoke(app, ["score", "demo", "--poses", poses, "--lights", str(lights)])
        assert r.exit_code == EXIT_INVALID_INPUT
        line = r.stderr.strip()
        assert str(lights) in line and field in line and "p1.json" not in line, line


def test_score_warns_about_a_camera_inside_the_mesh(tmp_path):
    poses = _poses(tmp_path, [[0.2, 0.1, 0.3], [13.0, 0.0, 3.0]])
    r = runner.invoke(app, ["score", "demo", "--poses", poses, "--json"])
    assert r.exit_code == 0, r.output
    assert "1 poses have their camera inside a closed part of the mesh" in " ".join(r.stderr.split())
    assert [p["inside_mesh"] for p in json.loads(r.stdout)["results"]] == [True, False]


def test_score_and_best_view_take_lighting_and_perturbation(tmp_path):
    poses = _poses(tmp_path, [[13.0, 0.0, 3.0]])
    r = runner.invoke(app, ["score", "demo", "--poses", poses, "--lighting", "paper", "--perturbation", "world",
                            "--json"])  # fmt: skip
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["options"]["lighting"] == doc["lighting_applied"] == "paper"
    assert doc["options"]["perturbation"] == "world"
    r = runner.invoke(app, ["best-view", "demo", "--position", "13,0,3", "--directions", "20", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["perturbation"] == "camera" and json.loads(r.stdout)["lighting_applied"] == "side"
    r = runner.invoke(app, ["score", "demo", "--poses", poses, "--lighting", "both"])
    assert r.exit_code == EXIT_INVALID_INPUT and "lighting" in r.stderr
