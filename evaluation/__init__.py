"""The paper's metrics, tables and figures, on arrays (no store or checkpoint knowledge).

Its names load on first use (PEP 562): ``evaluation.paper`` (the paper's numbers) imports no
scipy or matplotlib.
"""

from __future__ import annotations

import importlib

_EXPORTS = {"CollisionCounts": "collision", "make_obstacles": "collision", "ErrorDistances": "distance",
            "error_distances": "distance", "surface": "distance", "TAUS": "metrics", "ThresholdCounts": "metrics",
            "best_f1": "metrics", "conservative": "metrics", "counts_numpy": "metrics",
            "metrics_from_counts": "metrics", "tau_balance": "metrics", "comparison_table": "report",
            "summary_row": "report", "write_report": "report"}

__all__ = list(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted([*globals(), *__all__])

