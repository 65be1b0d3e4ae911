"""What ``lidia serve`` does before it says it serves: bind the HTTP socket and open the zenoh session.

Both happen before any "serving" line, so that a port in use, a malformed zenoh config or a router that does not
answer each fail with one line naming the cause and their own exit code (:data:`EXIT_ADDRESS`,
:data:`EXIT_ZENOH`; a zenoh config file that zenoh refuses is invalid input, exit 3), never with a traceback
after the server has announced itself.
"""

from __future__ import annotations

import errno
import json
import re
import socket

EXIT_INVALID_INPUT = 3  # as lidia_cli.main.EXIT_INVALID_INPUT (main imports this module, not the reverse)
EXIT_ADDRESS = 8  # the HTTP address cannot be listened on (in use, not this machine's, no permission)
EXIT_ZENOH = 9  # the zenoh session cannot open (no router or peer answers, an endpoint cannot be listened on)


class StartupError(Exception):
    """A start-up failure: ``str(exc)`` is the one line to print, ``code`` the exit code."""

    def __init__(self, message: str, code: int):
        super().__init__(message)
        self.code = code


def _zenoh_message(exc: BaseException) -> str:
    """zenoh's error text without the Rust source location it appends (`` at /root/.cargo/...rs:447.``)."""
    text = " ".join(str(exc).split())
    return re.sub(r"\s+at \S+\.rs:\d+\.?$", "", text).rstrip(". ")


def bind_http(host: str, port: int) -> socket.socket:
    """A TCP socket bound to ``(host, port)``, ready for uvicorn (``Server.run(sockets=[...])``).

    Raises :class:`StartupError` with :data:`EXIT_ADDRESS` when the address cannot be listened on.
    """
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise StartupError(f"cannot listen on {host}:{port}: {host!r} is not a known address ({exc.strerror})",
                           EXIT_ADDRESS) from None  # fmt: skip
    family, kind, proto, _, address = infos[0]
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn does: restarts reuse TIME_WAIT ports
        sock.bind(address)
    except OSError as exc:
        sock.close()
        reason = {
            errno.EADDRINUSE: "the port is in use (another server listens there: stop it or pick --port)",
            errno.EADDRNOTAVAIL: "the address is not one of this machine's (see --host)",
            errno.EACCES: "permission denied (ports below 1024 need privileges)",
        }.get(exc.errno, exc.strerror or str(exc))
        raise StartupError(f"cannot listen on {host}:{port}: {reason}", EXIT_ADDRESS) from None
    sock.set_inheritable(True)
    return sock


def http_address(sock: socket.socket) -> str:
    """``http://host:port`` of a bound socket (the real port when 0 was asked for)."""
    host, port = sock.getsockname()[:2]
    return f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"


def open_zenoh(settings):
    """The service's zenoh session, opened now; returns ``(session, locators)``.

    ``locators`` are the endpoints the session actually listens on (a peer's default is a random port), read from
    the session's own admin space, which is turned on read-only for this. Raises :class:`StartupError`: exit 3 for
    a config file zenoh refuses, :data:`EXIT_ZENOH` when the session cannot open.
    """
    import zenoh

    from lidia_service.zenoh_api import zenoh_config

    try:
        config = zenoh_config(settings)
    except zenoh.ZError as exc:
        where = f"--zenoh-config {settings.zenoh_config}" if settings.zenoh_config else "zenoh settings"
        raise StartupError(f"{where}: {_zenoh_message(exc)}", EXIT_INVALID_INPUT) from None
    try:
        if json.loads(config.get_json("adminspace/enabled")) is False:
            config.insert_json5("adminspace", json.dumps({"enabled": True, "permissions": {"read": True, "write": False}}))
    except (zenoh.ZError, ValueError):  # no admin space to read: the locators are simply not reported
        pass
    mode = json.loads(config.get_json("mode") or "null") or "peer"
    try:
        session = zenoh.open(config)
    except zenoh.ZError as exc:
        connect = settings.zenoh_connect or []
        target = f", connecting to {', '.join(connect)}" if connect else ""
        raise StartupError(f"zenoh could not start ({mode}{target}): {_zenoh_message(exc)}", EXIT_ZENOH) from None
    return session, session_locators(session, mode)


def session_locators(session, mode: str) -> list[str]:
    """The locators a zenoh session listens on, from its admin space (``@/<zid>/<mode>``); [] if unreadable."""
    try:
        for reply in session.get(f"@/{session.info.zid()}/{mode}", timeout=2.0):
            if reply.ok:
                return list(json.loads(reply.ok.payload.to_bytes()).get("locators") or [])
    except Exception:  # noqa: BLE001 (reporting is best effort; serving does not depend on it)
        pass
    return []
