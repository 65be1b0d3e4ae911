"""The FastAPI application: ``create_app(settings)`` with a lifespan that owns the engine and the zenoh side."""

from __future__ import annotations

import json
import logging
import re
import threading
from contextlib import asynccontextmanager

import anyio
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from lidia_core import __version__
from lidia_core.errors import LidiaError, TooLarge
from lidia_core.geometry import quat_wxyz_to_matrix
from lidia_core.warmup import compile_kernels
from lidia_service.auth import token_matches
from lidia_service.engine import Engine, check_pose_count
from lidia_service.errors import PROBLEM_JSON, problem_body, problem_class, problem_for, problem_headers
from lidia_service.rest import POSE_CONVENTIONS, router
from lidia_service.schemas import POSE_LIMIT, PoseKeyCounter, field_path, invalid_json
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


#: POST routes whose body is a JSON document.
JSON_ROUTE = re.compile(r"/v1/maps/[^/]+/(quality|best-view|plan)/?")
#: DELETE of one map.
MAP_ROUTE = re.compile(r"/v1/maps/[^/]+/?")


class BodyLimit:
    """Outermost ASGI middleware: what can be refused before a body is read, is refused here.

    - writes (``POST /v1/maps``, ``DELETE /v1/maps/{id}``) without the bearer token, when one is set: 401;
    - a JSON route's body of another media type: 415;
    - bodies over their limit, declared or streamed: 413. Uploads may carry ``max_upload_bytes``, every other
      body ``max_body_bytes``.

    - a quality body whose raw bytes already hold more than ``max_poses`` pose keys: 413, while it streams in.

    It also sets the pose limit the request models check before validating any pose (a batch over
    ``max_poses`` is a 413 before pydantic builds a single pose).
    """

    def __init__(self, app, settings: Settings):
        self.app = app
        self.settings = settings

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        method, path = scope["method"], scope["path"]
        headers = dict(scope.get("headers") or [])
        upload = method == "POST" and path.rstrip("/") == "/v1/maps"
        write = upload or (method == "DELETE" and MAP_ROUTE.fullmatch(path) is not None)
        token = self.settings.api_token
        if write and token is not None and not token_matches(token, headers.get(b"authorization")):
            body = problem_body(401, "unauthorized", "Missing or wrong bearer token",
                                "this operation needs a valid bearer token", path)  # fmt: skip
            return await _problem_response(body, {"WWW-Authenticate": "Bearer"})(scope, receive, send)
        if method == "POST" and JSON_ROUTE.fullmatch(path):
            media = headers.get(b"content-type")
            kind = media.split(b";")[0].strip().lower() if media is not None else b"(no Content-Type)"
            if kind != b"application/json" and not kind.endswith(b"+json"):
                body = problem_body(415, "unsupported-media-type", "Unsupported media type",
                                    f"this route takes application/json, not {kind.decode('latin-1')}", path)  # fmt: skip
                return await _problem_response(body)(scope, receive, send)
        limit = self.settings.max_upload_bytes if upload else self.settings.max_body_bytes
        declared = headers.get(b"content-length")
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
        exceeded: str | None = None
        replaced = False
        poses = PoseKeyCounter() if method == "POST" and path.rstrip("/").endswith("/quality") else None

        async def counting_receive():
            nonlocal received, exceeded
            message = await receive()
            if message["type"] == "http.request":
                chunk = message.get("body", b"")
                received += len(chunk)
                if received > limit:
                    exceeded = f"the body is over the limit of {limit} bytes"
                    raise TooLarge(exceeded)
                if poses is not None:
                    try:
                        check_pose_count(poses.feed(chunk), self.settings.max_poses, at_least=True)
                    except TooLarge as exc:
                        exceeded = str(exc)
                        raise
            return message

        async def guarded_send(message):
            # The framework answers a failed body read with its own 400: answer the 413 problem instead.
            nonlocal replaced
            if replaced:
                return
            if exceeded and message["type"] == "http.response.start":
                replaced = True
                body = problem_body(413, "too-large", "Request over its size limit", exceeded, scope["path"])
                return await _problem_response(body)(scope, receive, send)
            await send(message)

        pose_limit = POSE_LIMIT.set(self.settings.max_poses)
        try:
            return await self.app(scope, counting_receive, guarded_send)
        finally:
            POSE_LIMIT.reset(pose_limit)


#: A quality request whose declared body is smaller than this holds a few dozen poses at most: its work is one
#: chunk between two of the engine's checks, so watching for its client would cost more (a task group, about a
#: third of a millisecond) than it could save. Best-view and plan requests are always watched.
WATCH_MIN_BYTES = 16 << 10


def _short_quality(scope) -> bool:
    """Whether a POST is a quality request with a declared body under ``WATCH_MIN_BYTES``."""
    if not scope["path"].rstrip("/").endswith("/quality"):
        return False
    for name, value in scope.get("headers") or ():
        if name == b"content-length":
            return value.isdigit() and int(value) < WATCH_MIN_BYTES
    return False


class ClientWatch:
    """ASGI middleware: once a POST's body is read, watch for the client going away.

    The route finds a ``threading.Event`` in ``request.state.client_gone``, set when the connection closes, and
    hands ``is_set`` to the engine, so a long operation stops between its chunks when nobody waits for it.
    """

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] != "POST" or _short_quality(scope):
            return await self.app(scope, receive, send)
        gone = threading.Event()
        gone_async = anyio.Event()
        body_done = anyio.Event()
        scope.setdefault("state", {})["client_gone"] = gone

        def mark_gone():
            gone.set()
            gone_async.set()

        async def app_receive():
            if body_done.is_set():  # the watcher owns receive() now
                await gone_async.wait()
                return {"type": "http.disconnect"}
            message = await receive()
            if message["type"] == "http.disconnect":
                mark_gone()
            elif message["type"] == "http.request" and not message.get("more_body", False):
                body_done.set()
            return message

        async def watch():
            await body_done.wait()
            while (await receive())["type"] != "http.disconnect":
                pass
            mark_gone()

        error = None
        async with anyio.create_task_group() as tasks:
            tasks.start_soon(watch)
            try:
                await self.app(scope, app_receive, send)
            except Exception as exc:  # re-raised as itself, not inside an exception group
                error = exc
            finally:
                tasks.cancel_scope.cancel()
        if error is not None:
            raise error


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
    app.add_middleware(ClientWatch)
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
        return _problem_response(problem_for(exc, request.url.path), problem_headers(exc))

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError):
        errors = exc.errors()
        first = errors[0] if errors else {}
        loc = field_path(first.get("loc", ())) or "body"
        detail = f"{loc}: {first.get('msg', 'invalid request')}"
        if first.get("type") == "json_invalid":  # FastAPI puts the character offset where the field would be
            offset = first.get("loc", ())[-1] if first.get("loc") else 0
            line, column = json_position(await request.body(), int(offset) if str(offset).isdigit() else 0)
            loc, detail = invalid_json(line, column, (first.get("ctx") or {}).get("error", "JSON decode error"))
            detail = f"{loc}: {detail}"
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
