"""Progress for logs: when stderr is not a terminal (CI, a log file), one line per stage instead of bars."""

from __future__ import annotations

import sys
import time


class StageLines:
    """A ``progress(stage, i, n)`` callback that prints one line when a stage starts and one when it ends.

    ``lidia: eval: fidelity 0/40 ...`` then ``lidia: eval: fidelity 40/40 in 12.3 s``; ``finish()`` prints the
    total time. Lines go to ``stream`` (stderr) and are flushed, so a log shows them as they happen.
    """

    def __init__(self, command: str, stream=None):
        self.command = command
        self.stream = stream if stream is not None else sys.stderr
        self.started = time.perf_counter()
        self.stage: str | None = None
        self.stage_started = 0.0

    def _line(self, text: str) -> None:
        print(f"lidia: {self.command}: {text}", file=self.stream, flush=True)

    def __call__(self, stage: str, i: int, n: int) -> None:
        counts = n > 1  # a one-step stage shows no "0/1"
        if stage != self.stage:
            self.stage, self.stage_started = stage, time.perf_counter()
            self._line(f"{stage} {i}/{n} ..." if counts else f"{stage} ...")
        if i >= n:
            seconds = time.perf_counter() - self.stage_started
            self._line(f"{stage} {n}/{n} in {seconds:.1f} s" if counts else f"{stage} done in {seconds:.1f} s")
            self.stage = None

    def finish(self) -> None:
        self._line(f"done in {time.perf_counter() - self.started:.1f} s")
