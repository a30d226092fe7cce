"""The paper's published figures ("Deep Prediction of Swept Volume Geometries: Robots and
Resolutions"), for side-by-side tables. Transcribed from Tables I-III and the text of Sec. V.
"""

from __future__ import annotations

__all__ = ["TABLE_I", "TABLE_II", "TABLE_III", "TEXT", "BASE_SET", "RESOLUTION_SET"]

BASE_SET = ("kuka10", "baxter", "sawyer", "ur3", "ur5", "ur10", "mico", "planar", "pr", "cl")
RESOLUTION_SET = ("kuka10", "kuka15", "kuka20", "kuka25", "kuka30", "kuka80")

# robot: (dof, grid shape, voxel width m, space usage %)
TABLE_I = {
    "kuka10": (7, (10, 10, 10), 0.1, 67.0), "kuka15": (7, (15, 15, 15), 0.1, 59.2),
    "kuka20": (7, (20, 20, 20), 0.1, 50.5), "kuka25": (7, (25, 25, 25), 0.1, 51.9),
    "kuka30": (7, (30, 30, 30), 0.1, 48.5), "kuka80": (7, (80, 80, 80), 0.025, 42.4),
    "baxter": (7, (22, 22, 21), 0.1, 53.1), "sawyer": (8, (26, 26, 26), 0.1, 39.5),
    "ur3": (6, (15, 15, 15), 0.1, 42.3), "ur5": (6, (20, 20, 20), 0.1, 59.9),
    "ur10": (6, (30, 30, 30), 0.1, 46.8), "mico": (6, (15, 15, 15), 0.1, 35.1),
    "planar": (16, (1, 100, 100), 0.1, 42.3), "pr": (8, (88, 88, 2), 0.1, 68.5),
    "cl": (9, (41, 50, 3), 0.1, 93.8),
}

# robot: (training s (V100), prediction ms, generation s per sample (V-REP), dt)
TABLE_II = {
    "kuka10": (500, 1.2, 2.0, 5e-3), "kuka15": (700, 1.7, 2.0, 5e-3),
    "kuka20": (1400, 1.5, 2.0, 5e-3), "kuka25": (1900, 2.5, 2.0, 5e-3),
    "kuka30": (3300, 2.0, 2.0, 5e-3), "kuka80": (725300, 3.9, 2.9, 5e-3),
    "baxter": (1500, 2.2, 1.0, 1e-2), "sawyer": (2100, 1.8, 1.0, 1e-2),
    "ur3": (700, 1.7, 2.0, 5e-3), "ur5": (1500, 1.5, 2.0, 5e-3),
    "ur10": (3900, 2.1, 2.0, 5e-3), "mico": (700, 1.7, 2.0, 5e-3),
    "planar": (1100, 1.6, 2.6, 4e-3), "pr": (3100, 1.7, 2.1, 5e-3),
    "cl": (1300, 2.0, 1.1, 1e-2),
}

# robot: (FP within 1 %, FN within 1 %, FP within 3 %, FN within 3 %, FP max, FN max)
TABLE_III = {
    "kuka10": (98, 99, 100, 100, 3, 3), "kuka15": (93, 97, 100, 100, 5, 3),
    "kuka20": (95, 95, 100, 100, 4, 3), "kuka25": (88, 91, 100, 100, 6, 4),
    "kuka30": (86, 87, 100, 100, 8, 4), "kuka80": (50, 49, 91, 96, 28, 7),
    "baxter": (95, 97, 100, 100, 16, 4), "sawyer": (88, 90, 100, 100, 6, 3),
    "ur3": (96, 98, 100, 100, 3, 3), "ur5": (98, 96, 100, 100, 4, 4),
    "ur10": (94, 93, 100, 100, 7, 3), "mico": (95, 99, 100, 100, 3, 3),
    "planar": (35, 34, 79, 77, 23, 19), "pr": (97, 93, 100, 100, 18, 10),
    "cl": (89, 100, 100, 100, 6, 3),
}

# What the text of Sec. V states (F1 and accuracy in %, at the tau given).
TEXT = {
    "f1": {"pr": (97.3, 0.43), "mico": (56.2, 0.9)},          # highest and lowest F1
    "accuracy": {"ur5": (99.0, 0.48), "cl": (93.1, 0.9)},     # highest and lowest accuracy
    "tau_c": {"mico": 0.41, "pr": 0.43},
    "largest_error_pct": {"pr": 21.1, "mico": 58.2},          # peak of the FP/FN curves (Fig. 6)
    "f1_peak_tau_range": (0.41, 0.48),
}
