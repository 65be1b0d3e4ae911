"""The container files stay true to the code: docker/Dockerfile and docker/compose.yaml.

No Docker engine is needed: the files are parsed, every ``LIDIA_*`` variable they set is validated by the real
``Settings``, the command they run is checked against the real CLI, and the image's HEALTHCHECK probe is run
against a real ``lidia serve`` on this machine.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from lidia_cli.main import app as cli_app
from lidia_service.settings import Settings

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: pytest itself depends on tomli there
    tomllib = pytest.importorskip("tomli")

ROOT = Path(__file__).resolve().parents[2]
DOCKER = ROOT / "docker"
DOCKERFILE = DOCKER / "Dockerfile"
COMPOSE = DOCKER / "compose.yaml"
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
PREFIX = "LIDIA_"
ZENOH_DEFAULT_PORT = 7447


# ----------------------------------------------------------------------------------------------------------------
# parsing
# ----------------------------------------------------------------------------------------------------------------
def dockerfile_instructions(text: str) -> list[tuple[str, str]]:
    """(KEYWORD, arguments) for each instruction, with continuation lines joined and comments dropped."""
    instructions, buffer = [], ""
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.endswith("\\"):
            buffer += line[:-1] + " "
            continue
        keyword, _, rest = (buffer + line).partition(" ")
        instructions.append((keyword.upper(), rest.strip()))
        buffer = ""
    assert not buffer, "the Dockerfile ends inside a continued line"
    return instructions


def exec_form(arguments: str, what: str) -> list[str]:
    """A JSON-array (exec form) argument list; shell form would put /bin/sh between docker and the process."""
    assert arguments.startswith("["), f"{what} must use the exec (JSON array) form, not {arguments!r}"
    argv = json.loads(arguments)
    assert isinstance(argv, list) and argv and all(isinstance(a, str) for a in argv), what
    return argv


def env_pairs(arguments: str) -> dict[str, str]:
    """The variables of one ENV instruction: ``ENV A=1 B="2 3"`` or the legacy ``ENV A 1``."""
    words = shlex.split(arguments)
    if words and "=" not in words[0]:
        return {words[0]: arguments.split(None, 1)[1] if len(words) > 1 else ""}
    return dict(word.split("=", 1) for word in words)


def only(instructions: list[tuple[str, str]], keyword: str) -> list[str]:
    return [rest for kw, rest in instructions if kw == keyword]


def last(instructions: list[tuple[str, str]], keyword: str) -> str:
    found = only(instructions, keyword)
    assert found, f"the Dockerfile has no {keyword}"
    return found[-1]


def compose_environment(service: dict) -> dict[str, str]:
    """A service's environment, in either compose form (mapping or ``NAME=value`` list), as strings."""
    env = service.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.split("=", 1) for item in env)
    return {k: (str(v).lower() if isinstance(v, bool) else "" if v is None else str(v)) for k, v in env.items()}


def port_pairs(service: dict) -> list[tuple[int | None, int]]:
    """(published, container) for each of a service's ports, short (``[IP:]HOST:CONTAINER[/proto]``) or long syntax."""
    pairs = []
    for entry in service.get("ports") or []:
        if isinstance(entry, dict):
            published = entry.get("published")
            pairs.append((int(published) if published is not None else None, int(entry["target"])))
            continue
        parts = str(entry).split("/", 1)[0].split(":")
        pairs.append((int(parts[-2]) if len(parts) > 1 else None, int(parts[-1])))
    return pairs


def settings_from_env(monkeypatch: pytest.MonkeyPatch, env: dict[str, str]) -> Settings:
    """``Settings()`` as the process in the container builds it: from exactly these ``LIDIA_*`` variables."""
    for name in list(os.environ):
        if name.upper().startswith(PREFIX):
            monkeypatch.delenv(name)
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    return Settings()


def field_of(variable: str) -> str:
    """The Settings field a ``LIDIA_*`` variable sets (pydantic-settings matches names case-insensitively)."""
    assert variable.upper().startswith(PREFIX), variable
    return variable[len(PREFIX) :].lower()


def strip_ansi(text: str) -> str:
    return re.sub(r"\x1b\[[0-9;]*[A-Za-z]", "", text)


@pytest.fixture(scope="module")
def instructions() -> list[tuple[str, str]]:
    return dockerfile_instructions(DOCKERFILE.read_text())


@pytest.fixture(scope="module")
def image_env(instructions) -> dict[str, str]:
    env: dict[str, str] = {}
    for arguments in only(instructions, "ENV"):
        env.update(env_pairs(arguments))
    return env


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


