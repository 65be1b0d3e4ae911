"""Bounded work: a deadline and a cancellation check that long operations call between chunks.

The core never reads clocks or sockets on its own initiative: a caller that wants an operation to stop passes a
``stop`` callable (``Callable[[], None]``) that raises :class:`~lidia_core.errors.Cancelled` when the work must
end. :class:`Budget` is the usual one: a deadline in seconds and an optional ``gone()`` test (a client that went
away). Operations call it between chunks, so they stop within one chunk's time.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from lidia_core.errors import Cancelled, DeadlineExceeded

Stop = Callable[[], None]


def never() -> None:
    """A ``stop`` that never stops."""


class Budget:
    """A ``stop`` callable: raises DeadlineExceeded after ``seconds`` (None: never), Cancelled once ``gone()``.

    ``gone`` may be costly (a round trip to an event loop): it is asked at most every ``poll_s`` seconds.
    """

    def __init__(self, seconds: float | None = None, gone: Callable[[], bool] | None = None, poll_s: float = 0.2):
        self.seconds = seconds
        self.deadline = None if seconds is None else time.monotonic() + float(seconds)
        self.gone = gone
        self.poll_s = float(poll_s)
        self._next_poll = 0.0

    def __call__(self) -> None:
        now = time.monotonic()
        if self.deadline is not None and now > self.deadline:
            raise DeadlineExceeded(f"the operation ran past its deadline of {self.seconds:g} s and was stopped")
        if self.gone is not None and now >= self._next_poll:
            self._next_poll = now + self.poll_s
            if self.gone():
                raise Cancelled("the client went away; the operation was stopped")
