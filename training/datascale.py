"""``factory study data``: accuracy against training-set size, every model on one fixed,
unseen eval set, each training given the same wall-clock budget.

    factory study data --robot sawyer --sizes 10000 100000 1000000 --max-minutes 10 \\
        --models paper conv --out reports/data-scale

One store holds ``eval_samples`` evaluation samples followed by ``max(sizes)`` training
samples; a training of size N reads the first N rows of the train split. The eval rows come
first (``BuildSpec.eval_first``), so they and every size's training rows are the same whatever
the largest size: the study can grow a size at a time, on fresh machines, building only the
store the sizes asked for need (``<out>/data/``, a cache: delete it when a larger size is
asked). Per (model, size): ``runs/<model>-<N>`` and its evaluation ``<model>-<N>/`` (a model
that takes no step, the rule, once: ``runs/<model>`` and ``<model>/``, a line across the sizes); then
``report.md`` (every finished run: best F1, tau_c, FP/FN within one voxel, epochs and seconds)
and ``f1_vs_size.png``. Finished runs and evaluations are not redone; ``study.json`` records
the settings every run shares (a rerun with others is refused) and the sizes and models run.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from factory.devices import resolve_device
from factory.figures import markdown_table
from factory.files import atomic_write_text

from .options import VARIANTS  # each model's recipe: the paper's for its network, ours for fc and conv

__all__ = ["DataScaleConfig", "run_data_scale", "data_scale_report"]


@dataclass(frozen=True)
class DataScaleConfig:
    robot: str
    sizes: tuple[int, ...] = (10_000, 100_000, 1_000_000)
    models: tuple[str, ...] = ("paper", "fc")
    max_minutes: float = 10.0          # training budget of every run (the equal GPU-time budget)
    eval_samples: int = 10_000
    patience: int = 100
    out: str | None = None
    device: str = "auto"
    steps: int | None = None
    hidden: tuple[int, ...] | None = None
    command: str = ""
    progress: bool = True

    def __post_init__(self):
        object.__setattr__(self, "sizes", tuple(sorted({int(s) for s in self.sizes})))
        object.__setattr__(self, "models", tuple(self.models))
        if not self.sizes or self.sizes[0] < 1 or self.eval_samples < 1:
            raise ValueError(f"Expected sizes >= 1 and eval samples >= 1. Got {self.sizes}, {self.eval_samples}")
        unknown = [m for m in self.models if m not in VARIANTS]
        if unknown or not self.models:
            raise ValueError(f"Expected models among {', '.join(VARIANTS)}. Got {', '.join(self.models) or 'none'}")
        if not self.max_minutes > 0:
            raise ValueError(f"Expected --max-minutes > 0 (the budget of every run). Got {self.max_minutes}")

    @property
    def root(self) -> Path:
        return Path(self.out or "reports/data-scale")

    def spec(self):
        from factory.spec import BuildSpec, default_chunk_size

        total = self.sizes[-1] + self.eval_samples
        shard = max(1, min(1000, total // 8 or 1))
        return BuildSpec(robot=self.robot, samples=total, shard_size=shard, steps=self.steps,
                         chunk_size=default_chunk_size(shard), eval_fraction=self.eval_samples / total,
                         eval_first=True)

    def settings(self) -> dict:
        """What every run of the folder shares (``study.json``; a rerun must match them)."""
        from factory.spec import GENERATOR

        return {"study": "data", "robot": self.robot, "max_minutes": self.max_minutes,
                "eval_samples": self.eval_samples, "patience": self.patience, "steps": self.steps,
                "hidden": None if self.hidden is None else list(self.hidden), "generator": GENERATOR}


def run_data_scale(cfg: DataScaleConfig) -> Path:
    """Build the store, train and evaluate every (model, size), write the report."""
    from .evaluate import evaluate
    from .study import ensure_store, held_recipes, held_settings, variant_args, write_run_record
    from .trainer import TrainConfig, train

    cfg = replace(cfg, device=resolve_device(cfg.device))
    root, spec = cfg.root, cfg.spec()
    if spec.num_eval != cfg.eval_samples:
        raise ValueError(f"{cfg.eval_samples} eval samples do not divide into {spec.samples} samples exactly")
    ran = held_settings(root / "study.json", cfg.settings(), "a data-scale study",
                        accumulated=("models", "sizes", "recipes"))
    if not ran:  # a new folder: its settings first, so an interrupted first run is held to them too
        ran = {**cfg.settings(), "models": [], "sizes": [], "recipes": {}}
        root.mkdir(parents=True, exist_ok=True)
        atomic_write_text(root / "study.json", json.dumps(ran, indent=1) + "\n")
    store = root / "data" / f"{cfg.robot}.zarr"
    if not _holds(store, spec):
        ensure_store(store, spec, device=cfg.device, progress=cfg.progress)
    # a model the folder ran already trains on with the recipe it recorded (a default changed since is not mixed in)
    recipes = held_recipes(ran.get("recipes"), cfg.models)
    for model in cfg.models:
        for n, tag in _runs(model, cfg.sizes):
            run, report = root / "runs" / tag, root / tag
            if not (run / "summary.json").exists():
                train(TrainConfig(dataset=str(store), out=str(run), device=cfg.device, train_samples=n,
                                  max_minutes=cfg.max_minutes, patience=cfg.patience, hidden=cfg.hidden,
                                  save_every=10, resume=(run / "last.pt").exists(), progress=cfg.progress,
                                  **variant_args(model, recipes)))
            if not (report / "summary.json").exists():
                evaluate(str(run), str(store), out=str(report), device=cfg.device, progress=cfg.progress)
                write_run_record(report, cfg.device, cfg.command)
            _keep_training(root, tag)
            _record(root, cfg, ran, model, recipes[model])  # after every run: an interrupted study reports it
    return data_scale_report(root)


def _untrained(model: str) -> bool:
    """Whether ``model`` takes no training step (the rule): the same at every size, run once."""
    return VARIANTS.get(model, {}).get("epochs") == 0


def _runs(model: str, sizes) -> list[tuple[int, str]]:
    """``(size, folder name)`` of ``model``'s runs: ``<model>-<size>`` for each size; an untrained
    model's one run, ``<model>`` alone, at the first size."""
    return [(sizes[0], model)] if _untrained(model) else [(n, f"{model}-{n}") for n in sizes]


