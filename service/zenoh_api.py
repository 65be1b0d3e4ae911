"""The zenoh side: queryables over the same engine as REST, and a liveliness token.

Key expressions
---------------
- ``lidia/v1/maps``: the map list (JSON);
- ``lidia/v1/maps/{map_id}``: one map's manifest (JSON), as ``GET /v1/maps/{map_id}``;
- ``lidia/v1/maps/{map_id}/quality``: the body of ``POST /v1/maps/{map_id}/quality`` as JSON, or a binary
  ``lidia.PoseBatch`` (see :mod:`lidia_service.binary`), answered in the same form;
- ``lidia/v1/maps/{map_id}/best-view``: the body of ``POST /v1/maps/{map_id}/best-view``;
- ``lidia/v1/maps/{map_id}/plan``: the body of ``POST /v1/maps/{map_id}/plan``;
- ``lidia/v1/alive/{instance}``: a liveliness token, so robots can discover the service.

Replicas: the queryables are declared complete, so with several services on one zenoh network a query with the
default target (``QueryTarget.BEST_MATCHING``) is answered by one of them, once; ``ALL`` or ``ALL_COMPLETE``
would ask every replica.

Errors are ``reply_err`` with the same RFC 9457 problem body as REST (``application/problem+json``). Every query
is finished, with a reply or an error, so no querier waits out its timeout. Callbacks only hand the query to a
pool of worker threads: no CPU work runs on zenoh's own threads.
"""

from __future__ import annotations

import json
import logging
from concurrent.futures import ThreadPoolExecutor

from pydantic import ValidationError

from lidia_core import InvalidInput
from lidia_core.errors import TooLarge
from lidia_service import handlers
from lidia_service.binary import (
    POSE_BATCH_ENCODING,
    QUALITY_BATCH_ENCODING,
    decode_pose_batch,
    encode_quality_batch,
)
from lidia_service.engine import Engine
from lidia_service.errors import PROBLEM_JSON, problem_body, problem_class, problem_for
from lidia_service.schemas import (
    POSE_LIMIT,
    BestViewRequest,
    Options,
    PlanRequest,
    PoseKeyCounter,
    QualityRequest,
    T_cw_from_layout,
    validation_message,
)
from lidia_service.settings import Settings

log = logging.getLogger("lidia.zenoh")

JSON = "application/json"
PREFIX = "lidia/v1"


#: Where the session listens when neither a config file nor ``zenoh_listen`` says: loopback only, like REST.
LOOPBACK_LISTEN = {"peer": ["tcp/127.0.0.1:0"], "router": ["tcp/127.0.0.1:7447"], "client": []}


def zenoh_config(settings: Settings):
    """A zenoh Config from the settings: a config file if given, then mode and endpoints on top.

    Without a config file the session is private to this machine unless told otherwise: it listens on loopback
    only (``zenoh_listen`` widens it), multicast scouting is off unless listen endpoints are given, and zenoh
    itself drops messages over twice ``max_body_bytes`` (their querier sees its timeout); payloads between the
    limit and that get their 413 reply from the queryable.
    """
    import zenoh

    config = zenoh.Config.from_file(str(settings.zenoh_config)) if settings.zenoh_config else zenoh.Config()
    if settings.zenoh_config is None or settings.zenoh_mode != "peer":
        config.insert_json5("mode", json.dumps(settings.zenoh_mode))
    if settings.zenoh_config is None:
        config.insert_json5("transport/link/rx/max_message_size", json.dumps(2 * settings.max_body_bytes + (1 << 20)))
        if not settings.zenoh_listen:
            config.insert_json5("listen/endpoints", json.dumps(LOOPBACK_LISTEN[settings.zenoh_mode]))
            config.insert_json5("scouting/multicast/enabled", "false")
    if settings.zenoh_listen:
        config.insert_json5("listen/endpoints", json.dumps(settings.zenoh_listen))
    if settings.zenoh_connect:
        config.insert_json5("connect/endpoints", json.dumps(settings.zenoh_connect))
    return config


