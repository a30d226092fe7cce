"""The paper's metrics, tables and figures, on arrays (no store or checkpoint knowledge).

Its names load on first use (``lazy_loader``, SPEC 1): ``evaluation.paper`` (the paper's
numbers) imports no scipy or matplotlib.
"""

import lazy_loader as lazy

__getattr__, __dir__, __all__ = lazy.attach(__name__, submod_attrs={
    "collision": ["CollisionCounts", "make_obstacles"],
    "distance": ["ErrorDistances", "error_distances", "surface"],
    "metrics": ["TAUS", "ThresholdCounts", "best_f1", "conservative", "counts_numpy", "metrics_from_counts",
                "tau_balance"],
    "report": ["comparison_table", "summary_row", "write_report"],
})