def _holds(store: Path, spec) -> bool:
    """Whether ``store`` is complete and holds ``spec``'s samples: the same eval rows first and
    at least as many training rows after them (a store built for a larger size serves)."""
    from factory.store import open_dataset

    if not store.exists():
        return False
    have = open_dataset(str(store))
    same = {k: v for k, v in have.spec.content_key().items() if k not in ("samples", "eval_fraction")}
    want = {k: v for k, v in spec.content_key().items() if k not in ("samples", "eval_fraction")}
    return (have.is_complete and same == want and have.spec.num_eval == spec.num_eval
            and have.spec.samples >= spec.samples)


def _record(root: Path, cfg: DataScaleConfig, ran: dict, model: str, trained_with: dict) -> None:
    """Add ``model``'s sizes (and the recipe it ``trained_with``) to ``study.json``, after the ones already there."""
    ran.update(cfg.settings())
    ran["models"] = list(dict.fromkeys([*ran.get("models", []), model]))
    ran["sizes"] = sorted({*ran.get("sizes", []), *cfg.sizes})
    ran["recipes"] = {**ran.get("recipes", {}), model: trained_with}
    atomic_write_text(root / "study.json", json.dumps(ran, indent=1) + "\n")


def _keep_training(root: Path, tag: str) -> None:
    """Copy the run's training facts (its ``summary.json`` and median epoch rate) into its report
    folder as ``training.json``: the report needs no ``runs/`` (checkpoints, logs) to be rebuilt."""
    kept = root / tag / "training.json"
    record = None if kept.exists() else _run_training(root, tag)
    if record is not None:
        atomic_write_text(kept, json.dumps(record, indent=1) + "\n")


def _run_training(root: Path, tag: str) -> dict | None:
    """``runs/<tag>``'s summary and median epoch rate, or None where the run folder has none."""
    t = root / "runs" / tag / "summary.json"
    if not t.exists():
        return None
    return {**json.loads(t.read_text()), "rate": _training_rate(root / "runs" / tag / "log.csv")}