@pytest.fixture(scope="module")
def lidia(compose) -> dict:
    return compose["services"]["lidia"]


@pytest.fixture(scope="module")
def zenohd(compose) -> dict:
    return compose["services"]["zenohd"]


@pytest.fixture(scope="module")
def container_env(image_env, lidia) -> dict[str, str]:
    """What the lidia container sees: the image's ENV, overridden by the compose environment."""
    return {**image_env, **compose_environment(lidia)}


# ----------------------------------------------------------------------------------------------------------------
# compose.yaml
# ----------------------------------------------------------------------------------------------------------------
def test_compose_has_the_router_and_the_service(compose):
    assert set(compose["services"]) == {"zenohd", "lidia", "lidia-replica"}
    assert "zenohd" in (compose["services"]["lidia"].get("depends_on") or [])


def test_compose_replica_is_the_service_again_on_the_same_store(compose, lidia):
    replica = compose["services"]["lidia-replica"]
    same = {k: v for k, v in replica.items() if k not in ("ports", "environment")}
    assert same == {k: v for k, v in lidia.items() if k not in ("ports", "environment")}  # image, store volume, ...
    env, env_replica = compose_environment(lidia), compose_environment(replica)
    assert {k: v for k, v in env_replica.items() if k != "LIDIA_INSTANCE"} == {
        k: v for k, v in env.items() if k != "LIDIA_INSTANCE"
    }
    assert env["LIDIA_INSTANCE"] != env_replica["LIDIA_INSTANCE"]  # each names itself in its liveliness token
    assert {pub for pub, _ in port_pairs(replica)}.isdisjoint({pub for pub, _ in port_pairs(lidia)})


def test_router_image_matches_the_python_zenoh_pin(zenohd):
    constraints = (ROOT / "constraints.txt").read_text().splitlines()
    (pin,) = [m.group(1) for line in constraints if (m := re.fullmatch(r"eclipse-zenoh==([\w.]+)", line.strip()))]
    image, _, tag = zenohd["image"].rpartition(":")
    assert image == "eclipse/zenoh" and tag == pin


def test_lidia_is_built_from_this_repository_with_this_dockerfile(lidia):
    build = lidia["build"]
    context = (DOCKER / build["context"]).resolve()
    assert context == ROOT, "the build context must be the repository root (the Dockerfile copies from it)"
    assert (context / build["dockerfile"]).resolve() == DOCKERFILE.resolve()  # compose resolves it in the context


@pytest.mark.parametrize("source", ["compose", "Dockerfile"])
def test_every_lidia_variable_is_a_setting_with_a_valid_value(source, monkeypatch, image_env, lidia):
    env = compose_environment(lidia) if source == "compose" else image_env
    variables = {k: v for k, v in env.items() if k.upper().startswith(PREFIX)}
    assert variables, f"the {source} sets no {PREFIX}* variable"
    for name in variables:
        assert field_of(name) in Settings.model_fields, f"{name} ({source}) is not a setting"
    settings = settings_from_env(monkeypatch, variables)  # raises if a value does not validate
    for name in variables:
        assert field_of(name) in settings.model_fields_set, f"{name} ({source}) was not read"


def test_the_container_settings_are_the_intended_ones(monkeypatch, container_env):
    s = settings_from_env(monkeypatch, {k: v for k, v in container_env.items() if k.upper().startswith(PREFIX)})
    assert s.host == "0.0.0.0"  # inside a container the server must listen on all interfaces
    assert s.zenoh is True
    assert s.zenoh_mode == "client"
    assert s.zenoh_connect == ["tcp/zenohd:7447"]
    assert s.demo is True
    assert s.store == Path("/data/store")


def test_the_zenoh_endpoint_is_the_router_service(monkeypatch, compose, zenohd, container_env):
    s = settings_from_env(monkeypatch, {k: v for k, v in container_env.items() if k.upper().startswith(PREFIX)})
    assert s.zenoh_connect
    router_ports = {container for _, container in port_pairs(zenohd)} | {int(p) for p in zenohd.get("expose") or []}
    for endpoint in s.zenoh_connect:
        protocol, _, address = endpoint.partition("/")
        host, _, port = address.rpartition(":")
        assert protocol == "tcp"
        assert host in compose["services"] and host != "lidia", f"{endpoint} names no router service"
        assert int(port) in router_ports | {ZENOH_DEFAULT_PORT}
    published = {pub for pub, container in port_pairs(zenohd) if container == ZENOH_DEFAULT_PORT}
    assert published == {ZENOH_DEFAULT_PORT}, "robots reach the router at tcp/<host>:7447"


