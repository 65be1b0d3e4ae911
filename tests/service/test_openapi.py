"""The committed OpenAPI document is the app's, and schemathesis finds no 5xx and no schema violation."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import schemathesis
import schemathesis.checks as checks
from hypothesis import HealthCheck, settings

from lidia_service.app import create_app
from lidia_service.openapi import DEFAULT_PATH, render
from lidia_service.settings import Settings


def pinned_versions_differ() -> list[str]:
    """The packages that shape the document whose installed version is not the one of constraints.txt."""
    from importlib.metadata import version

    lines = (Path(__file__).resolve().parents[2] / "constraints.txt").read_text().splitlines()
    pins = dict(line.strip().split("==", 1) for line in lines if "==" in line and not line.startswith("#"))
    return [f"{name} {version(name)} (constraints.txt: {pins[name]})"
            for name in ("fastapi", "starlette", "pydantic", "pydantic_core") if version(name) != pins[name]]  # fmt: skip


def test_committed_openapi_is_fresh():
    if differ := pinned_versions_differ():
        pytest.skip(f"the committed document is rendered with constraints.txt's versions; installed: {', '.join(differ)}")
    committed = Path(DEFAULT_PATH).read_text(encoding="utf-8")
    assert committed == render(), "openapi/openapi.json is stale: run `python -m lidia_service.openapi`"


def test_openapi_has_stable_operation_ids_and_states_the_conventions():
    doc = json.loads(Path(DEFAULT_PATH).read_text(encoding="utf-8"))
    ids = {op["operationId"] for path in doc["paths"].values() for op in path.values()}
    assert ids == {"healthz", "readyz", "metrics", "list_maps", "get_map", "create_map", "delete_map",
                   "score_poses", "best_view", "plan_path"}  # fmt: skip
    quality = doc["paths"]["/v1/maps/{map_id}/quality"]["post"]
    assert "T_wc" in quality["description"] and "camera_link" in quality["description"]
    assert "application/problem+json" in quality["responses"]["404"]["content"]


_app = create_app(Settings(store=Path("/tmp/lidia-schemathesis-store"), demo=True, zenoh=False, instance="st",
                           max_poses=50))  # fmt: skip
schema = schemathesis.openapi.from_asgi("/openapi.json", _app)


@pytest.fixture(scope="module", autouse=True)
def _lifespan():
    from fastapi.testclient import TestClient

    with TestClient(_app):
        yield


@schema.exclude(operation_id="create_map").parametrize()
@settings(max_examples=12, deadline=None, suppress_health_check=list(HealthCheck))
def test_api_never_answers_5xx_or_off_schema(case):
    # Checks of what the service answers. "Positive data acceptance" is left out on purpose: the schema cannot say
    # that a quaternion must have unit norm or that a pose takes exactly one of its three forms, so schema-valid
    # bodies may rightly get a 422 problem.
    case.call_and_validate(checks=[checks.not_a_server_error, checks.response_schema_conformance,
                                   checks.status_code_conformance, checks.content_type_conformance,
                                   checks.allow_header_conformance])  # fmt: skip
