"""Seconds added up by name: where a build's time went (``factory -v build``)."""

from __future__ import annotations

import contextlib
import time


@contextlib.contextmanager
def adding_seconds(totals: dict, key: str):
    """Adds the seconds its block takes (raised or not) to ``totals[key]`` (from 0 if absent)."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        totals[key] = totals.get(key, 0.0) + time.perf_counter() - t0