def _training(root: Path, tag: str, evaluation: dict) -> dict:
    """What the run's report row needs of its training: ``<tag>/training.json``, else ``runs/<tag>``;
    a folder with neither (committed before training.json was kept) has the evaluation's
    training seconds alone."""
    kept = root / tag / "training.json"
    if kept.exists():
        return json.loads(kept.read_text())
    return _run_training(root, tag) or {"epochs": None, "stopped": "-", "rate": None,
                                        "seconds": evaluation.get("training_seconds")}


def _training_rate(log: Path) -> float | None:
    """The median epoch's training samples/s from a run's log.csv."""
    import csv

    if not log.exists():
        return None
    rates = [float(r["train_samples_per_s"]) for r in csv.DictReader(open(log))]
    return float(np.median(rates)) if rates else None


def data_scale_report(root) -> Path:
    """``report.md`` and ``f1_vs_size.png`` from the folder's evaluations alone."""
    from .study import recipe_lines

    root = Path(root)
    s = json.loads((root / "study.json").read_text())
    rows = []
    for model in s["models"]:
        for n, tag in _runs(model, s["sizes"]):
            e, run = root / tag / "summary.json", root / tag / "run.json"
            if e.exists():
                evaluation = json.loads(e.read_text())
                rows.append({"model": model, "size": None if tag == model else n,
                             **_training(root, tag, evaluation), **evaluation,
                             **(json.loads(run.read_text()) if run.exists() else {})})
    lines = [f"# Accuracy against training-set size: {s['robot']}", "",
             f"Every run trained for at most {s['max_minutes']} minutes (early stop after {s['patience']} "
             f"epochs without a lower eval loss), scored on the same {s['eval_samples']:,} unseen samples.", ""]
    lines += sorted({f"Command: `{r['command']}`, card {r.get('card', '-')}, commit `{r.get('commit', '-')}`  "
                     for r in rows if r.get("command")}) + [""]
    recipes = s.get("recipes", {})
    lines += recipe_lines(recipes, {m for m in recipes if _untrained(m)})
    lines += [f"- {m} trained in float32 on {d}: bfloat16 is not native there"
              for m, d in sorted({(r["model"], r["device"]) for r in rows if r.get("amp") == "off" and r["epochs"]
                                  and recipes.get(r["model"], {}).get("amp") == "bf16"})] + [""]
    body = [[r["model"], "any" if r["size"] is None else f"{r['size']:,}", _num(r["epochs"], "d"), r["stopped"],
             _num(r["seconds"], ".0f"), _num(r["rate"] if r["epochs"] else None, ",.0f"),
             f"{r['best_f1_pct']:.1f} ({r['tau_best_f1']:.2f})", _num(r.get("tau_c"), ".2f"),
             f"{_num(r.get('fp_within1_pct'), '.1f')}/{_num(r.get('fn_within1_pct'), '.1f')}",
             _num(r.get("collision_missed_pct_best"), ".2f")] for r in rows]
    head = ["model", "training samples", "epochs", "stopped", "training s", "training samples/s (median epoch)",
            "best F1 % (tau)", "tau_c", "FP/FN within 1 voxel %", "missed collisions % (best F1)"]
    if len({r.get("card") for r in rows}) > 1:  # budgets of several cards: each row names its own
        body = [[*b, r.get("card", "-")] for b, r in zip(body, rows)]
        head.append("card")
    lines.append(markdown_table(body, head, "lrrlrrlrlr"))  # a card column: left, as unnamed ones
    lines += _margin_lines(rows)
    if rows:
        lines += ["", *_operating_lines(rows)]
        _plot(rows, root / "f1_vs_size.png", s["robot"], s["sizes"])
        lines += ["", "![F1 against training-set size](f1_vs_size.png)"]
    path = root / "report.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def _margin_lines(rows: list[dict], base: str = "paper") -> list[str]:
    """Each trained model's best F1 against ``base``'s at the sizes both ran (points) and its
    training rate (samples/s of the median epoch) as a multiple of ``base``'s, a line each."""
    ref = {r["size"]: r for r in rows if r["model"] == base}
    lines = []
    for model in dict.fromkeys(r["model"] for r in rows if r["model"] != base and r["size"] is not None):
        both = [(r, ref[r["size"]]) for r in rows if r["model"] == model and r["size"] in ref]
        if both:
            lines.append(f"- {model} minus {base}, best F1: "
                         + ", ".join(f"{r['best_f1_pct'] - b['best_f1_pct']:+.1f} points at {r['size']:,}"
                                     for r, b in both))
        rates = [(r["size"], r["rate"] / b["rate"]) for r, b in both if r.get("rate") and b.get("rate")]
        if rates:
            lines.append(f"- {model} over {base}, training samples/s (median epoch): "
                         + ", ".join(f"{x:.2f}x at {n:,}" for n, x in rates))
    return [""] + lines if lines else []


