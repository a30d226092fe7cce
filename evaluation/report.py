"""Figures and tables of an evaluation: the paper's Figs 4-8 and Tables I-III, ours beside its.

Everything here takes plain dicts and arrays (see ``metrics`` and ``distance``); the caller
ties them to stores and checkpoints. Colours follow the paper: false positives blue, false
negatives red, the volume error yellow.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
from tabulate import tabulate

from . import paper
from .metrics import best_f1, conservative, tau_balance

__all__ = ["latency_text", "plot_curves", "plot_learning_curves", "plot_fp_fn", "plot_error_hist", "plot_examples",
           "plot_points", "summary_row", "write_report", "retime_report", "comparison_table", "TIMING_KEYS"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_curves(results: dict[str, dict], key: str, out, ylabel: str, title: str = "") -> str:
    """``key`` (f1, accuracy, ...) against tau for several robots (Figs 4, 5, 7, 8)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4.2), constrained_layout=True)
    for name, m in results.items():
        ax.plot(m["tau"], 100 * np.asarray(m[key]), label=name)
    return _save_tau_axes(fig, ax, out, ylabel=ylabel, title=title, ncol=2)


def plot_learning_curves(curves: dict[str, tuple], out, title: str = "") -> str:
    """Evaluation loss against epoch for several robots, ``curves``: name -> (epochs, losses),
    each run's lowest (the epoch it keeps) marked (Fig. 3)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4.2), constrained_layout=True)
    for name, (epoch, loss) in curves.items():
        epoch, loss = np.asarray(epoch), np.asarray(loss)
        (line,) = ax.plot(epoch, loss, lw=1, label=name)
        ax.plot(epoch[np.argmin(loss)], loss.min(), "o", ms=4, color=line.get_color())
    ax.set(xlabel="epoch", ylabel="evaluation loss", yscale="log", title=title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return str(out)


def _save_tau_axes(fig, ax, out, *, ylabel: str, title: str, ncol: int = 1) -> str:
    plt = _plt()
    ax.set(xlabel=r"threshold $\tau$", ylabel=ylabel, xlim=(0, 1), title=title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=ncol)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return str(out)


def plot_fp_fn(m: dict, out, title: str = "") -> str:
    """FP and FN relative to the true volume, and the volume error, against tau (Fig. 6)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4.2), constrained_layout=True)
    ax.plot(m["tau"], 100 * m["fp_rel"], color="tab:blue", label="false positives")
    ax.plot(m["tau"], 100 * m["fn_rel"], color="tab:red", label="false negatives")
    ax.plot(m["tau"], 100 * np.abs(m["volume_error_rel"]), color="gold", ls=":", lw=2,
            label="|SV| error")
    tc = tau_balance(m)
    if math.isfinite(tc):
        ax.axvline(tc, color="0.5", ls="--", lw=1, label=rf"$\tau_c$ = {tc:.2f}")
    return _save_tau_axes(fig, ax, out, ylabel="% of the true volume", title=title)


