"""The README stays true: its two commands, and its wire-format example parses and means what it says."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from lidia_service.schemas import QualityRequest, parse_model, poses_to_T_cw

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()


def test_readme_opens_with_the_demo_and_test_commands():
    first_block = README.split("```bash", 1)[1].split("```", 1)[0]
    commands = [line for line in first_block.splitlines() if line.strip() and not line.startswith("#")]
    assert commands[0].endswith("lidia demo") and "pip install -e ." in commands[0]
    assert "pytest" in commands[1] and '-c constraints.txt -e ".[test,eval,view]"' in commands[1]
    ci = (Path(__file__).resolve().parents[1] / ".ci" / "run").read_text()
    assert '-c constraints.txt -e ".[test,eval,view]"' in ci and "pytest" in ci


def test_readme_wire_example_is_one_pose_in_three_forms():
    block = re.search(r"```json\n(\{\n  \"poses\".*?)```", README, re.S).group(1)
    request = parse_model(QualityRequest, json.loads(block), "README")
    T = poses_to_T_cw(request.poses, request.camera_frame)
    np.testing.assert_allclose(T[1], T[0], atol=1e-12)
    np.testing.assert_allclose(T[2], T[0], atol=1e-12)
    np.testing.assert_allclose(-T[0, :3, :3].T @ T[0, :3, 3], [14.0, 0.0, 4.0], atol=1e-12)
    np.testing.assert_allclose(T[0, 2, :3], [-1.0, 0.0, 0.0], atol=1e-12)  # looking along -x


# ----------------------------------------------------------------------------------------------------------------
# Every command block runs as written
# ----------------------------------------------------------------------------------------------------------------
# Each ```bash and ```python block of the README runs from a copy of the repository root (examples/ and all), with
# the venv's `lidia` first on PATH and LIDIA_STORE=store, one block after the other in README order. A comment
# just before a block says how it runs:
#   <!-- readme-test: serve -->        each line starts a server: it must print "serving" and answer /healthz, or,
#                                      when its comment says "exits N", exit N with one line on stderr;
#   <!-- readme-test: with-server -->  the block runs against `lidia serve --demo --zenoh-config examples/zenoh.json5`;
#   <!-- readme-test: skip: why -->    not run (the set-up itself, data not shipped), the reason says why.
# Ports: 8000, 9000, 7447, 8080 and 8786 are replaced by free ones (in the commands and in the copied zenoh.json5).

import os  # noqa: E402
import shutil  # noqa: E402
import socket  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import pytest  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"(?:<!-- readme-test: (?P<mark>[a-z-]+)(?::\s*(?P<why>[^>]*?))? -->\n)?```(?P<lang>bash|python)\n(?P<body>.*?)```", re.S)


def readme_blocks() -> list[dict]:
    blocks = []
    for m in BLOCK.finditer(README):
        line = README.count("\n", 0, m.start("lang")) + 1
        blocks.append({"mark": m.group("mark"), "why": m.group("why"), "lang": m.group("lang"),
                       "body": m.group("body"), "id": f"{m.group('lang')}-line{line}"})  # fmt: skip
    return blocks


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    """A copy of the repository root's files the README uses, with free ports in place of the README's."""
    d = tmp_path_factory.mktemp("readme")
    shutil.copytree(ROOT / "examples", d / "examples")
    ports = {name: str(_free_port()) for name in ("8000", "9000", "7447", "8080", "8786")}
    cfg = d / "examples" / "zenoh.json5"
    cfg.write_text(cfg.read_text().replace("7447", ports["7447"]))
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
           "LIDIA_STORE": str(d / "store"), "LIDIA_PORT": ports["8000"], "NO_COLOR": "1", "COLUMNS": "160"}  # fmt: skip
    env.pop("LIDIA_API_TOKEN", None)
    env.pop("ZENOH_CONFIG", None)
    # `lidia serve` lines that name no zenoh config: a loopback peer without scouting (the machine is shared)
    quiet = d / "zenoh-test.json5"
    quiet.write_text(json.dumps({"mode": "peer", "listen": {"endpoints": [f"tcp/127.0.0.1:{_free_port()}"]},
                                 "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}))  # fmt: skip
    env["LIDIA_ZENOH_CONFIG"] = str(quiet)
    return {"dir": d, "env": env, "ports": ports}


def _ported(text: str, ports: dict) -> str:
    for old, new in ports.items():
        text = re.sub(rf"(?<=[:= ]){old}\b", new, text)
    return text


def _run_block(block: dict, wd: dict, timeout: float = 240) -> subprocess.CompletedProcess:
    body = _ported(block["body"], wd["ports"])
    argv = ["bash", "-e", "-o", "pipefail", "-c", body] if block["lang"] == "bash" else [sys.executable, "-c", body]
    return subprocess.run(argv, cwd=wd["dir"], env=wd["env"], capture_output=True, text=True, timeout=timeout)


def _wait_healthy(proc: subprocess.Popen, url: str, seconds: float = 60, path: str = "/healthz") -> None:
    import httpx

    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"the server exited with {proc.returncode}"
        try:
            if httpx.get(f"{url}{path}", timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise AssertionError(f"{url} did not answer")


def _serve_line(line: str, wd: dict) -> None:
    command = _ported(line.split("#", 1)[0].strip(), wd["ports"])
    expected = re.search(r"exits (\d+)", line.split("#", 1)[1] if "#" in line else "")
    proc = subprocess.Popen(["bash", "-c", f"exec {command}"], cwd=wd["dir"], env=wd["env"], text=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    try:
        if expected:
            _, err = proc.communicate(timeout=60)
            lines = [ln for ln in err.splitlines() if ln.strip()]
            assert proc.returncode == int(expected.group(1)), err
            assert len(lines) == 1 and lines[0].startswith("lidia: error: ") and "serving" not in err, err
            return
        port = re.search(r"--port (\d+)", command)
        url = f"http://127.0.0.1:{port.group(1) if port else wd['ports']['8000']}"
        _wait_healthy(proc, url, path="/" if command.startswith("lidia view") else "/healthz")  # the view's page
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.communicate(timeout=30)


BLOCKS = readme_blocks()


def test_readme_has_its_command_blocks_and_every_mark_is_known():
    assert len(BLOCKS) >= 8
    assert {b["mark"] for b in BLOCKS} <= {None, "serve", "with-server", "skip"}  # no block is left out for its time
    assert all(b["why"] for b in BLOCKS if b["mark"] == "skip")  # a reason for each block not run


@pytest.fixture(scope="module")
def demo_server(workdir):
    """`lidia serve --demo --zenoh-config examples/zenoh.json5` on the free ports, for the with-server blocks."""
    proc = subprocess.Popen(["lidia", "serve", "--demo", "--zenoh-config", "examples/zenoh.json5"], cwd=workdir["dir"],
                            env=workdir["env"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        _wait_healthy(proc, f"http://127.0.0.1:{workdir['ports']['8000']}")
        time.sleep(0.5)  # the zenoh queryables are declared in the app's start-up, before /healthz answers
        yield proc
    finally:
        proc.terminate()
        proc.communicate(timeout=30)


@pytest.mark.parametrize("block", BLOCKS, ids=[b["id"] for b in BLOCKS])
def test_readme_block_runs_as_written(block, workdir, request):
    if block["mark"] == "skip":
        pytest.skip(f"README says: {block['why']}")
    if block["mark"] == "serve":
        for line in block["body"].splitlines():
            if line.strip() and not line.startswith("#"):
                _serve_line(line, workdir)
        return
    if block["mark"] == "with-server":
        request.getfixturevalue("demo_server")
    r = _run_block(block, workdir)
    assert r.returncode == 0, f"stdout:\n{r.stdout[-3000:]}\nstderr:\n{r.stderr[-3000:]}"
    assert "Traceback" not in r.stderr
    if block["mark"] == "with-server":
        docs, text = [], r.stdout.strip()
        while text and block["lang"] == "bash":  # each curl answers one JSON document: none is a problem
            doc, end = json.JSONDecoder().raw_decode(text)
            docs.append(doc)
            text = text[end:].strip()
        assert not any(isinstance(d, dict) and str(d.get("type", "")).startswith("urn:lidia:problem") for d in docs), docs
        if block["lang"] == "python":
            assert "error:" not in r.stdout and "alive: ['lidia/v1/alive/" in r.stdout, r.stdout


def test_readme_exit_code_table_is_the_clis():
    import lidia_cli.main as cli

    table = README.split("### Exit codes", 1)[1].split("\n\n", 2)[1]
    documented = {int(m.group(1)) for m in re.finditer(r"^\| (\d+) \|", table, re.M)}
    constants = {v for k, v in vars(cli).items() if k.startswith("EXIT_") and isinstance(v, int)}
    assert documented == constants | {0, 2}  # 0 success and 2 click's usage error have no constant
