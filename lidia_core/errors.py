"""Errors of the LIDIA core.

Every failure caused by what a caller passed in is an :class:`InvalidInput` whose message names the
offending field; the service and the CLI translate these classes once (HTTP status, exit code).
"""

from __future__ import annotations


class LidiaError(Exception):
    """Base class of every error the core raises on purpose."""

    code = "lidia_error"


class InvalidInput(LidiaError, ValueError):
    """An argument is malformed: wrong shape, non-finite, out of range. The message names the field."""

    code = "invalid_input"

    def __init__(self, field: str, message: str):
        self.field = field
        super().__init__(f"{field}: {message}")


class MapNotFound(LidiaError, KeyError):
    """No map of that name exists in the store."""

    code = "map_not_found"

    def __str__(self) -> str:  # KeyError quotes its argument; we want the plain message
        return str(self.args[0]) if self.args else "map not found"


class MapExists(LidiaError):
    """A map of that name already exists and replacing it was not asked for."""

    code = "map_exists"


class MapCorrupt(LidiaError):
    """A stored map cannot be read back: a missing or truncated file, a checksum that does not match."""

    code = "map_corrupt"


class TooLarge(LidiaError, ValueError):
    """An input is over its size limit (bytes of a file, poses in a batch)."""

    code = "too_large"


class BuiltinMap(LidiaError):
    """The map is built in (``demo``): it cannot be removed or replaced."""

    code = "map_builtin"


class Cancelled(LidiaError):
    """An operation was stopped before its end because its caller asked for it (a client that went away)."""

    code = "cancelled"


class DeadlineExceeded(Cancelled):
    """An operation ran past its deadline and was stopped between two chunks of its work."""

    code = "deadline_exceeded"
