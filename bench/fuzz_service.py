"""Schemathesis against the service with the demo map: every operation, ``map_id`` fixed to ``demo``, and a
count of the answers that were 5xx or off the schema (the goal: none).

It runs tests/service/test_fuzz_demo.py with more cases: the in-process ASGI app (no network), with work limits
scaled down from the defaults (see that file) so that expensive requests get their 413 at once and accepted ones
end long before their deadline; a few thousand cases then run in minutes.

Usage::

    python bench/fuzz_service.py                 # 300 cases per operation
    python bench/fuzz_service.py --cases 1000    # a few thousand cases in all
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=300, help="examples per operation")
    args = parser.parse_args()
    import pytest

    os.environ["LIDIA_FUZZ_CASES"] = str(args.cases)
    return pytest.main([str(HERE.parent.parent / "tests" / "service" / "test_fuzz_demo.py"), "-q", "-p",
                        "no:cacheprovider", "-x", "--no-header"])  # fmt: skip


if __name__ == "__main__":
    with tempfile.TemporaryDirectory(prefix="lidia-fuzz-") as tmp:
        os.environ["LIDIA_FUZZ_STORE"] = tmp
        sys.exit(main())
