"""`lidia plan`: a path as JSON, and the Fig. 7-like figure of LIDIA and FIF paths under the paper's suns."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from lidia_cli.main import EXIT_INVALID_INPUT, app

runner = CliRunner()


def test_plan_json_and_plot(tmp_path):
    (tmp_path / "lights.json").write_text(json.dumps({"lights": [{"type": "sun", "direction": [0, 0, -1]}]}))
    r = runner.invoke(app, ["plan", "demo", "--lights", str(tmp_path / "lights.json"), "--iterations", "400", "--json"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert (
        doc["found"]
        and doc["nodes"][0]["pose"]["position"]["y"] > 10
        and doc["nodes"][-1]["pose"]["position"]["y"] < -10
    )
    out = tmp_path / "fig7.png"
    r = runner.invoke(app, ["plan", "demo", "--iterations", "60", "--plot", str(out)])
    assert r.exit_code == 0, r.output
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000


def test_plan_bad_input_exits_3():
    r = runner.invoke(app, ["plan", "demo", "--start", "1,2"])
    assert r.exit_code == EXIT_INVALID_INPUT and "--start" in r.stderr
    r = runner.invoke(app, ["plan", "demo", "--model", "best"])
    assert r.exit_code == EXIT_INVALID_INPUT and "model" in r.stderr
