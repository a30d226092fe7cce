"""The paper's metrics, tables and figures, on arrays (no store or checkpoint knowledge)."""

from .collision import CollisionCounts, make_obstacles
from .distance import ErrorDistances, error_distances, surface
from .metrics import TAUS, ThresholdCounts, best_f1, conservative, counts_numpy, metrics_from_counts, tau_balance
from .report import comparison_table, summary_row, write_report

__all__ = ["CollisionCounts", "make_obstacles", "ErrorDistances", "error_distances", "surface", "TAUS",
           "ThresholdCounts", "best_f1",
           "conservative", "counts_numpy", "metrics_from_counts", "tau_balance", "comparison_table",
           "summary_row", "write_report"]