class ZenohService:
    """Owns a zenoh session with the queryables and the liveliness token of one engine."""

    def __init__(self, engine: Engine, settings: Settings, session=None):
        self.engine = engine
        self.settings = settings
        self.session = session
        self._own_session = session is None
        self._declared = []
        self._pool = ThreadPoolExecutor(max_workers=settings.zenoh_workers, thread_name_prefix="lidia-zenoh")
        self._closed = False

    def start(self) -> None:
        import zenoh

        if self.session is None:
            self.session = zenoh.open(zenoh_config(self.settings))
        s = self.session
        # complete=True: each replica answers the whole key space, so a query with the default target
        # (BEST_MATCHING) goes to one replica, not to all of them.
        self._declared = [
            s.declare_queryable(f"{PREFIX}/maps", self._dispatch(self._list, "list_maps"), complete=True),
            s.declare_queryable(f"{PREFIX}/maps/*", self._dispatch(self._manifest, "get_map"), complete=True),
            s.declare_queryable(f"{PREFIX}/maps/*/quality", self._dispatch(self._quality, "quality"), complete=True),
            s.declare_queryable(f"{PREFIX}/maps/*/best-view", self._dispatch(self._best_view, "best_view"),
                                complete=True),  # fmt: skip
            s.declare_queryable(f"{PREFIX}/maps/*/plan", self._dispatch(self._plan, "plan"), complete=True),
            s.liveliness().declare_token(f"{PREFIX}/alive/{self.settings.instance}"),
        ]

    def is_up(self) -> bool:
        return self.session is not None and not self._closed and not self.session.is_closed()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for d in self._declared:
            try:
                d.undeclare()
            except Exception:  # already gone with the session
                pass
        self._pool.shutdown(wait=True, cancel_futures=False)
        if self._own_session and self.session is not None:
            self.session.close()

    # ------------------------------------------------------------------------------------------------------------
    def _dispatch(self, work, operation: str):
        """A zenoh callback that only hands the query to the pool; ``operation`` names it in the metrics."""

        def callback(query):
            try:
                self._pool.submit(self._answer, work, operation, query)
            except RuntimeError:  # shutting down: still finish the query
                self._reply_problem(query, problem_body(503, "unavailable", "Service not ready", "shutting down"))

        return callback

    def _answer(self, work, operation: str, query) -> None:
        with query:
            pose_limit = POSE_LIMIT.set(self.engine.settings.max_poses)
            try:
                with self.engine.timed(operation, "zenoh"):
                    self._check_size(query)
                    payload, encoding = work(query)
                query.reply(query.key_expr, payload, encoding=encoding)
            except ValidationError as exc:
                loc, msg = validation_message(exc)
                self._reply_problem(query, problem_body(422, "invalid-input", "Invalid input", f"{loc}: {msg}",
                                                        str(query.key_expr), field=loc))  # fmt: skip
            except Exception as exc:
                if problem_class(exc).status >= 500:
                    log.exception("zenoh query on %s failed", query.key_expr)
                self._reply_problem(query, problem_for(exc, str(query.key_expr)))
            finally:
                POSE_LIMIT.reset(pose_limit)

    def _check_size(self, query) -> None:
        """Refuse a payload over ``max_body_bytes`` (TooLarge) before a byte of it is copied or parsed."""
        limit = self.engine.settings.max_body_bytes
        size = len(query.payload) if query.payload is not None else 0
        if size > limit:
            raise TooLarge(f"the payload of {size} bytes is over the limit of {limit}")

    @staticmethod
    def _reply_problem(query, body: dict) -> None:
        query.reply_err(json.dumps(body).encode(), encoding=PROBLEM_JSON)

    @staticmethod
    def _map_id(query) -> str:
        return str(query.key_expr).split("/")[3]

    @staticmethod
    def _json(query, model):
        """The query's JSON body validated in one step (an empty payload is ``{}``)."""
        raw = query.payload.to_bytes() if query.payload is not None else b""
        return model.model_validate_json(raw or b"{}")

    # ------------------------------------------------------------------------------------------------------------
    def _list(self, query):
        return json.dumps(self.engine.list_maps()).encode(), JSON

    def _manifest(self, query):
        from lidia_core.store import check_name

        map_id = check_name(self._map_id(query))
        return json.dumps(self.engine.manifest(map_id)).encode(), JSON

    def _quality(self, query):
        map_id = self._map_id(query)
        encoding = str(query.encoding) if query.encoding is not None else ""
        if encoding.startswith("application/octet-stream") and "lidia.PoseBatch" in encoding:
            if encoding != POSE_BATCH_ENCODING:
                raise InvalidInput("encoding", f"unsupported binary format {encoding!r}; use {POSE_BATCH_ENCODING!r}")
            header, values = decode_pose_batch(query.payload.to_bytes(), self.engine.check_pose_count)
            options = Options(metric=header.metric, perturbation=header.perturbation, lighting=header.lighting,
                              visibility=header.visibility)  # fmt: skip
            T_cw = T_cw_from_layout(header.layout, values, header.camera_frame)
            stored, result = self.engine.score_poses(map_id, T_cw, header.lights, options)
            return encode_quality_batch(
                stored.name, stored.checksum, result, options, header.camera_frame, handlers.light_warnings(header.lights)
            ), QUALITY_BATCH_ENCODING
        raw = query.payload.to_bytes() if query.payload is not None else b""
        self.engine.check_pose_count(PoseKeyCounter().feed(raw), at_least=True)  # before the JSON is parsed
        request = self._json(query, QualityRequest)
        return self.engine.score(map_id, request).model_dump_json().encode(), JSON

    def _best_view(self, query):
        request = self._json(query, BestViewRequest)
        return self.engine.best_view(self._map_id(query), request).model_dump_json().encode(), JSON

    def _plan(self, query):
        request = self._json(query, PlanRequest)
        return self.engine.plan(self._map_id(query), request).model_dump_json().encode(), JSON
