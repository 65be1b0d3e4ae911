"""JSON text read safely: every malformed document, however deeply nested, is an InvalidInput naming its source."""

from __future__ import annotations

import json

from lidia_core.errors import InvalidInput


def loads(raw: str | bytes, source: str):
    """The document of ``raw`` (UTF-8 bytes or text); InvalidInput for text that is not JSON, not UTF-8, or that
    nests deeper than the parser's recursion limit (which would otherwise raise RecursionError)."""
    try:
        text = bytes(raw).decode("utf-8") if isinstance(raw, (bytes, bytearray, memoryview)) else raw
        return json.loads(text)
    except RecursionError:
        raise InvalidInput(source, "JSON nested too deeply") from None
    except json.JSONDecodeError as exc:  # where it breaks: source:line:column
        raise InvalidInput(f"{source}:{exc.lineno}:{exc.colno}", f"not valid JSON ({exc.msg})") from None
    except UnicodeDecodeError:
        raise InvalidInput(source, "not valid JSON (not UTF-8 text)") from None
    except ValueError as exc:
        raise InvalidInput(source, f"not valid JSON ({exc})") from None
