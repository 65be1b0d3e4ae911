"""Settings of the service and the CLI, from ``LIDIA_*`` environment variables (or passed in by tests)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


def default_store_root() -> Path:
    """``$LIDIA_STORE`` if set, else the user's data directory (``~/.local/share/lidia/store`` on Linux)."""
    import os

    env = os.environ.get("LIDIA_STORE")
    if env:
        return Path(env)
    from platformdirs import user_data_dir

    return Path(user_data_dir("lidia", appauthor=False)) / "store"


class Settings(BaseSettings):
    """Every setting, with its ``LIDIA_`` environment variable (``store`` ↔ ``LIDIA_STORE``, …)."""

    model_config = SettingsConfigDict(env_prefix="LIDIA_", extra="ignore")

    store: Path = Field(default_factory=default_store_root, description="map store root")
    max_upload_bytes: int = Field(default=512 << 20, gt=0, description="largest accepted upload or input file")
