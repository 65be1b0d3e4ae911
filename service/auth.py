"""The bearer token of writes: one comparison, on bytes, for the early middleware check and the route's."""

from __future__ import annotations

import hmac


def token_matches(expected: str, authorization: str | bytes | None) -> bool:
    """Whether an ``Authorization`` header value carries ``Bearer <expected>``.

    Headers arrive as bytes (latin-1 when decoded by the framework); the token is printable ASCII (the settings
    refuse anything else), so both sides are compared as the same bytes, in constant time.
    """
    if authorization is None:
        return False
    raw = authorization.encode("latin-1", "replace") if isinstance(authorization, str) else bytes(authorization)
    scheme, _, given = raw.partition(b" ")
    return scheme.lower() == b"bearer" and hmac.compare_digest(given.strip(), expected.encode("ascii"))
