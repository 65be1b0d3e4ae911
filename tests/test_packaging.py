"""A conventional install: version ranges in pyproject.toml, the exact set in constraints.txt, OpenCV and matplotlib
in the ``eval`` extra, and a command line that starts without numba, SciPy, the web stack or the extras."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: pytest itself depends on tomli there
    tomllib = pytest.importorskip("tomli")

ROOT = Path(__file__).resolve().parents[1]
PROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
DEPENDENCIES = [Requirement(d) for d in PROJECT["dependencies"]]
EXTRAS = {name: [Requirement(d) for d in deps] for name, deps in PROJECT["optional-dependencies"].items()}


def constraints() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, _, version = line.partition("==")
            assert version, f"constraints.txt pins exact versions, not {line!r}"
            pins[canonicalize_name(name)] = version
    return pins


def test_dependencies_are_ranges_not_exact_pins():
    for req in DEPENDENCIES + [r for reqs in EXTRAS.values() for r in reqs]:
        operators = {spec.operator for spec in req.specifier}
        assert "==" not in operators and "===" not in operators, f"{req} is pinned: pin it in constraints.txt"


def test_pycolmap_is_the_4x_api_the_ingest_uses():
    (pycolmap,) = [r for r in DEPENDENCIES if r.name == "pycolmap"]
    assert pycolmap.specifier.contains("4.2.1") and not pycolmap.specifier.contains("3.12")
    assert not pycolmap.specifier.contains("5.0")


def test_opencv_and_matplotlib_are_only_in_the_eval_extra():
    names = {canonicalize_name(r.name) for r in DEPENDENCIES}
    assert not names & {"opencv-python-headless", "opencv-python", "matplotlib"}
    assert {canonicalize_name(r.name) for r in EXTRAS["eval"]} == {"opencv-python-headless", "matplotlib"}


def test_constraints_pin_every_declared_package_within_its_range():
    pins = constraints()
    for req in DEPENDENCIES + EXTRAS["test"] + EXTRAS["eval"]:
        name = canonicalize_name(req.name)
        assert name in pins, f"{req.name} is not in constraints.txt"
        assert req.specifier.contains(pins[name], prereleases=True), f"{req.name}=={pins[name]} is outside {req}"


HEAVY = ("numba", "scipy", "embreex", "trimesh", "fastapi", "zenoh", "cv2", "matplotlib", "uvicorn")


@pytest.mark.parametrize("argv", [["--help"], ["maps", "list", "--json"]])
def test_the_command_line_starts_without_the_heavy_modules(argv, tmp_path):
    code = (
        "import json, sys\n"
        f"sys.argv = ['lidia', *{argv!r}, *(['--store', {str(tmp_path)!r}] if 'maps' in {argv!r} else [])]\n"
        "from lidia_cli.main import main\n"
        "try:\n    main()\nexcept SystemExit as exc:\n    assert not exc.code, exc.code\n"
        f"print(json.dumps([m for m in {HEAVY!r} if m in sys.modules]), file=sys.stderr)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert json.loads(done.stderr.strip().splitlines()[-1]) == []
