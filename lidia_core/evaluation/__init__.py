"""Reproducing the paper's study: render, build a map, localize, and measure LIDIA against FIF.

Needs the evaluation extra (``pip install 'lidia[eval]'``: OpenCV and matplotlib; SciPy is a core dependency);
the rest of the core does not import this package. :func:`require_extras` says which part is missing.
"""

from __future__ import annotations

import importlib

from lidia_core.errors import LidiaError

#: The import name of each package of the ``eval`` extra, and the distribution that provides it.
EVAL_EXTRA = {"cv2": "opencv-python-headless", "matplotlib": "matplotlib"}


class MissingExtra(LidiaError, ImportError):
    """An optional dependency is not installed; the message names the extra that brings it."""

    code = "missing_extra"


def require_extras(*modules: str, what: str = "the evaluation") -> None:
    """Import ``modules`` (import names of :data:`EVAL_EXTRA`) or raise :class:`MissingExtra` naming the extra."""
    missing = []
    for name in modules:
        try:
            importlib.import_module(name)
        except ImportError:
            missing.append(EVAL_EXTRA.get(name, name))
    if missing:
        raise MissingExtra(f"{what} needs {', '.join(missing)}, which is not installed: install the evaluation "
                           f"extra, pip install 'lidia[eval]'")  # fmt: skip