def _operating_lines(rows: list[dict]) -> list[str]:
    """The conservative operating point (the highest tau with FN <= 0.1 % of the true volume),
    what it costs in false positives and what a planner's collision query gets there, and each
    model's prediction speed on the evaluation's device."""
    work = any("gflop_per_pair" in r for r in rows)  # evaluations from before the count: no columns

    def speed(r: dict) -> list[str]:
        dev = "cuda" if "latency_ms_cuda" in r else "cpu"
        one = r.get(f"latency_ms_{dev}_graph", r.get(f"latency_ms_{dev}"))
        rate, gflop = r.get(f"pairs_per_s_{dev}"), r.get("gflop_per_pair")
        lookups = r.get("field_lookups_per_pair")
        cells = [dev, _num(one, ".2f"), _num(rate, ",.0f")]
        if work:
            cells += [_num(gflop, ".3f"), _num(None if rate is None or gflop is None else rate * gflop / 1e3, ".1f"),
                      _num(None if lookups is None else lookups / 1e6, ".1f")]
        return cells

    body = [[r["model"], "any" if r["size"] is None else f"{r['size']:,}", _num(r.get("conservative_tau"), ".2f"),
             _num(r.get("conservative_precision_pct"), ".1f"), _num(r.get("conservative_fn_pct"), ".3f"),
             _num(r.get("collision_missed_pct_conservative"), ".3f"),
             _num(r.get("collision_false_alarm_pct_conservative"), ".2f"), *speed(r)] for r in rows]
    head = ["model", "training samples", "conservative tau", "precision there %", "FN there % (else the lowest)",
            "missed collisions there %", "false alarms there %", "device", "1 pair ms", "pairs/s"]
    align, what = "lrrrrrrlrr", ":"
    if work:
        head += ["GFLOP a pair", "TFLOP/s batched", "M lookups a pair"]
        align += "rrr"
        what = (", with the work a pair takes (GFLOP of its PyTorch ops, counted; M distance-field lookups, "
                "implicit's reach) and the TFLOP/s the batched rate makes of it:")
    return ["Conservative operating point (FN <= 0.1 % of the true volume; '-': no tau reaches it) and "
            "prediction speed (one pair: CUDA graph where captured; pairs/s: batched)" + what, "",
            markdown_table(body, head, align)]


def _num(v, spec: str) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def _plot(rows: list[dict], out: Path, robot: str, sizes: list[int]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.2), constrained_layout=True)
    for i, model in enumerate(dict.fromkeys(r["model"] for r in rows)):  # axhline takes no cycle colour
        mine = [r for r in rows if r["model"] == model]
        if mine[0]["size"] is None:  # untrained (the rule): no data, the same at every size
            ax.axhline(mine[0]["best_f1_pct"], ls="--", color=f"C{i}", label=f"{model} (untrained)")
        else:
            ax.plot([r["size"] for r in mine], [r["best_f1_pct"] for r in mine], "o-", color=f"C{i}", label=model)
    ax.set(xscale="log", xlabel="training samples", ylabel="best F1 (%)", title=f"{robot}: F1 against data")
    ax.set_xlim(min(sizes) / 2, max(sizes) * 2)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.savefig(out, dpi=120)
    plt.close(fig)
