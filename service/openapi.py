"""Write the committed OpenAPI document: ``python -m lidia_service.openapi [PATH]`` (default openapi/openapi.json)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

DEFAULT_PATH = Path(__file__).resolve().parents[1] / "openapi" / "openapi.json"


def render() -> str:
    """The OpenAPI document of the app, as committed: sorted keys, two-space indent, trailing newline."""
    from lidia_service.app import create_app
    from lidia_service.settings import Settings

    app = create_app(Settings(store="/nonexistent", zenoh=False, instance="openapi"))
    return json.dumps(app.openapi(), indent=2, sort_keys=True) + "\n"


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    path = Path(argv[0]) if argv else DEFAULT_PATH
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(render(), encoding="utf-8")
    tmp.replace(path)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
