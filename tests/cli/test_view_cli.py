"""`lidia view` serves the viewer's page from the package (no internet) and refuses bad files with exit code 3;
`lidia serve --view` runs the view beside the REST API, over one engine."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.request

import pytest
from typer.testing import CliRunner

from lidia_cli.main import EXIT_INVALID_INPUT, app
from lidia_core.demo import demo_ring
from lidia_service.schemas import T_cw_to_wire

pytest.importorskip("viser", reason="the 3D view needs the view extra (pip install -e '.[view]')")

runner = CliRunner()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def get(url: str, timeout: float = 30.0, body: bytes | None = None) -> bytes:
    deadline = time.monotonic() + timeout
    while True:
        try:
            request = urllib.request.Request(url, data=body, headers={"content-type": "application/json"})
            with urllib.request.urlopen(request, timeout=5) as response:
                return response.read()
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def test_view_command_serves_the_viewer_page(tmp_path):
    poses = tmp_path / "poses.json"
    poses.write_text(json.dumps({"poses": [{"T_cw": T_cw_to_wire(T)["T_cw"]} for T in demo_ring(6)]}))
    lights = tmp_path / "lights.json"
    lights.write_text(json.dumps({"lights": [{"type": "sun", "direction": [-1, 0, 0]}]}))
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps({"nodes": [{"quality": 1.0, **T_cw_to_wire(T)} for T in demo_ring(4, radius=9.0)]}))
    port = free_port()
    args = ["view", "demo", "--poses", str(poses), "--lights", str(lights), "--best-view", "14,0,4",
            "--plan", str(plan), "--port", str(port), "--duration", "3", "--store", str(tmp_path / "store")]  # fmt: skip
    box = {}
    thread = threading.Thread(target=lambda: box.setdefault("result", runner.invoke(app, args)))
    thread.start()
    page = get(f"http://127.0.0.1:{port}/", timeout=20).decode()
    thread.join(30)
    result = box["result"]
    assert result.exit_code == 0, result.output
    assert "<title>Viser</title>" in page  # the client is served from the installed package
    assert f"http://127.0.0.1:{port}/" in result.stderr


@pytest.mark.parametrize("option", ["--plan", "--lights", "--poses"])
def test_view_command_bad_file_exits_3_with_one_line(tmp_path, option):
    bad = tmp_path / "bad.json"
    bad.write_text('{"neither": 1}')
    result = runner.invoke(app, ["view", "demo", option, str(bad), "--duration", "1", "--port", str(free_port())])
    assert result.exit_code == EXIT_INVALID_INPUT, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("lidia: error:") and str(bad) in lines[0]


def test_view_command_unknown_map_exits_4(tmp_path):
    result = runner.invoke(app, ["view", "nosuch", "--store", str(tmp_path), "--duration", "1"])
    assert result.exit_code == 4, result.output


def test_serve_mounts_the_view_beside_the_api(tmp_path):
    api, view = free_port(), free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "lidia_cli.main", "serve", "--demo", "--no-zenoh", "--port", str(api),
         "--store", str(tmp_path), "--view", "demo", "--view-port", str(view)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        assert b"<title>Viser</title>" in get(f"http://127.0.0.1:{view}/", timeout=60)
        body = {"poses": [{"T_cw": T_cw_to_wire(demo_ring(1)[0])["T_cw"]}], "lights": []}
        scored = json.loads(get(f"http://127.0.0.1:{api}/v1/maps/demo/quality", body=json.dumps(body).encode()))
        assert scored["results"][0]["n_lidia"] == 0  # no light: nothing lit
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        proc.stderr.close()


def test_view_without_viser_exits_1_saying_how_to_install(tmp_path):
    code = ("import sys; sys.modules['viser'] = None; sys.argv = ['lidia', 'view', 'demo', '--duration', '1']\n"
            "from lidia_cli.main import main; main()")  # fmt: skip
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "LIDIA_STORE": str(tmp_path)})  # fmt: skip
    assert proc.returncode == 1, proc.stderr
    assert proc.stderr.strip().splitlines() == ["lidia: error: the 3D view needs viser: pip install 'lidia[view]'"]


def test_lidia_help_does_not_load_the_view():
    code = ("import sys; from typer.testing import CliRunner; from lidia_cli.main import app\n"
            "assert CliRunner().invoke(app, ['--help']).exit_code == 0\n"
            "assert CliRunner().invoke(app, ['view', '--help']).exit_code == 0\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('viser', 'lidia_view')))")  # fmt: skip
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"
