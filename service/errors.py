"""RFC 9457 problem details: one mapping from error classes to status and type, used by REST and zenoh alike."""

from __future__ import annotations

from dataclasses import dataclass

from lidia_core.errors import (
    BuiltinMap,
    Cancelled,
    DeadlineExceeded,
    InvalidInput,
    LidiaError,
    MapCorrupt,
    MapExists,
    MapNotFound,
    TooLarge,
)

PROBLEM_JSON = "application/problem+json"
TYPE_PREFIX = "urn:lidia:problem:"


class Unauthorized(LidiaError):
    """A write without the bearer token the service requires."""

    code = "unauthorized"


class ServiceUnavailable(LidiaError):
    code = "unavailable"


class BatchOverLimit(LidiaError):
    """A batch with more poses than ``max_poses``, refused before any pose is validated (a 413).

    Not a ValueError on purpose: raised inside a pydantic validator, it leaves validation at once instead of
    becoming one more validation error.
    """

    code = "too_large"


class Busy(ServiceUnavailable):
    """Every slot for heavy operations is taken: try again after ``retry_after`` seconds."""

    code = "busy"

    def __init__(self, message: str, retry_after: int = 1):
        super().__init__(message)
        self.retry_after = int(retry_after)


@dataclass(frozen=True)
class ProblemClass:
    status: int
    code: str
    title: str


#: Most specific first.
PROBLEM_CLASSES: tuple[tuple[type[BaseException], ProblemClass], ...] = (
    (MapNotFound, ProblemClass(404, "map-not-found", "Unknown map")),
    (MapExists, ProblemClass(409, "map-exists", "Map name taken")),
    (BuiltinMap, ProblemClass(409, "map-builtin", "Built-in map")),
    (TooLarge, ProblemClass(413, "too-large", "Request over its size limit")),
    (BatchOverLimit, ProblemClass(413, "too-large", "Request over its size limit")),
    (InvalidInput, ProblemClass(422, "invalid-input", "Invalid input")),
    (Unauthorized, ProblemClass(401, "unauthorized", "Missing or wrong bearer token")),
    (MapCorrupt, ProblemClass(500, "map-corrupt", "Stored map is corrupted")),
    (Busy, ProblemClass(503, "busy", "Too many heavy operations at once")),
    (ServiceUnavailable, ProblemClass(503, "unavailable", "Service not ready")),
    (DeadlineExceeded, ProblemClass(504, "deadline-exceeded", "Operation ran past its deadline")),
    (Cancelled, ProblemClass(503, "cancelled", "Operation cancelled")),
    (LidiaError, ProblemClass(500, "internal", "Internal error")),
)

INTERNAL = ProblemClass(500, "internal", "Internal error")


def problem_class(exc: BaseException) -> ProblemClass:
    for cls, problem in PROBLEM_CLASSES:
        if isinstance(exc, cls):
            return problem
    return INTERNAL


def problem_body(status: int, code: str, title: str, detail: str, instance: str | None = None, **extra) -> dict:
    body = {"type": TYPE_PREFIX + code, "title": title, "status": status, "detail": detail}
    if instance:
        body["instance"] = instance
    body.update(extra)
    return body


def problem_headers(exc: BaseException) -> dict | None:
    """HTTP headers that go with an error's problem: ``WWW-Authenticate`` for 401, ``Retry-After`` when busy."""
    if isinstance(exc, Busy):
        return {"Retry-After": str(exc.retry_after)}
    if isinstance(exc, Unauthorized):
        return {"WWW-Authenticate": "Bearer"}
    return None


def problem_for(exc: BaseException, instance: str | None = None) -> dict:
    """The problem body of an exception; internal errors do not leak their message."""
    problem = problem_class(exc)
    detail = str(exc) if problem is not INTERNAL else "an unexpected error occurred; it has been logged"
    extra = {"field": exc.field} if isinstance(exc, InvalidInput) else {}
    if isinstance(exc, Busy):
        extra["retry_after"] = exc.retry_after
    return problem_body(problem.status, problem.code, problem.title, detail, instance, **extra)
