"""The evaluation's OpenCV and matplotlib are an extra: the demo runs without them, `lidia eval` names the extra."""

from __future__ import annotations

import json
import sys

import pytest
from typer.testing import CliRunner

from lidia_cli.main import EXIT_FAILURE, app

runner = CliRunner()


@pytest.fixture
def without_eval_extra(monkeypatch):
    """OpenCV and matplotlib as if not installed: a ``None`` entry in sys.modules makes their import fail."""
    for name in [m for m in sys.modules if m == "cv2" or m.startswith(("cv2.", "matplotlib"))]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "cv2", None)
    monkeypatch.setitem(sys.modules, "matplotlib", None)


def test_demo_runs_without_the_eval_extra(without_eval_extra):
    result = runner.invoke(app, ["demo", "--json", "--n-poses", "4", "--n-directions", "20"])
    assert result.exit_code == 0, result.output
    assert len(json.loads(result.stdout)["suns"]) == 5


def test_eval_without_the_extra_says_which_to_install_and_writes_nothing(without_eval_extra, tmp_path):
    result = runner.invoke(app, ["eval", "--quick", "--out", str(tmp_path / "out")])
    assert result.exit_code == EXIT_FAILURE
    assert result.stderr.startswith("lidia: error: lidia eval needs opencv-python-headless, matplotlib")
    assert "pip install 'lidia[eval]'" in result.stderr and len(result.stderr.splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_plan_plot_without_matplotlib_says_which_extra_to_install(without_eval_extra, tmp_path):
    result = runner.invoke(app, ["plan", "demo", "--iterations", "20", "--plot", str(tmp_path / "p.png")])
    assert result.exit_code == EXIT_FAILURE
    assert "lidia plan --plot needs matplotlib" in result.stderr and "pip install 'lidia[eval]'" in result.stderr
    assert not (tmp_path / "p.png").exists()
