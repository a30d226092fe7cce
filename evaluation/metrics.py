"""The paper's metrics against the threshold tau, on arrays (Figs 4-8).

    acc = ThresholdCounts()                       # taus 0, 0.01, ..., 1
    for pred, truth in batches:                   # (B, V) in [0, 1], (B, V) bool
        acc.update(pred, truth)                   # numpy arrays or torch tensors (any device)
    m = acc.metrics()                             # dict of (n_tau,) arrays
    tau_balance(m), best_f1(m), conservative(m, fn_max=0.001)

A voxel is predicted on when ``pred > tau``. Counts are totals over all voxels of all
samples (micro averages), so F1 is that of the whole evaluation set. For torch inputs the
counts come from one ``bucketize`` and two histograms per batch on the input's device, which
gives exactly the counts of comparing with every tau (``counts_numpy`` is the plain
reference the tests hold it to).
"""

from __future__ import annotations

import numpy as np

__all__ = ["TAUS", "ThresholdCounts", "counts_numpy", "metrics_from_counts", "tau_balance",
           "best_f1", "conservative"]

TAUS = np.round(np.linspace(0.0, 1.0, 101), 10)


def counts_numpy(pred: np.ndarray, truth: np.ndarray, taus=TAUS) -> dict:
    """Reference: TP, FP, FN, TN for every tau by direct comparison. ``(n_tau,)`` int64 each."""
    pred = np.asarray(pred, np.float32).reshape(-1)
    truth = np.asarray(truth, bool).reshape(-1)
    out = {k: np.zeros(len(taus), np.int64) for k in ("tp", "fp", "fn", "tn")}
    for i, t in enumerate(np.asarray(taus, np.float32)):
        on = pred > t
        out["tp"][i] = np.sum(on & truth)
        out["fp"][i] = np.sum(on & ~truth)
        out["fn"][i] = np.sum(~on & truth)
        out["tn"][i] = np.sum(~on & ~truth)
    return out


class ThresholdCounts:
    """Accumulates TP/FP/FN/TN for every tau over batches, plus per-sample true volumes."""

    def __init__(self, taus=TAUS):
        self.taus = np.asarray(taus, np.float64)
        if np.any(np.diff(self.taus) <= 0):
            raise ValueError("Expected strictly increasing taus")
        n = len(self.taus)
        self.on_true = np.zeros(n, np.int64)   # predicted on (pred > tau) among truth-on
        self.on_false = np.zeros(n, np.int64)  # predicted on among truth-off
        self.positives = 0
        self.negatives = 0
        self.samples = 0

    def update(self, pred, truth) -> None:
        """``pred (B, V)`` floats, ``truth (B, V)`` bool/0-1, numpy or torch (same device)."""
        try:
            import torch
        except ImportError:  # pragma: no cover - torch is a project dependency
            torch = None
        if torch is not None and isinstance(pred, torch.Tensor):
            self._update_torch(pred, torch.as_tensor(truth, device=pred.device), torch)
        else:
            c = counts_numpy(pred, truth, self.taus)
            self.on_true += c["tp"]
            self.on_false += c["fp"]
            t = np.asarray(truth, bool)
            self.positives += int(t.sum())
            self.negatives += int(t.size - t.sum())
        self.samples += int(np.shape(pred)[0]) if np.ndim(pred) > 1 else 1

    def _update_torch(self, pred, truth, torch) -> None:
        if pred.shape != truth.shape:
            raise ValueError(f"Expected pred and truth of one shape. Got {tuple(pred.shape)} "
                             f"and {tuple(truth.shape)}")
        taus = torch.as_tensor(self.taus, dtype=torch.float32, device=pred.device)
        p = pred.reshape(-1).float().contiguous()
        t = truth.reshape(-1).bool()
        # bucket b: taus[b-1] < p <= taus[b]; p > taus[k] exactly when b > k
        b = torch.bucketize(p, taus, right=False)
        n = len(self.taus) + 1
        h_true = torch.bincount(b[t], minlength=n)
        h_false = torch.bincount(b[~t], minlength=n)
        # predicted on at tau_k: buckets k+1 .. n-1
        above_true = torch.flip(torch.cumsum(torch.flip(h_true, [0]), 0), [0])[1:]
        above_false = torch.flip(torch.cumsum(torch.flip(h_false, [0]), 0), [0])[1:]
        self.on_true += above_true.cpu().numpy().astype(np.int64)
        self.on_false += above_false.cpu().numpy().astype(np.int64)
        pos = int(t.sum())
        self.positives += pos
        self.negatives += int(t.numel()) - pos

    def counts(self) -> dict:
        tp, fp = self.on_true.copy(), self.on_false.copy()
        return {"tp": tp, "fp": fp, "fn": self.positives - tp, "tn": self.negatives - fp}

    def metrics(self) -> dict:
        return metrics_from_counts(self.counts(), self.taus)


