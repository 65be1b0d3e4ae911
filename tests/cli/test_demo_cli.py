"""`lidia demo`: prints its tables, or one JSON document equal to the core's numbers; bad options exit 3."""

from __future__ import annotations

import json

import numpy as np
from typer.testing import CliRunner

from lidia_cli.main import EXIT_INVALID_INPUT, app
from lidia_core import score
from lidia_core.demo import demo_map, demo_ring, demo_suns

runner = CliRunner()


def test_demo_json_matches_the_core():
    result = runner.invoke(app, ["demo", "--json", "--n-poses", "6", "--n-directions", "50"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    demo = demo_map()  # the demo scores with the landmarks' normals (the side-aware lighting rule)
    suns = demo_suns()
    assert [row["sun"] for row in doc["suns"]] == list(suns)
    for row in doc["suns"]:
        expected = score(demo.landmarks, demo.scene, demo.camera, demo_ring(6), [suns[row["sun"]]], normals=demo.normals)
        np.testing.assert_allclose(row["ring"]["lidia"], expected.lidia, rtol=1e-12)
        np.testing.assert_allclose(row["ring"]["fif"], expected.fif, rtol=1e-12)
        assert row["ring"]["n_lidia_mean"] == expected.n_lidia.mean()
        assert row["best_view"]["lidia"]["quality"] <= row["best_view"]["fif"]["quality"]


def test_demo_prints_tables():
    result = runner.invoke(app, ["demo", "--n-poses", "4", "--n-directions", "20"])
    assert result.exit_code == 0, result.output
    assert "LIDIA" in result.stdout and "FIF" in result.stdout and "from +x" in result.stdout


def test_demo_bad_metric_exits_with_invalid_input_code_and_one_line():
    result = runner.invoke(app, ["demo", "--metric", "volume"])
    assert result.exit_code == EXIT_INVALID_INPUT
    assert result.stderr.strip().count("\n") == 0 and "metric" in result.stderr
