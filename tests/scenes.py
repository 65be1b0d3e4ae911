"""Helpers for building the tests' scenes (importable from any test module)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lidia_core import LandmarkMap

#: The shared test data of the project (absent in a clone elsewhere: tests that need it skip).
SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
EXAMPLES = Path(__file__).resolve().parents[1] / "examples"  # written by examples/make_examples.py


def grid_on_face(axis: int, value: float, n: int = 5, half: float = 0.8) -> np.ndarray:
    """An n × n grid of points on the plane ``x[axis] = value``, within ±half of the other two axes; (n², 3)."""
    g = np.linspace(-half, half, n)
    a, b = (arr.ravel() for arr in np.meshgrid(g, g))
    cols = [a, b]
    cols.insert(axis, np.full_like(a, value))
    return np.stack(cols, axis=1)


def lm(points) -> LandmarkMap:
    """A LandmarkMap of the given (L, 3) points with default ids and σ."""
    return LandmarkMap(points=np.asarray(points, dtype=np.float64))
