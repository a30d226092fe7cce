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


def seconds_text(totals: dict) -> str:
    """``"a 1.23 s, b 0.45 s"``: each name with its seconds, in order."""
    return ", ".join(f"{k} {v:.2f} s" for k, v in totals.items())