def test_the_published_port_is_the_server_port(monkeypatch, instructions, lidia, container_env):
    s = settings_from_env(monkeypatch, {k: v for k, v in container_env.items() if k.upper().startswith(PREFIX)})
    pairs = port_pairs(lidia)
    assert (8000, s.port) in pairs and s.port == 8000
    exposed = {int(p.split("/")[0]) for arguments in only(instructions, "EXPOSE") for p in arguments.split()}
    assert s.port in exposed and ZENOH_DEFAULT_PORT in exposed


def test_the_store_is_a_named_volume(compose, lidia, container_env):
    mounts = [str(v).split(":") for v in lidia.get("volumes") or []]
    targets = {m[1]: m[0] for m in mounts if len(m) >= 2}
    assert container_env["LIDIA_STORE"] in targets
    assert targets[container_env["LIDIA_STORE"]] in (compose.get("volumes") or {}), "declare the named volume"


# ----------------------------------------------------------------------------------------------------------------
# the command
# ----------------------------------------------------------------------------------------------------------------
def container_argv(instructions, lidia) -> list[str]:
    """What the lidia container runs: compose's entrypoint/command over the image's ENTRYPOINT/CMD."""
    entrypoint = lidia.get("entrypoint") or exec_form(last(instructions, "ENTRYPOINT"), "ENTRYPOINT")
    command = lidia.get("command") or exec_form(last(instructions, "CMD"), "CMD")
    if isinstance(entrypoint, str):
        entrypoint = shlex.split(entrypoint)
    if isinstance(command, str):
        command = shlex.split(command)
    return [*entrypoint, *command]


def test_image_and_compose_run_lidia_serve(instructions, lidia):
    assert exec_form(last(instructions, "ENTRYPOINT"), "ENTRYPOINT") == ["lidia"]
    assert exec_form(last(instructions, "CMD"), "CMD")[:1] == ["serve"]
    argv = container_argv(instructions, lidia)
    assert argv[:2] == ["lidia", "serve"]
    assert "lidia" in PYPROJECT["project"]["scripts"]  # the console script the image installs


def test_the_command_is_a_real_cli_command_with_real_options(instructions, lidia):
    argv = container_argv(instructions, lidia)
    result = CliRunner().invoke(cli_app, [*argv[1:2], "--help"], env={"COLUMNS": "200", "NO_COLOR": "1"})
    assert result.exit_code == 0, result.output
    help_text = strip_ansi(result.output)
    assert "Usage:" in help_text and "serve" in help_text
    options = set(re.findall(r"(?<![\w-])--[a-z][\w-]*", help_text))
    assert {"--host", "--port", "--store"} <= options, "the help text was not parsed"
    for word in argv[2:]:
        if word.startswith("--"):
            assert word.split("=", 1)[0] in options, f"{word} is not an option of 'lidia {argv[1]}'"


# ----------------------------------------------------------------------------------------------------------------
# Dockerfile
# ----------------------------------------------------------------------------------------------------------------
def test_the_base_is_a_slim_python_the_project_supports(instructions):
    base = last(instructions, "FROM").split()[0]
    match = re.fullmatch(r"python:(3)\.(\d+)(?:\.\d+)?-slim(?:-\w+)?", base)
    assert match, f"{base} is not an official python *-slim image"
    minimum = re.fullmatch(r">=\s*(\d+)\.(\d+)", PYPROJECT["project"]["requires-python"].strip())
    assert (int(match.group(1)), int(match.group(2))) >= (int(minimum.group(1)), int(minimum.group(2)))


def test_the_process_runs_as_a_created_non_root_user(instructions):
    user = last(instructions, "USER").split(":")[0]
    assert user not in ("root", "0", "")
    runs = " ".join(only(instructions, "RUN"))
    assert (
        re.search(rf"useradd\b.*--uid {user}\b", runs) if user.isdigit() else re.search(rf"useradd\b.*\b{user}\b", runs)
    )
    user_at = max(i for i, (kw, _) in enumerate(instructions) if kw == "USER")
    assert all(kw not in ("ENTRYPOINT", "CMD") for kw, _ in instructions[:user_at]), "USER comes before the command"


