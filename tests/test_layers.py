"""The dependency direction of the design: lidia_core imports no web, zenoh, CLI or service module."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN_IN_CORE = {"fastapi", "starlette", "pydantic", "pydantic_settings", "uvicorn", "zenoh", "typer", "click",
                     "rich", "lidia_service", "lidia_cli", "service", "cli"}  # fmt: skip
FORBIDDEN_IN_CORE |= {"lidia_cluster", "dask", "distributed"}
#: lidia_cluster consumes lidia_core (as cli/ and service/ do) and nothing of the outer layers.
FORBIDDEN_IN_CLUSTER = FORBIDDEN_IN_CORE - {"lidia_cluster", "dask", "distributed"}


def imported_roots(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    roots = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            roots |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            roots.add(node.module.split(".")[0])
    return roots


@pytest.mark.parametrize("path", sorted((ROOT / "lidia_core").rglob("*.py")), ids=lambda p: p.name)
def test_core_module_imports_nothing_of_the_outer_layers(path):
    assert imported_roots(path) & FORBIDDEN_IN_CORE == set()


def test_layer_check_sees_a_forbidden_import(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("import numpy\nfrom fastapi import FastAPI\n")
    assert imported_roots(bad) & FORBIDDEN_IN_CORE == {"fastapi"}


@pytest.mark.parametrize("path", sorted((ROOT / "lidia_core").rglob("*.py")), ids=lambda p: p.name)
def test_core_module_imports_nothing_of_the_view(path):
    assert imported_roots(path) & {"lidia_view", "viser"} == set()


@pytest.mark.parametrize("path", sorted((ROOT / "service").rglob("*.py")), ids=lambda p: p.name)
def test_service_module_imports_neither_the_view_nor_the_cli(path):
    assert imported_roots(path) & {"lidia_view", "viser", "lidia_cli", "cli"} == set()


@pytest.mark.parametrize("path", sorted((ROOT / "lidia_view").rglob("*.py")), ids=lambda p: p.name)
def test_view_module_imports_no_cli(path):
    assert imported_roots(path) & {"lidia_cli", "cli", "typer", "click"} == set()


@pytest.mark.parametrize("path", sorted((ROOT / "lidia_cluster").rglob("*.py")), ids=lambda p: p.name)
def test_cluster_module_imports_only_the_core(path):
    assert imported_roots(path) & FORBIDDEN_IN_CLUSTER == set()
