"""Side by side on the same data and budget: the paper's network against ours.

    python -m training.compare datasets/ur3.zarr --minutes 5 --out reports/compare-ur3

Trains ``paper`` (MSE, lr 1e-4), ``conv`` (BCE + Dice, lr 1e-3) and ``conv --loss
conservative`` (lr 1e-3) for the same wall-clock budget each (and the paper's patience),
evaluates each on the store's eval split and writes ``comparison.md`` with one row per model.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from factory.figures import markdown_table

from .evaluate import evaluate
from .trainer import TrainConfig, train

__all__ = ["VARIANTS", "compare"]

# The paper's network keeps the paper's recipe (MSE, Adam lr 1e-4, batch 100); fc is the paper's
# widths with logits under a large-batch recipe (BCE, batch 1024, AdamW 1e-3 with a cosine to zero
# at the budget, bfloat16 autocast); the conv decoders use lr 1e-3.
VARIANTS = {"paper": dict(model="paper"),
            "fc": dict(model="fc", loss="bce", batch=1024, lr=1e-3, optimizer="adamw", weight_decay=0.01,
                       schedule="cosine", warmup=100, amp="bf16"),
            "conv": dict(model="conv", loss="bce_dice", lr=1e-3),
            "conv-conservative": dict(model="conv", loss="conservative", lr=1e-3)}


def compare(store: str, minutes: float, out: str, device: str = "auto", *, patience: int = 100,
            variants=tuple(VARIANTS), progress: bool = True) -> list[dict]:
    root = Path(out)
    rows = []
    for name in variants:
        run = root / "runs" / name
        if not (run / "summary.json").exists():
            train(TrainConfig(dataset=store, out=str(run), device=device, max_minutes=minutes,
                              patience=patience, save_every=10, resume=(run / "last.pt").exists(),
                              progress=progress, **VARIANTS[name]))
        s = json.loads((run / "summary.json").read_text())
        if not (root / name / "summary.json").exists():
            evaluate(str(run), store, out=str(root / name), device=device, progress=progress)
        rows.append({"variant": name, **s})
    done = [v for v in VARIANTS if v not in variants and (root / v / "summary.json").exists()]
    for name in done:  # earlier calls' variants stay in the table
        rows.append({"variant": name, **json.loads((root / "runs" / name / "summary.json").read_text())})
    lines = [f"# Same data, same budget: `{store}`, {minutes} min of training each", "",
             ]
    body = []
    for r in rows:
        m = json.loads((root / r["variant"] / "summary.json").read_text())
        fn05 = _fn_at(root / r["variant"] / "metrics.csv", 0.5)
        dev = "cuda" if "latency_ms_cuda" in m else "cpu"
        ct, cp = m.get("conservative_tau"), m.get("conservative_precision_pct")
        body.append([r["variant"], r["epochs"], r["stopped"], f"{m['best_f1_pct']:.2f} ({m['tau_best_f1']:.2f})",
                     f"{m['f1_at_0.5_pct']:.2f}", f"{m['tau_c']:.3f}", f"{fn05:.2f}",
                     "-" if ct is None else f"{ct:.2f}", "-" if cp is None else f"{cp:.1f}",
                     f"{m[f'latency_ms_{dev}']:.3f}", f"{m[f'pairs_per_s_{dev}']:,.0f}"])
    lines.append(markdown_table(body, ["model", "epochs", "stopped", "best F1 % (tau)", "F1 at 0.5 %", "tau_c",
                                       "FN % at tau 0.5", "conservative tau (FN <= 0.1 %)", "precision there %",
                                       "1 pair ms", "pairs/s"], "lrllrrrrrrr"))
    (root / "comparison.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return rows


def _fn_at(path: Path, tau: float) -> float:
    import csv

    for row in csv.DictReader(open(path)):
        if abs(float(row["tau"]) - tau) < 1e-9:
            return 100 * float(row["fn_rel"])
    return float("nan")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("store")
    p.add_argument("--minutes", type=float, default=5.0, help="training budget per model")
    p.add_argument("--out", default="reports/compare")
    p.add_argument("--device", default="auto")
    p.add_argument("--patience", type=int, default=100)
    p.add_argument("--variant", action="append", choices=list(VARIANTS))
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    compare(a.store, a.minutes, a.out, a.device, patience=a.patience, variants=tuple(a.variant or VARIANTS),
            progress=not a.no_progress)


if __name__ == "__main__":
    main()
