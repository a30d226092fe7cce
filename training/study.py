"""``factory study resolution|robots``: build, train and evaluate a robot set, the paper's Sec. V.

    factory study resolution --samples 100000 --out reports/resolution
    factory study robots --samples 100000 --out reports/robots

For every robot: ``factory build`` into ``<out>/data/<robot>.zarr``, ``factory train`` into
``<out>/runs/<robot>``, ``factory evaluate`` into ``<out>/<robot>/``; then a combined report
``<out>/report.md`` with the curves of all robots (Figs 4/5 or 7/8), Tables I-III beside the
paper's, and the paper's trends checked on our numbers. Resumable: a complete store, a
finished run (its ``summary.json``) and a finished evaluation are not redone; a partial store
or run resumes.
"""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import numpy as np
from scipy import stats

from evaluation import paper
from evaluation.report import comparison_table, plot_curves, plot_fp_fn

__all__ = ["STUDIES", "run_study"]

STUDIES = {"resolution": paper.RESOLUTION_SET,
           "robots": tuple(r for r in paper.TABLE_I if r not in paper.RESOLUTION_SET[1:])}


def _git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).parent, timeout=10).stdout.strip() or "unknown"
    except Exception:
        return "unknown"


def run_study(study: str, samples: int = 100_000, out: str | None = None, device: str = "auto",
              robots: list[str] | None = None, steps: int | None = None, max_minutes: float | None = None,
              patience: int = 100, epochs: int = 100_000, hidden=None, model: str = "paper",
              shard_size: int | None = None, workers: int = 1, command: str = "",
              progress: bool = True) -> dict:
    """Run (or resume) one study. Returns ``{robot: summary row}`` and writes the report."""
    from factory.build import build
    from factory.spec import BuildSpec, default_chunk_size
    from factory.store import open_dataset

    from .evaluate import evaluate
    from .trainer import TrainConfig, resolve_device, train

    if study not in STUDIES:
        raise ValueError(f"Expected a study among {', '.join(STUDIES)}. Got {study!r}")
    names = list(robots or STUDIES[study])
    root = Path(out or f"reports/{study}")
    (root / "data").mkdir(parents=True, exist_ok=True)
    device = resolve_device(device)
    rows, metrics = {}, {}
    for name in names:
        store = root / "data" / f"{name}.zarr"
        shard = shard_size or max(1, min(1000, samples // 8 or 1))
        spec = BuildSpec(robot=name, samples=samples, shard_size=shard,
                         chunk_size=default_chunk_size(shard), steps=steps)
        done = store.exists() and open_dataset(str(store)).is_complete
        if not done:
            build(spec, str(store), device=device, workers=workers, progress=progress)
        run = root / "runs" / name
        finished = (run / "summary.json").exists()
        if not finished:
            train(TrainConfig(dataset=str(store), out=str(run), model=model, device=device,
                              patience=patience, epochs=epochs, max_minutes=max_minutes,
                              hidden=hidden, resume=(run / "last.pt").exists(),
                              save_every=10, progress=progress))
        report = root / name
        if not (report / "summary.json").exists():
            evaluate(str(run), str(store), out=str(report), device=device, progress=progress)
        rows[name] = json.loads((report / "summary.json").read_text())
        m = np.genfromtxt(report / "metrics.csv", delimiter=",", names=True)
        metrics[name] = {k: m[k] for k in m.dtype.names}
    _write(study, root, rows, metrics, device, samples, command or f"factory study {study}", model)
    return rows


def _trend_lines(study: str, rows: dict) -> list[str]:
    out = []
    names = list(rows)
    f1 = np.array([rows[n]["best_f1_pct"] for n in names])
    usage = np.array([rows[n].get("space_usage_pct") or math.nan for n in names])
    within3 = [np.nanmin([math.nan if rows[n].get(k) is None else rows[n][k]
                          for k in ("fp_within3_pct", "fn_within3_pct")]) for n in names]
    if study == "resolution":
        size = np.array([math.prod(paper.TABLE_I[n][1]) for n in names])
        if len(names) >= 3:
            rho = stats.spearmanr(size, f1).statistic
            out.append(f"- F1 against grid size (paper: F1 falls as resolution rises): Spearman "
                       f"rho = {rho:.2f} over {len(names)} robots "
                       f"({'agrees' if rho < 0 else 'does not agree'}).")
    if len(names) >= 3 and np.isfinite(usage).all():
        rho = stats.spearmanr(usage, f1).statistic
        out.append(f"- F1 against space usage (paper: positively correlated in the base set): "
                   f"Spearman rho = {rho:.2f} ({'agrees' if rho > 0 else 'does not agree'}).")
    out.append("- Errors within 3 voxels of the true surface (paper: almost all, except kuka80 "
               "and planar): " + ", ".join(f"{n} {w:.0f} %" for n, w in zip(names, within3)) + ".")
    return out


def _write(study, root: Path, rows, metrics, device, samples, command, model):
    from .evaluate import _device_name

    figs = []
    if metrics:
        which = "7" if study == "resolution" else "4"
        plot_curves(metrics, "accuracy", root / "accuracy.png", "accuracy (%)",
                    f"accuracy against tau (Fig. {which})")
        which = "8" if study == "resolution" else "5"
        plot_curves(metrics, "f1", root / "f1.png", "F1 (%)", f"F1 against tau (Fig. {which})")
        figs += ["accuracy.png", "f1.png"]
        for n in ("pr", "mico"):
            if n in metrics:
                plot_fp_fn(metrics[n], root / f"fp_fn_{n}.png", f"{n}: FP / FN (Fig. 6)")
                figs.append(f"fp_fn_{n}.png")
    lines = [f"# Study: {study}", "",
             f"Command: `{command}`  ", f"Commit: `{_git_commit()}`  ",
             f"Card: {_device_name(device)}  ", f"Samples per robot: {samples}", "",
             "## Ours beside the paper (Tables I-III)", "", comparison_table(list(rows.values())), "",
             "## Training", "", "| robot | model | epochs | best epoch | stopped | training s (paper) "
             "| batched pairs/s |", "|---|---|---:|---:|---|---:|---:|"]
    for n, r in rows.items():
        s = json.loads((root / "runs" / n / "summary.json").read_text())
        p2 = paper.TABLE_II.get(n, (None,))[0]
        rate = r.get("pairs_per_s_cuda", r.get("pairs_per_s_cpu"))
        lines.append(f"| {n} | {model} | {s['epochs']} | {s['best_epoch']} | "
                     f"{s['stopped']} | {s['seconds']:.0f} ({p2}) | "
                     f"{'-' if rate is None else f'{rate:,.0f}'} |")
    lines += ["", "## The paper's trends on our numbers", ""] + _trend_lines(study, rows)
    lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in figs]
    lines += ["", "Per-robot reports: " + ", ".join(f"[{n}]({n}/report.md)" for n in rows), ""]
    (root / "report.md").write_text("\n".join(lines))