def test_the_store_is_a_volume(instructions, image_env):
    store = image_env["LIDIA_STORE"]
    volumes = set()
    for arguments in only(instructions, "VOLUME"):
        volumes.update(json.loads(arguments) if arguments.startswith("[") else arguments.split())
    assert store in volumes
    runs = " ".join(only(instructions, "RUN"))
    assert re.search(r"chown\b", runs) and ("/data" in runs or store in runs), "the user must own the store"


def test_every_copy_source_exists_and_the_packages_are_all_copied(instructions):
    sources = set()
    for arguments in only(instructions, "COPY") + only(instructions, "ADD"):
        words = [w for w in shlex.split(arguments) if not w.startswith("--")]
        assert len(words) >= 2, arguments
        for src in words[:-1]:
            assert (ROOT / src).exists(), f"COPY source {src} is not in the repository"
            sources.add(src.rstrip("/"))
    needed = {
        "pyproject.toml",
        PYPROJECT["project"]["readme"],
        *PYPROJECT["tool"]["setuptools"]["package-dir"].values(),
    }
    assert needed <= sources, f"the image misses {sorted(needed - sources)}"
    assert any(re.search(r"pip install\b.*(?<![\w/-])\.(\s|$)", run) for run in only(instructions, "RUN"))


def healthcheck_argv(instructions) -> list[str]:
    match = re.fullmatch(r"((?:--\S+\s+)*)CMD\s+(.+)", last(instructions, "HEALTHCHECK"), re.S)
    assert match, "HEALTHCHECK must run a command"
    return exec_form(match.group(2), "HEALTHCHECK CMD")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_probe(argv: list[str], env: dict[str, str]) -> int:
    assert argv[0] in ("python", "python3"), "the slim image has no curl: probe with python"
    return subprocess.run([sys.executable, *argv[1:]], env=env, capture_output=True, timeout=30).returncode


def test_the_healthcheck_probes_healthz_on_the_server_port(instructions, image_env):
    argv = healthcheck_argv(instructions)
    probe = " ".join(argv)
    assert "/healthz" in probe and "127.0.0.1" in probe
    assert "LIDIA_PORT" in probe or f":{Settings().port}/" in probe
    assert int(image_env.get("LIDIA_PORT", Settings.model_fields["port"].default)) == 8000


