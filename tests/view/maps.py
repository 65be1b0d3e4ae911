"""Shared by the view's tests: one demo map per session (building it takes about a second)."""

from __future__ import annotations

import functools

from lidia_core.demo import demo_map

demo = functools.cache(demo_map)
