"""Bad input to the CLI ends in one line on stderr and its documented exit code, never a traceback."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from lidia_cli.main import EXIT_INVALID_INPUT, _is_loopback, app

runner = CliRunner()
DEEP = "[" * 100_000 + "]" * 100_000
CAMERA = {"fx": 500, "fy": 500, "cx": 320, "cy": 240, "width": 640, "height": 480}
POSES = {"poses": [{"position": {"x": 14, "y": 0, "z": 4}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}]}


def lidia(*args, env=None):
    return runner.invoke(app, [str(a) for a in args], env=env)


def one_line_error(result, code: int, *words: str) -> None:
    assert result.exit_code == code, result.output
    # Progress lines of the stages started may come first (stderr is not a terminal); the error is one line.
    errors = [line for line in result.stderr.splitlines() if not line.startswith("lidia: ingest:")]
    assert len(errors) == 1 and errors[0].startswith("lidia: error: "), result.stderr
    assert "Traceback" not in result.output
    for word in words:
        assert word in result.stderr


def test_score_out_into_a_missing_folder_exits_3_before_scoring(tmp_path):
    (tmp_path / "poses.json").write_text(json.dumps(POSES))
    r = lidia("score", "demo", "--poses", tmp_path / "poses.json", "--out", tmp_path / "nowhere" / "x.json")
    one_line_error(r, EXIT_INVALID_INPUT, "nowhere", "does not exist")
    r = lidia("score", "demo", "--poses", tmp_path / "poses.json", "--out", tmp_path)
    one_line_error(r, EXIT_INVALID_INPUT, "is a folder")


def test_plan_plot_into_a_missing_folder_exits_3(tmp_path):
    one_line_error(lidia("plan", "demo", "--iterations", "5", "--plot", tmp_path / "nowhere" / "p.png"),
                   EXIT_INVALID_INPUT, "does not exist")  # fmt: skip


@pytest.mark.parametrize("option", ["--poses", "--lights"])
def test_deeply_nested_pose_and_light_files_exit_3(tmp_path, option):
    (tmp_path / "poses.json").write_text(json.dumps(POSES))
    (tmp_path / "deep.json").write_text('{"poses": ' + DEEP + "}" if option == "--poses" else DEEP)
    args = ["--poses", tmp_path / "deep.json"] if option == "--poses" else ["--poses", tmp_path / "poses.json",
                                                                           "--lights", tmp_path / "deep.json"]  # fmt: skip
    one_line_error(lidia("score", "demo", *args), EXIT_INVALID_INPUT, "deep.json", "nested too deeply")


def test_a_deeply_nested_camera_file_exits_3(tmp_path):
    np.save(tmp_path / "p.npy", np.random.default_rng(0).normal(size=(10, 3)))
    (tmp_path / "cam.json").write_text(DEEP)
    r = lidia("ingest", "points", tmp_path / "p.npy", "--camera", tmp_path / "cam.json", "--name", "x",
              "--store", tmp_path / "store")  # fmt: skip
    one_line_error(r, EXIT_INVALID_INPUT, "cam.json", "nested too deeply")


def test_lying_and_complex_npy_files_exit_3(tmp_path):
    from tests.helpers.ingest import lying_npy

    (tmp_path / "cam.json").write_text(json.dumps(CAMERA))
    lying_npy(tmp_path / "huge.npy")
    np.save(tmp_path / "cplx.npy", np.ones((4, 3), dtype=np.complex64))
    for name, words in (("huge.npy", ("claims shape",)), ("cplx.npy", ("complex64",))):
        r = lidia("ingest", "points", tmp_path / name, "--camera", tmp_path / "cam.json", "--name", "x",
                  "--store", tmp_path / "store")  # fmt: skip
        one_line_error(r, EXIT_INVALID_INPUT, name, *words)


def test_serve_refuses_a_public_host_without_a_token(tmp_path):
    r = lidia("serve", "--host", "0.0.0.0", "--store", tmp_path, "--no-zenoh", env={"LIDIA_API_TOKEN": None})
    one_line_error(r, EXIT_INVALID_INPUT, "LIDIA_API_TOKEN", "--allow-open-writes")


@pytest.mark.parametrize("token", ["", "  ", "pässwort"])
def test_an_unusable_token_is_a_configuration_error(tmp_path, token):
    (tmp_path / "poses.json").write_text(json.dumps(POSES))
    r = lidia("serve", "--store", tmp_path, "--no-zenoh", env={"LIDIA_API_TOKEN": token})
    one_line_error(r, EXIT_INVALID_INPUT, "api_token")


@pytest.mark.parametrize(
    "host, loopback",
    [("127.0.0.1", True), ("127.1.2.3", True), ("::1", True), ("[::1]", True), ("localhost", True),
     ("0.0.0.0", False), ("::", False), ("192.168.1.4", False), ("example.org", False)],
)  # fmt: skip
def test_loopback_hosts(host, loopback):
    assert _is_loopback(host) is loopback