def plot_error_hist(dist: dict, out, title: str = "") -> str:
    """Histogram of error distances (voxels) of FP and FN (Table III as a picture)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4.2), constrained_layout=True)
    width = 0.4
    for k, (key, color) in enumerate((("fp", "tab:blue"), ("fn", "tab:red"))):
        h = np.asarray(dist[key]["hist"], float)
        if h.sum():
            ax.bar(np.arange(len(h)) + (k - 0.5) * width, 100 * h / h.sum(), width, color=color,
                   label=f"{key.upper()} ({dist[key]['count']} voxels)")
    ax.set(xlabel="distance from the true surface (voxels; last bin: more)",
           ylabel="% of errors", title=title)
    ax.legend(fontsize=8)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return str(out)


def plot_examples(prob: np.ndarray, truth: np.ndarray, tau: float, out, title: str = "") -> str:
    """Predictions beside ground truth for a few samples: the slice through each true volume's
    centre along its thinnest grid axis, TP grey, FP blue, FN red. ``prob, truth (n, X, Y, Z)``."""
    plt = _plt()
    from matplotlib.colors import ListedColormap

    n = len(prob)
    axis = int(np.argmin(truth.shape[1:]))
    fig, axes = plt.subplots(2, n, figsize=(3 * n, 6), constrained_layout=True, squeeze=False)
    cmap = ListedColormap(["white", "0.45", "tab:blue", "tab:red"])
    for i in range(n):
        t, p = truth[i], prob[i] > tau
        on = np.argwhere(t)
        c = int(on[:, axis].mean().round()) if len(on) else t.shape[axis] // 2
        ts, ps = np.take(t, c, axis=axis), np.take(p, c, axis=axis)
        code = np.where(ts & ps, 1, np.where(ps & ~ts, 2, np.where(ts & ~ps, 3, 0)))
        axes[0, i].imshow(ts.T, origin="lower", cmap="Greys", vmin=0, vmax=1)
        axes[0, i].set_title(f"truth, slice {'xyz'[axis]}={c}", fontsize=9)
        axes[1, i].imshow(code.T, origin="lower", cmap=cmap, vmin=0, vmax=3,
                          interpolation="nearest")
        axes[1, i].set_title(f"prediction (tau {tau:.2f}): FP {int((code == 2).sum())}, "
                             f"FN {int((code == 3).sum())}", fontsize=9)
        for a in axes[:, i]:
            a.set_xticks([])
            a.set_yticks([])
    fig.suptitle(title + "   (grey: true positive, blue: false positive, red: false negative)",
                 fontsize=10)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return str(out)


def summary_row(name: str, m: dict, dist: dict | None, timing: dict | None = None,
                usage: float | None = None, fn_max: float = 0.001) -> dict:
    """One robot's numbers, flat, for tables and CSV."""
    f1, tau_f1 = best_f1(m)
    i_acc = int(np.argmax(m["accuracy"]))
    cons = conservative(m, fn_max)
    row = {"robot": name, "best_f1_pct": 100 * f1, "tau_best_f1": tau_f1,
           "best_accuracy_pct": 100 * float(m["accuracy"][i_acc]),
           "tau_best_accuracy": float(m["tau"][i_acc]), "tau_c": tau_balance(m),
           "f1_at_0.5_pct": 100 * float(np.interp(0.5, m["tau"], m["f1"])),
           "max_error_pct": 100 * float(max(m["fp_rel"][1:].max(), m["fn_rel"][:-1].max())),
           "conservative_tau": cons["tau"],
           "conservative_precision_pct": None if cons["precision"] is None else 100 * cons["precision"],
           "conservative_fn_pct": 100 * cons["fn_rel"], "space_usage_pct": usage}
    if dist:
        for k in ("fp", "fn"):
            row[f"{k}_within1_pct"] = dist[k]["within1_pct"]
            row[f"{k}_within3_pct"] = dist[k]["within3_pct"]
            row[f"{k}_max_dist"] = dist[k]["max"]
    for k, v in (timing or {}).items():
        row[k] = v
    return row


def latency_text(r: dict) -> str:
    """One pair's prediction latency (ms) of a summary row: on CUDA where it was timed there,
    else on the CPU, with the CUDA-graph replay's figure beside it where one was measured."""
    graph = r.get("latency_ms_cuda_graph")
    return (_fmt(r.get("latency_ms_cuda", r.get("latency_ms_cpu")), ".3f")
            + ("" if graph is None else f", graphed {graph:.3f}"))


def _fmt(v, spec=".1f"):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return format(v, spec) if isinstance(v, (int, float)) else str(v)


def plot_points(points: dict[str, tuple[float, float]], out, xlabel: str, ylabel: str, title: str = "",
                *, logx: bool = False, paper_points: dict[str, tuple[float, float]] | None = None) -> str:
    """One labelled point per robot (ours filled; the paper's, where it states them, hollow and
    joined to ours), for the trends of Sec. V."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4.2), constrained_layout=True)
    for name, (x, y) in points.items():
        ax.scatter([x], [y], color="C0", zorder=3)
        ax.annotate(name, (x, y), textcoords="offset points", xytext=(4, 4), fontsize=8)
        if paper_points and name in paper_points:
            px, py = paper_points[name]
            ax.scatter([px], [py], facecolors="none", edgecolors="C3", zorder=3)
            ax.plot([x, px], [y, py], color="C3", lw=0.8, ls=":")
    if paper_points:
        ax.scatter([], [], color="C0", label="ours")
        ax.scatter([], [], facecolors="none", edgecolors="C3", label="paper (where stated)")
        ax.legend(fontsize=8)
    if logx:
        ax.set_xscale("log")
    ax.set(xlabel=xlabel, ylabel=ylabel, title=title)
    ax.grid(alpha=0.3)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return str(out)


def comparison_table(rows: list[dict]) -> str:
    """Markdown: ours beside the paper's for every robot in ``rows`` (Tables I-III, F1)."""
    body = []
    for r in rows:
        n = r["robot"]
        p1 = paper.TABLE_I.get(n, (None,) * 4)[3]
        p3 = paper.TABLE_III.get(n)
        p2 = paper.TABLE_II.get(n)
        tc = paper.TEXT["tau_c"].get(n)
        pf1 = paper.TEXT["f1"].get(n)
        f1 = f"{_fmt(r['best_f1_pct'])} at {_fmt(r['tau_best_f1'], '.2f')}"
        if pf1:
            f1 += f" (paper {pf1[0]} at {pf1[1]})"
        body.append([
            n, f"{_fmt(r.get('space_usage_pct'))} ({_fmt(p1)})", f1,
            f"{_fmt(r['tau_c'], '.2f')} ({_fmt(tc, '.2f')})",
            f"{_fmt(r.get('fp_within1_pct'), '.0f')}/{_fmt(r.get('fn_within1_pct'), '.0f')} "
            f"({'/'.join(map(str, p3[:2])) if p3 else '-'})",
            f"{_fmt(r.get('fp_within3_pct'), '.0f')}/{_fmt(r.get('fn_within3_pct'), '.0f')} "
            f"({'/'.join(map(str, p3[2:4])) if p3 else '-'})",
            f"{_fmt(r.get('fp_max_dist'), '.1f')}/{_fmt(r.get('fn_max_dist'), '.1f')} "
            f"({'/'.join(map(str, p3[4:])) if p3 else '-'})",
            f"{latency_text(r)} ({_fmt(p2[1] if p2 else None)})"])
    return _table(body, ["robot", "space usage % (paper)", "best F1 % at tau", "tau_c (paper)",
                         "FP/FN within 1 voxel % (paper)", "FP/FN within 3 % (paper)",
                         "FP/FN max dist (paper)", "predict 1 pair ms (paper)"])