def metrics_from_counts(c: dict, taus=TAUS) -> dict:
    """Accuracy, precision, recall, F1, FP and FN relative to the true volume, and the volume
    error ``|SV|`` (predicted minus true voxel count, relative to the true count), per tau."""
    tp, fp, fn, tn = (np.asarray(c[k], np.float64) for k in ("tp", "fp", "fn", "tn"))
    total = tp + fp + fn + tn
    true_vol = tp + fn
    with np.errstate(invalid="ignore", divide="ignore"):
        precision = np.where(tp + fp > 0, tp / (tp + fp), 1.0)
        recall = np.where(true_vol > 0, tp / true_vol, 1.0)
        f1 = np.where(2 * tp + fp + fn > 0, 2 * tp / (2 * tp + fp + fn), 1.0)
        fp_rel = np.where(true_vol > 0, fp / true_vol, 0.0)
        fn_rel = np.where(true_vol > 0, fn / true_vol, 0.0)
    return {"tau": np.asarray(taus, np.float64), "accuracy": (tp + tn) / np.maximum(total, 1),
            "precision": precision, "recall": recall, "f1": f1, "fp_rel": fp_rel,
            "fn_rel": fn_rel, "volume_error_rel": fp_rel - fn_rel,
            **{k: np.asarray(c[k], np.int64) for k in ("tp", "fp", "fn", "tn")}}


def tau_balance(m: dict) -> float:
    """tau_c: where the FP and FN curves cross (the volume error is zero), by linear
    interpolation between the taus that bracket the sign change; nan if they never cross."""
    d = m["fp_rel"] - m["fn_rel"]  # falls with tau
    tau = m["tau"]
    exact = np.nonzero(d == 0)[0]
    if len(exact):
        return float(tau[exact[0]])
    s = np.nonzero(np.sign(d[:-1]) != np.sign(d[1:]))[0]
    if not len(s):
        return float("nan")
    i = s[0]
    return float(tau[i] + (tau[i + 1] - tau[i]) * d[i] / (d[i] - d[i + 1]))


def best_f1(m: dict) -> tuple[float, float]:
    """(F1, tau) of the best F1 over the taus (the smallest such tau on ties)."""
    i = int(np.argmax(m["f1"]))
    return float(m["f1"][i]), float(m["tau"][i])


def conservative(m: dict, fn_max: float = 0.001) -> dict:
    """The largest tau whose false negatives are at most ``fn_max`` of the true volume (FN
    falls as tau falls), and the precision, recall and FP it costs; None if no tau reaches it."""
    ok = np.nonzero(m["fn_rel"] <= fn_max)[0]
    if not len(ok):
        return {"tau": None, "fn_rel": float(m["fn_rel"].min()), "precision": None,
                "recall": None, "fp_rel": None}
    i = int(ok.max())
    return {"tau": float(m["tau"][i]), "fn_rel": float(m["fn_rel"][i]),
            "precision": float(m["precision"][i]), "recall": float(m["recall"][i]),
            "fp_rel": float(m["fp_rel"][i]), "f1": float(m["f1"][i])}
