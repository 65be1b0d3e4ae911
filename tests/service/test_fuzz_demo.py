"""Schemathesis with ``map_id`` fixed to the demo map: no 5xx and nothing off the schema, whatever the body.

The work limits are scaled down from the defaults (keeping their ratio to the deadline generous), so that an
expensive request gets its 413 at once and every accepted one ends long before its deadline: a 503 or 504 would
count as a server error here. The suite runs about a hundred cases; ``python bench/fuzz_service.py --cases N``
runs more.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest
import schemathesis
import schemathesis.checks as checks
from hypothesis import HealthCheck, settings

from lidia_service.app import create_app
from lidia_service.settings import Settings

CASES = int(os.environ.get("LIDIA_FUZZ_CASES", "8"))
_store = Path(os.environ.get("LIDIA_FUZZ_STORE") or tempfile.mkdtemp(prefix="lidia-fuzz-"))
# About 0.1 s of best-view and 0.5 s of planning on the demo map at most, against a 30 s deadline.
_app = create_app(Settings(store=_store, demo=True, zenoh=False, instance="fuzz", max_upload_bytes=1 << 20,
                           max_concurrent=64, max_poses=200, max_view_work=20_000_000, max_plan_work=600_000,
                           operation_timeout_s=30.0))  # fmt: skip
schema = schemathesis.openapi.from_asgi("/openapi.json", _app)


@pytest.fixture(scope="module", autouse=True)
def _lifespan():
    from fastapi.testclient import TestClient

    with TestClient(_app):
        yield
    if "LIDIA_FUZZ_STORE" not in os.environ:  # our own temporary store
        import shutil

        shutil.rmtree(_store, ignore_errors=True)


@schema.exclude(operation_id=["delete_map"]).parametrize()
@settings(max_examples=CASES, deadline=None, suppress_health_check=list(HealthCheck), database=None)
def test_demo_map_never_answers_5xx_or_off_schema(case):
    if "map_id" in (case.path_parameters or {}):
        case.path_parameters["map_id"] = "demo"
    case.call_and_validate(checks=[checks.not_a_server_error, checks.response_schema_conformance,
                                   checks.status_code_conformance, checks.content_type_conformance])  # fmt: skip
