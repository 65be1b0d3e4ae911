"""The FastAPI application: ``create_app(settings)`` with a lifespan that owns the engine and the zenoh side."""

from __future__ import annotations

import json
import logging
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from lidia_core import __version__
from lidia_core.errors import LidiaError, TooLarge
from lidia_core.geometry import quat_wxyz_to_matrix
from lidia_core.quality import compile_kernels
from lidia_service.engine import Engine
from lidia_service.errors import PROBLEM_JSON, problem_body, problem_class, problem_for
from lidia_service.rest import POSE_CONVENTIONS, router
from lidia_service.schemas import field_path
from lidia_service.settings import Settings

log = logging.getLogger("lidia.service")


def json_position(text: bytes, offset: int) -> tuple[int, int]:
    """Line and column (both from 1) of a character offset into a JSON body, as Python's json module counts them."""
    try:
        decoded = text.decode("utf-8")
    except UnicodeDecodeError:
        return 1, 1
    offset = max(0, min(offset, len(decoded)))
    line = decoded.count("\n", 0, offset) + 1
    return line, offset - (decoded.rfind("\n", 0, offset) + 1) + 1


def _problem_response(body: dict, headers: dict | None = None) -> JSONResponse:
    return JSONResponse(body, status_code=body["status"], media_type=PROBLEM_JSON, headers=headers)


class BodyLimit:
    """Outermost ASGI middleware: refuse bodies over their limit with a problem+json 413, declared or streamed.

    Uploads (``POST /v1/maps``) may carry ``max_upload_bytes``; every other body ``max_body_bytes``.
    """

    def __init__(self, app, settings: Settings):
        self.app = app
        self.settings = settings

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        upload = scope["method"] == "POST" and scope["path"].rstrip("/") == "/v1/maps"
        limit = self.settings.max_upload_bytes if upload else self.settings.max_body_bytes
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None:
            try:
                too_big = int(declared) > limit
            except ValueError:
                too_big = False
            if too_big:
                body = problem_body(413, "too-large", "Request over its size limit",
                                    f"the body of {int(declared)} bytes is over the limit of {limit}", scope["path"])  # fmt: skip
                return await _problem_response(body)(scope, receive, send)
        received = 0
        exceeded = False
        replaced = False

        async def counting_receive():
            nonlocal received, exceeded
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    exceeded = True
                    raise TooLarge(f"the body is over the limit of {limit} bytes")
            return message

        async def guarded_send(message):
            # The framework answers a failed body read with its own 400: answer the 413 problem instead.
            nonlocal replaced
            if replaced:
                return
            if exceeded and message["type"] == "http.response.start":
                replaced = True
                body = problem_body(413, "too-large", "Request over its size limit",
                                    f"the body is over the limit of {limit} bytes", scope["path"])  # fmt: skip
                return await _problem_response(body)(scope, receive, send)
            await send(message)

        return await self.app(scope, counting_receive, guarded_send)


def create_app(settings: Settings | None = None, engine: Engine | None = None, zenoh_session=None) -> FastAPI:
    """The service. ``settings`` default to ``LIDIA_*`` environment variables; tests pass their own.

    ``zenoh_session``: an open zenoh session to serve on (``lidia serve`` opens it before it starts, so that a
    failure is reported first); the caller closes it. Without one the lifespan opens its own from the settings.
    """
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        eng = engine or Engine(settings)
        app.state.engine = eng
        compile_kernels()  # the scoring kernels, compiled or loaded from disk now rather than on the first request
        quat_wxyz_to_matrix([1.0, 0.0, 0.0, 0.0])  # SciPy's Rotation too (a third of a second to import)
        zenoh_side = None
        if settings.zenoh:
            from lidia_service.zenoh_api import ZenohService

            zenoh_side = ZenohService(eng, settings, session=zenoh_session)
            zenoh_side.start()
            eng.zenoh_up = zenoh_side.is_up
        app.state.zenoh = zenoh_side
        try:
            yield
        finally:
            if zenoh_side is not None:
                zenoh_side.close()

    app = FastAPI(
        title="LIDIA",
        version=__version__,
        summary="Illumination-aware prediction of visual-localization quality for candidate camera poses.",
        description=POSE_CONVENTIONS + " Errors are RFC 9457 application/problem+json bodies with a stable type.",
        lifespan=lifespan,
    )
    app.include_router(router)
    app.add_middleware(BodyLimit, settings=settings)
    if settings.cors_origins:
        from fastapi.middleware.cors import CORSMiddleware

        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["GET", "POST", "DELETE"],
                           allow_headers=["Authorization", "Content-Type"])  # fmt: skip

    @app.exception_handler(LidiaError)
    async def lidia_error(request: Request, exc: LidiaError):
        problem = problem_class(exc)
        if problem.status >= 500:
            log.exception("internal error on %s", request.url.path, exc_info=exc)
        headers = {"WWW-Authenticate": "Bearer"} if problem.status == 401 else None
        return _problem_response(problem_for(exc, request.url.path), headers)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError):
        errors = exc.errors()
        first = errors[0] if errors else {}
        loc = field_path(first.get("loc", ())) or "body"
        detail = f"{loc}: {first.get('msg', 'invalid request')}"
        if first.get("type") == "json_invalid":  # FastAPI puts the character offset where the field would be
            offset = first.get("loc", ())[-1] if first.get("loc") else 0
            line, column = json_position(await request.body(), int(offset) if str(offset).isdigit() else 0)
            reason = (first.get("ctx") or {}).get("error", "JSON decode error")
            loc, detail = "body", f"body: not valid JSON at line {line}, column {column} ({reason})"
        issues = [{"loc": [str(p) for p in e.get("loc", ())], "msg": str(e.get("msg", ""))} for e in errors[:20]
                  if e.get("type") != "json_invalid"]  # fmt: skip
        body = problem_body(422, "invalid-input", "Invalid input", detail, request.url.path, field=loc, errors=issues)
        return _problem_response(json.loads(json.dumps(body, default=str)))

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException):
        if exc.status_code == 400:  # a body that cannot be parsed at all (not UTF-8, not JSON): invalid input
            body = problem_body(422, "invalid-input", "Invalid input", f"body: {exc.detail}", request.url.path,
                                field="body")  # fmt: skip
            return _problem_response(body)
        code = {404: "not-found", 405: "method-not-allowed"}.get(exc.status_code, f"http-{exc.status_code}")
        body = problem_body(exc.status_code, code, str(exc.detail), str(exc.detail), request.url.path)
        headers = dict(getattr(exc, "headers", None) or {})
        if exc.status_code == 405:
            # Starlette lists only the first matching route's methods; a path may have several routes.
            methods = {m for r in router.routes if r.path_regex.match(request.url.path) for m in r.methods}
            headers["Allow"] = ", ".join(sorted(methods - {"HEAD"}))
        return _problem_response(body, headers or None)

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception):
        log.exception("unexpected error on %s", request.url.path, exc_info=exc)
        return _problem_response(problem_for(exc, request.url.path))

    return app