def test_the_healthcheck_passes_against_lidia_serve_and_fails_without_it(instructions, tmp_path):
    """The image's own command and probe, run here: ``lidia serve`` with REST only, on a free port."""
    lidia_bin = Path(sys.executable).with_name("lidia")
    lidia_bin = str(lidia_bin) if lidia_bin.exists() else shutil.which("lidia")
    if lidia_bin is None:
        pytest.skip("the lidia console script is not installed")
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.upper().startswith(PREFIX)}
    env.update(LIDIA_PORT=str(port), LIDIA_HOST="127.0.0.1", LIDIA_ZENOH="false", LIDIA_STORE=str(tmp_path / "store"))
    argv = healthcheck_argv(instructions)
    assert run_probe(argv, env) != 0, "the probe succeeds with no server: it checks nothing"
    command = exec_form(last(instructions, "CMD"), "CMD")
    server = subprocess.Popen([lidia_bin, *command], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while run_probe(argv, env) != 0:
            assert server.poll() is None, server.stderr.read().decode(errors="replace")
            assert time.monotonic() < deadline, "lidia serve did not become healthy in 60 s"
            time.sleep(0.25)
    finally:
        server.terminate()
        try:
            server.wait(timeout=15)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
        server.stderr.close()


# ----------------------------------------------------------------------------------------------------------------
# .dockerignore and the kernels compiled at build time
# ----------------------------------------------------------------------------------------------------------------
def dockerignore_rules() -> list[tuple[bool, str]]:
    """(negated, pattern) per line of the repository's .dockerignore."""
    rules = []
    for raw in (ROOT / ".dockerignore").read_text().splitlines():
        line = raw.strip()
        if line and not line.startswith("#"):
            rules.append((line.startswith("!"), line.lstrip("!").strip("/")))
    return rules


def ignored_by_docker(path: str, rules: list[tuple[bool, str]]) -> bool:
    """Docker's rule: the last pattern that matches the path or one of its parent directories decides."""
    import fnmatch

    parts = path.split("/")
    prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    verdict = False
    for negated, pattern in rules:
        bare = pattern[3:] if pattern.startswith("**/") else None
        if any(fnmatch.fnmatchcase(p, pattern) for p in prefixes) or (
            bare is not None and any(fnmatch.fnmatchcase(part, bare) for part in parts)
        ):
            verdict = not negated
    return verdict


def test_dockerignore_sends_what_the_image_copies_and_no_environment(instructions):
    rules = dockerignore_rules()
    copied = [w for arguments in only(instructions, "COPY") for w in shlex.split(arguments)[:-1] if not w.startswith("--")]
    for src in copied:
        path = src.rstrip("/")
        files = [p for p in (ROOT / path).rglob("*.py")] if (ROOT / path).is_dir() else [ROOT / path]
        assert files, src
        for f in files:
            rel = f.relative_to(ROOT).as_posix()
            if "__pycache__" not in rel:
                assert not ignored_by_docker(rel, rules), f"{rel} is copied by the Dockerfile but ignored"
    for path in (".venv/bin/python", ".git/HEAD", "lidia_core/__pycache__/kernels.cpython-311.pyc",
                 "lidia_core/__pycache__/kernels.fov_pairs-1.py311.nbi", "tests/conftest.py", "eval-demo/results.json"):
        assert ignored_by_docker(path, rules), f"{path} would go into the build context"


def test_the_image_compiles_the_kernels_at_build_into_a_cache_its_user_owns(instructions, image_env, tmp_path):
    cache = image_env.get("NUMBA_CACHE_DIR")
    assert cache, "the image sets NUMBA_CACHE_DIR"
    (run,) = [r for r in only(instructions, "RUN") if "compile_kernels" in r]
    assert re.search(rf'chown -R 10001:10001 "?(\$NUMBA_CACHE_DIR|{re.escape(cache)})"?', run)
    codes = re.findall(r'python -c "([^"]+)"', run)
    assert len(codes) == 2 and "&" in run and "wait" in run  # the two visibility modes, at once
    # The build's own commands, run here at once into a fresh cache: they leave the compiled kernels, and a second
    # process (a new container) warming every kernel, as `lidia serve` does, loads them: it adds none of its own.
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    builds = [subprocess.Popen([sys.executable, "-c", code], env=env) for code in codes]
    assert [b.wait(timeout=240) for b in builds] == [0, 0]
    built = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "numba").rglob("*.nbc")}
    kernels = [n.split(".")[1].split("-")[0] for n in built]  # kernels.<name>-<line>.py311.<k>.nbc
    assert set(kernels) >= {"fov_pairs", "accumulate", "mounted_light_rays", "culled_pairs", "first_bad_pose"}
    # One compiled version each: the kernels take every input read-only, so no call compiles a second one.
    assert sorted(kernels) == sorted(set(kernels)), kernels
    serve_warmup = "from lidia_core.warmup import compile_kernels; compile_kernels()"
    subprocess.run([sys.executable, "-c", serve_warmup], env=env, check=True, timeout=240)
    assert {p.name: p.stat().st_mtime_ns for p in (tmp_path / "numba").rglob("*.nbc")} == built


# ----------------------------------------------------------------------------------------------------------------
# writes are not open in the container
# ----------------------------------------------------------------------------------------------------------------
def test_compose_requires_the_token_from_an_env_file(monkeypatch, lidia, container_env):
    env_files = lidia.get("env_file") or []
    entries = [e if isinstance(e, dict) else {"path": e, "required": True} for e in env_files]
    assert any(e["path"] == "lidia.env" and e.get("required", True) for e in entries), "lidia.env must be required"
    assert "LIDIA_API_TOKEN" not in compose_environment(lidia), "the token belongs in the env file, not in git"
    example = DOCKER / "lidia.env.example"
    pairs = dict(line.split("=", 1) for line in example.read_text().splitlines() if line and not line.startswith("#"))
    assert set(pairs) == {"LIDIA_API_TOKEN"}
    s = settings_from_env(monkeypatch, {**{k: v for k, v in container_env.items() if k.startswith(PREFIX)}, **pairs})
    assert s.api_token == pairs["LIDIA_API_TOKEN"] and s.host == "0.0.0.0"
    assert "docker/lidia.env" in (ROOT / ".gitignore").read_text()


def test_the_container_command_refuses_to_start_without_the_token(monkeypatch, instructions, lidia, container_env):
    argv = container_argv(instructions, lidia)
    assert "--allow-open-writes" not in argv
    env = {k: v for k, v in container_env.items() if k.startswith(PREFIX)}
    env.update(LIDIA_STORE=str(ROOT / ".pytest-never-created"), LIDIA_ZENOH="false", LIDIA_API_TOKEN=None)
    result = CliRunner().invoke(cli_app, argv[1:], env=env)
    assert result.exit_code == 3 and "LIDIA_API_TOKEN" in result.stderr, result.output