def _table(rows, headers, align: str = "") -> str:
    """A Markdown (pipe) table, cells as given; ``align`` one letter per column (l, r)."""
    align = align.ljust(len(headers), "l")
    return tabulate(rows, headers, tablefmt="pipe", disable_numparse=True,
                    colalign=["right" if c == "r" else "left" for c in align])


def collision_rows(cc, m: dict, fn_max: float = 0.001) -> dict:
    """Collision rates (:class:`~evaluation.CollisionCounts`) at the best-F1 tau and at the
    conservative point, as summary fields ``collision_*``."""
    row = {"collision_queries": None}
    points = {"best": best_f1(m)[1], "conservative": conservative(m, fn_max)["tau"]}
    for key, tau in points.items():
        r = cc.rates(tau) if tau is not None else {}
        row["collision_queries"] = r.get("queries", row["collision_queries"])
        row[f"collision_missed_pct_{key}"] = r.get("missed_pct")
        row[f"collision_false_alarm_pct_{key}"] = r.get("false_alarm_pct")
    row["collision_true_pct"] = 100.0 * float(cc.hits.mean()) if cc.hits.size else None
    row["collision_sets"] = f"{cc.count} (seed {cc.seed})"
    return row


def write_report(folder, name: str, m: dict, dist: dict | None, *, examples=None,
                 timing: dict | None = None, usage: float | None = None, header: str = "",
                 fn_max: float = 0.001, collisions=None) -> dict:
    """Write ``report.md``, ``metrics.csv`` (per tau), ``summary.csv`` and the figures into
    ``folder``. ``examples``: ``(prob, truth, tau)`` for :func:`plot_examples`. Returns the
    summary row."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    row = summary_row(name, m, dist, timing, usage, fn_max)
    if collisions is not None:
        row.update(collision_rows(collisions, m, fn_max))
    keys = ["tau", "accuracy", "precision", "recall", "f1", "fp_rel", "fn_rel", "volume_error_rel",
            "tp", "fp", "fn", "tn"]
    with open(folder / "metrics.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(keys)
        w.writerows(zip(*[np.asarray(m[k]).tolist() for k in keys]))
    with open(folder / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(row))
        w.writeheader()
        w.writerow(row)
    figs = {
        "f1.png": plot_curves({name: m}, "f1", folder / "f1.png", "F1 (%)", f"{name}: F1 (Fig. 5)"),
        "accuracy.png": plot_curves({name: m}, "accuracy", folder / "accuracy.png", "accuracy (%)",
                                    f"{name}: accuracy (Fig. 4)"),
        "fp_fn.png": plot_fp_fn(m, folder / "fp_fn.png", f"{name}: FP / FN (Fig. 6)"),
    }
    if dist:
        figs["error_distance.png"] = plot_error_hist(dist, folder / "error_distance.png",
                                                     f"{name}: error distance (Table III)")
    if examples is not None:
        prob, truth, tau = examples
        figs["examples.png"] = plot_examples(prob, truth, tau, folder / "examples.png", name)
    cons = conservative(m, fn_max)
    lines = [f"# Evaluation: {name}", "", header, "",
             "## Ours beside the paper", *_comparison_body(row),
             "## Operating points", "",
             f"- best F1 {row['best_f1_pct']:.2f} % at tau {row['tau_best_f1']:.2f}; best accuracy "
             f"{row['best_accuracy_pct']:.2f} % at tau {row['tau_best_accuracy']:.2f}",
             f"- tau_c (FP = FN, zero volume error): {_fmt(row['tau_c'], '.3f')}",
             f"- conservative (FN <= {100 * fn_max:.2g} % of the true volume): "
             + (f"tau {cons['tau']:.2f}, FN {100 * cons['fn_rel']:.3f} %, precision "
                f"{100 * cons['precision']:.1f} %, recall {100 * cons['recall']:.2f} %, "
                f"FP {100 * cons['fp_rel']:.1f} % of the true volume"
                if cons["tau"] is not None else
                f"not reached by any tau (lowest FN {100 * cons['fn_rel']:.3f} %)"), ""]
    if dist:
        body = [[k.upper(), dist[k]["count"], _fmt(dist[k]["within1_pct"]), _fmt(dist[k]["within3_pct"]),
                 _fmt(dist[k]["max"], ".2f")] for k in ("fp", "fn")]
        lines += ["## Error distance (Table III; voxels from the true surface, at tau 0.5)", "",
                  _table(body, ["", "count", "within 1 %", "within 3 %", "max"], "lrrrr"), ""]
    if collisions is not None:
        lines += ["## Collision queries", "",
                  f"Every eval pair against {row['collision_sets']} obstacle sets (half boxes of 1-4 "
                  f"voxels a side, half clusters of 8 points; `evaluation/collision.py`): "
                  f"{row['collision_queries']:,} queries, {_fmt(row['collision_true_pct'])} % of them true hits.", "",
                  _table([["best F1", f"{row['tau_best_f1']:.2f}", _fmt(row["collision_missed_pct_best"], ".3f"),
                           _fmt(row["collision_false_alarm_pct_best"], ".2f")],
                          [f"conservative (FN <= {100 * fn_max:.2g} %)", _fmt(row["conservative_tau"], ".2f"),
                           _fmt(row["collision_missed_pct_conservative"], ".3f"),
                           _fmt(row["collision_false_alarm_pct_conservative"], ".2f")]],
                         ["operating point", "tau", "missed collisions % of hits", "false alarms % of free"],
                         "lrrr"), ""]
    if timing:
        lines += ["## Timing", *_timing_body(timing)]
    lines += ["## Figures", ""] + [f"![{k}]({k})" for k in figs] + [""]
    (folder / "report.md").write_text("\n".join(lines))
    return row


# the timing figures of a summary row, in the order an evaluation measures them
TIMING_KEYS = ("latency_ms_cuda", "pairs_per_s_cuda", "batch_cuda", "latency_ms_cuda_graph", "latency_ms_cpu",
               "pairs_per_s_cpu", "batch_cpu", "gflop_per_pair", "field_lookups_per_pair", "generation_ms_per_sample",
               "evaluation_seconds", "training_seconds_to_best", "training_seconds")


def _comparison_body(row: dict) -> list[str]:
    return ["", comparison_table([row]), ""]


def _timing_body(timing: dict, note: str = "") -> list[str]:
    return ["", *([note, ""] if note else []),
            _table([[k, _fmt(v, ".4g")] for k, v in timing.items()], ["measure", "value"], "lr"), ""]


def retime_report(folder, row: dict, note: str) -> None:
    """Rewrite the ``report.md`` that :func:`write_report` wrote into ``folder`` with the
    prediction figures of ``row`` (its summary row, timed again): the comparison table and the
    Timing section, which starts with ``note`` (where the figures come from); the rest unchanged."""
    path = Path(folder) / "report.md"
    text = _section(path.read_text(), "Ours beside the paper", _comparison_body(row))
    timing = {k: row[k] for k in TIMING_KEYS if row.get(k) is not None}
    path.write_text(_section(text, "Timing", _timing_body(timing, note)))


def _section(text: str, title: str, body: list[str]) -> str:
    """``text`` with the lines after its ``## title`` heading, up to the next heading, replaced by ``body``."""
    lines = text.split("\n")
    if f"## {title}" not in lines:
        raise ValueError(f"Expected a '## {title}' section in the report")
    start = lines.index(f"## {title}") + 1
    end = next((i for i in range(start, len(lines)) if lines[i].startswith("## ")), len(lines))
    return "\n".join(lines[:start] + body + lines[end:])
