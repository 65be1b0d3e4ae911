"""Settings of the service and the CLI, from ``LIDIA_*`` environment variables (or passed in by tests).

=========================  ===========================  ==========================================================
setting                    environment                  meaning (default)
=========================  ===========================  ==========================================================
``store``                  ``LIDIA_STORE``              map store root (the user data directory)
``host`` / ``port``        ``LIDIA_HOST`` / ``_PORT``   where the HTTP server listens (127.0.0.1 / 8000)
``demo``                   ``LIDIA_DEMO``               serve the built-in demo map as ``demo`` (false)
``max_poses``              ``LIDIA_MAX_POSES``          poses per request (10,000)
``max_upload_bytes``       ``LIDIA_MAX_UPLOAD_BYTES``   request body or input file bytes (512 MiB)
``max_body_bytes``         ``LIDIA_MAX_BODY_BYTES``     JSON request bodies (64 MiB)
``cache_bytes``            ``LIDIA_CACHE_BYTES``        memory budget of the map and mask cache (1 GiB)
``api_token``              ``LIDIA_API_TOKEN``          bearer token required to create or delete maps (none)
``cors_origins``           ``LIDIA_CORS_ORIGINS``       allowed CORS origins, JSON list (none: CORS off)
``zenoh``                  ``LIDIA_ZENOH``              run the zenoh side (true)
``zenoh_config``           ``LIDIA_ZENOH_CONFIG``       zenoh JSON5 config file (none)
``zenoh_listen``           ``LIDIA_ZENOH_LISTEN``       zenoh endpoints to listen on, JSON list
``zenoh_connect``          ``LIDIA_ZENOH_CONNECT``      zenoh endpoints to connect to, JSON list
``zenoh_mode``             ``LIDIA_ZENOH_MODE``         peer, client or router (peer)
``instance``               ``LIDIA_INSTANCE``           name in the liveliness token ``lidia/v1/alive/{instance}``
``zenoh_workers``          ``LIDIA_ZENOH_WORKERS``      threads answering zenoh queries (4)
``max_score_work``         ``LIDIA_MAX_SCORE_WORK``     scoring: poses × landmarks (5e9)
``max_view_work``          ``LIDIA_MAX_VIEW_WORK``      best-view: directions × rolls × landmarks (3e9)
``max_orientations``       ``LIDIA_MAX_ORIENTATIONS``   best-view: directions × rolls (1,000,000)
``max_plan_work``          ``LIDIA_MAX_PLAN_WORK``      plan: iterations × cost of a node (see the README) (2e7)
``operation_timeout_s``    ``LIDIA_OPERATION_TIMEOUT_S`` deadline of one heavy operation, seconds (60)
``ingest_timeout_s``       ``LIDIA_INGEST_TIMEOUT_S``   deadline of one upload's ingest, seconds (900)
``max_concurrent``         ``LIDIA_MAX_CONCURRENT``     heavy operations at once (8)
``queue_wait_s``           ``LIDIA_QUEUE_WAIT_S``       how long one waits for a slot before its 503 (2 s)
``max_landmarks``          ``LIDIA_MAX_LANDMARKS``      landmarks of an ingested map (5,000,000)
``max_faces``              ``LIDIA_MAX_FACES``          mesh faces of an ingested map (5,000,000)
=========================  ===========================  ==========================================================

Heavy operations are scoring, best-view, planning and ingest. An empty or whitespace-only ``api_token`` and a
token with characters outside printable ASCII are configuration errors.
"""

from __future__ import annotations

import os
import re
import socket
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


def default_store_root() -> Path:
    """``$LIDIA_STORE`` if set, else the user's data directory (``~/.local/share/lidia/store`` on Linux)."""
    env = os.environ.get("LIDIA_STORE")
    if env:
        return Path(env)
    from platformdirs import user_data_dir

    return Path(user_data_dir("lidia", appauthor=False)) / "store"


def default_instance() -> str:
    """``host-pid`` as a zenoh key chunk (never starting with a digit)."""
    name = re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname()) or "host"
    return f"i-{name}-{os.getpid()}"


class Settings(BaseSettings):
    """Every setting, with its ``LIDIA_`` environment variable (``store`` ↔ ``LIDIA_STORE``, …)."""

    model_config = SettingsConfigDict(env_prefix="LIDIA_", extra="ignore")

    store: Path = Field(default_factory=default_store_root, description="map store root")
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
    demo: bool = False
    max_poses: int = Field(default=10_000, gt=0)
    max_upload_bytes: int = Field(default=512 << 20, gt=0, description="largest accepted upload or input file")
    max_body_bytes: int = Field(default=64 << 20, gt=0, description="largest accepted JSON request body")
    cache_bytes: int = Field(default=1 << 30, gt=0)
    api_token: str | None = None
    cors_origins: list[str] = []
    zenoh: bool = True
    zenoh_config: Path | None = None
    zenoh_listen: list[str] = []
    zenoh_connect: list[str] = []
    zenoh_mode: Literal["peer", "client", "router"] = "peer"
    instance: str = Field(default_factory=default_instance)
    zenoh_workers: int = Field(default=4, gt=0, le=256)
    max_score_work: int = Field(default=5_000_000_000, gt=0)
    max_view_work: int = Field(default=3_000_000_000, gt=0)
    max_orientations: int = Field(default=1_000_000, gt=0)
    max_plan_work: int = Field(default=20_000_000, gt=0)
    operation_timeout_s: float = Field(default=60.0, gt=0, allow_inf_nan=False)
    ingest_timeout_s: float = Field(default=900.0, gt=0, allow_inf_nan=False)
    max_concurrent: int = Field(default=8, gt=0, le=1024)
    queue_wait_s: float = Field(default=2.0, ge=0, le=60, allow_inf_nan=False)
    max_landmarks: int = Field(default=5_000_000, gt=0)
    max_faces: int = Field(default=5_000_000, gt=0)

    @field_validator("api_token")
    @classmethod
    def _usable_token(cls, value: str | None) -> str | None:
        if value is None:
            return None
        if not value.strip():
            raise ValueError("api_token is empty or whitespace: set a real token or unset LIDIA_API_TOKEN")
        if value != value.strip():
            raise ValueError("api_token has leading or trailing whitespace, which no Authorization header can carry")
        if not all(33 <= ord(c) <= 126 for c in value):
            raise ValueError("api_token must be printable ASCII without spaces (HTTP headers cannot carry the rest)")
        return value

    @field_validator("instance")
    @classmethod
    def _key_chunk(cls, value: str) -> str:
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_-]{0,127}", value):
            raise ValueError(
                "instance must be a zenoh key chunk: letters, digits, '_' or '-', not starting with a digit"
            )
        return value
