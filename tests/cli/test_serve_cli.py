"""`lidia serve` as a real process: what it prints at start, and the start failures that explain themselves."""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from lidia_cli.startup import EXIT_ADDRESS, EXIT_INVALID_INPUT, EXIT_ZENOH
from tests.service.conftest import free_port, zenoh_peer_config

LIDIA = [sys.executable, "-c", "from lidia_cli.main import main; main()"]


def _env(tmp_path: Path) -> dict:
    return {**os.environ, "LIDIA_STORE": str(tmp_path / "store"), "NO_COLOR": "1", "COLUMNS": "200"}


def _fails(tmp_path, *args) -> subprocess.CompletedProcess:
    return subprocess.run([*LIDIA, "serve", *args], capture_output=True, text=True, timeout=60, env=_env(tmp_path))


def _one_line_before_serving(r: subprocess.CompletedProcess) -> str:
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("lidia: error: "), r.stderr
    assert "serving" not in r.stderr and "Traceback" not in r.stderr and r.stdout == ""
    return lines[0]


def test_serve_on_a_port_in_use_says_so_and_exits_address(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        r = _fails(tmp_path, "--port", str(port), "--no-zenoh")
    assert r.returncode == EXIT_ADDRESS
    assert f"127.0.0.1:{port}" in _one_line_before_serving(r) and "in use" in r.stderr


def test_serve_with_an_unreachable_router_says_so_and_exits_zenoh(tmp_path):
    router = f"tcp/127.0.0.1:{free_port()}"  # nothing listens there
    r = _fails(tmp_path, "--port", "0", "--zenoh-mode", "client", "--zenoh-connect", router)
    assert r.returncode == EXIT_ZENOH
    line = _one_line_before_serving(r)
    assert "zenoh could not start" in line and router in line and ".rs:" not in line


def test_serve_with_a_malformed_zenoh_config_names_the_file_and_exits_invalid_input(tmp_path):
    bad = tmp_path / "zenoh.json5"
    bad.write_text('{ mode: "peer", listen: { endpoints: [ }')
    r = _fails(tmp_path, "--port", "0", "--zenoh-config", str(bad))
    assert r.returncode == EXIT_INVALID_INPUT and str(bad) in _one_line_before_serving(r)


def test_serve_prints_its_rest_address_and_the_zenoh_endpoint_it_really_listens_on(tmp_path):
    proc = subprocess.Popen([*LIDIA, "serve", "--demo", "--port", "0", "--zenoh-listen", "tcp/127.0.0.1:0"],
                            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=_env(tmp_path))  # fmt: skip
    try:
        lines, deadline = [], time.monotonic() + 60
        while not any("serving on" in ln for ln in lines) and time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            lines.append(line)
        text = "".join(lines)
        rest = re.search(r"REST on (http://127\.0\.0\.1:(\d+))", text)
        zen = re.search(r"listening on (tcp/127\.0\.0\.1:(\d+))", text)
        assert rest and zen and int(rest.group(2)) > 0 and int(zen.group(2)) > 0, text  # real ports, not 0
        deadline = time.monotonic() + 60
        while True:  # uvicorn finishes its start after the line
            try:
                assert httpx.get(f"{rest.group(1)}/healthz", timeout=2).status_code == 200
                break
            except httpx.TransportError:
                assert time.monotonic() < deadline
                time.sleep(0.2)
        import zenoh

        with zenoh.open(zenoh_peer_config(connect=[zen.group(1)])) as session:
            time.sleep(0.5)
            replies = list(session.get("lidia/v1/maps", timeout=10))
        assert [m["name"] for m in json.loads(replies[0].ok.payload.to_bytes())] == ["demo"]
    finally:
        proc.terminate()
        proc.wait(timeout=30)


@pytest.mark.parametrize("host", ["203.0.113.7", "no-such-host.invalid"])
def test_serve_on_an_address_not_of_this_machine_exits_address(tmp_path, host):
    # With a token: a host beyond loopback is allowed, and this one is not of this machine.
    r = subprocess.run([*LIDIA, "serve", "--host", host, "--port", "0", "--no-zenoh"], capture_output=True, text=True,
                       timeout=60, env={**_env(tmp_path), "LIDIA_API_TOKEN": "a-token-for-this-test"})  # fmt: skip
    assert r.returncode == EXIT_ADDRESS and host in _one_line_before_serving(r)
