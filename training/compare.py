"""Side by side on the same data and budget: the paper's network against ours.

    factory compare datasets/ur3.zarr --minutes 5 --out reports/compare-ur3

Trains each variant (:data:`VARIANTS`: a model and its recipe) for the same wall-clock budget
(and the paper's patience), evaluates each on the store's eval split and writes
``comparison.md``, one row per model, from the folder alone (``compare.json``, per variant
``<variant>/summary.json``, ``metrics.csv``, ``run.json`` and ``runs/<variant>/summary.json``):
``factory report`` writes it again.
"""

from __future__ import annotations

import json
from pathlib import Path

from evaluation.report import latency_text
from factory.figures import markdown_table
from factory.files import atomic_write_text

from .data import open_for_training
from .evaluate import evaluate
from .options import VARIANTS
from .trainer import TrainConfig, train

__all__ = ["VARIANTS", "compare", "compare_report"]

def compare(store: str, minutes: float, out: str, device: str = "auto", *, patience: int = 100,
            variants=tuple(VARIANTS), hidden=None, progress: bool = True, command: str | None = None,
            also=()) -> Path:
    """Train and evaluate ``variants`` (finished ones are kept), score each also on the stores
    ``also`` (:func:`score_also`), then :func:`compare_report`."""
    from factory.devices import command_line

    from .study import held_settings, write_run_record

    root = Path(out)
    ds = open_for_training(store)
    settings = {"store": store, "store_spec": ds.spec.content_key(), "minutes": minutes, "patience": patience,
                "hidden": None if hidden is None else list(hidden)}
    have = held_settings(root / "compare.json", settings, "a comparison",
                         accumulated=("variants", "train_samples", "eval_samples", "also"))
    also = list(dict.fromkeys([*have.get("also", []), *also]))
    for name in variants:
        run = root / "runs" / name
        if not (run / "summary.json").exists():
            train(TrainConfig(dataset=store, out=str(run), device=device, max_minutes=minutes,
                              patience=patience, save_every=10, resume=(run / "last.pt").exists(),
                              hidden=hidden, progress=progress, **VARIANTS[name]))
        if not (root / name / "summary.json").exists():
            evaluate(str(run), store, out=str(root / name), device=device, progress=progress)
            write_run_record(root / name, device, command or command_line())
        score_also(root, name, also, device, progress)
    done = [v for v in VARIANTS if (root / v / "summary.json").exists()]
    train_rows, eval_rows = ds.split()
    atomic_write_text(root / "compare.json", json.dumps(
        {**settings, "train_samples": len(train_rows), "eval_samples": len(eval_rows), "variants": done,
         **({"also": also} if also else {})},
        indent=1) + "\n")
    return compare_report(root)


def also_folder(root: Path, name: str, store: str) -> Path:
    """Where variant ``name``'s scores on the other store ``store`` go: ``<name>-on-<store's stem>``."""
    return root / f"{name}-on-{_stem(store)}"


def _stem(store: str) -> str:
    return Path(store.rstrip("/")).name.removesuffix(".zarr")


def score_also(root: Path, name: str, also, device: str, progress: bool) -> None:
    """Variant ``name``'s run scored on each store of ``also`` (another grid of the robot's
    workspace: an implicit model asked for its voxels, the others' voxels repeated onto a finer
    one, center stores alone; see ``factory evaluate``), untimed; one a model cannot answer on
    is noted in a log line and left out."""
    import logging

    from .trainer import CheckpointError

    for other in also:
        folder = also_folder(root, name, other)
        if (folder / "summary.json").exists():
            continue
        try:
            evaluate(str(root / "runs" / name), other, out=str(folder), device=device, progress=progress,
                     timing=False)  # the column is the score; the variant's own row has its timing
        except CheckpointError as e:
            logging.getLogger(__name__).warning("%s: not scored on %s: %s", name, other, e)


def compare_report(root) -> Path:
    """``comparison.md`` from the folder alone; each variant's card, commit and command."""
    root = Path(root)
    s = json.loads((root / "compare.json").read_text())
    training = {n: json.loads((root / "runs" / n / "summary.json").read_text()) for n in s["variants"]}
    untrained = [n for n, r in training.items() if r["epochs"] == 0]
    budget = f", {s['minutes']} min of training each" if s.get("minutes") else ""
    if untrained == s["variants"]:  # no row trains: no budget to state
        budget = ""
    elif budget and untrained:  # the rule's row takes no step
        budget += f" ({', '.join(untrained)}: untrained, none)"
    lines = [f"# Same data{', same budget' if budget else ''}: `{s['store']}`{budget}", ""]
    if s.get("train_samples") is not None:
        widths = f"; fully connected widths {s['hidden']} for every model" if s.get("hidden") else ""
        lines += [f"{s['train_samples']:,} training and {s['eval_samples']:,} eval samples{widths}.", ""]
    if s.get("store_spec"):
        lines += [f"The store: {_spec_line(s['store_spec'])}.", ""]
    body, runs = [], {}
    for name in s["variants"]:
        m = json.loads((root / name / "summary.json").read_text())
        r = training[name]
        runs[name] = json.loads((root / name / "run.json").read_text()) if (root / name / "run.json").exists() else {}
        fn05 = _fn_at(root / name / "metrics.csv", 0.5)
        dev = "cuda" if "latency_ms_cuda" in m else "cpu"
        ct, cp = m.get("conservative_tau"), m.get("conservative_precision_pct")
        body.append([f"[{name}]({name}/report.md)", r["epochs"], r["stopped"], f"{r['seconds']:.0f}",
                     f"{m['best_f1_pct']:.2f} ({m['tau_best_f1']:.2f})", f"{m['f1_at_0.5_pct']:.2f}",
                     f"{m['tau_c']:.3f}", f"{fn05:.2f}", "-" if ct is None else f"{ct:.2f}",
                     "-" if cp is None else f"{cp:.1f}", latency_text(m),
                     f"{m[f'pairs_per_s_{dev}']:,.0f}", *_also_cells(root, name, s.get("also", []))])
    for name, rec in runs.items():
        if rec:
            lines.append(f"- {name}: `{rec['command']}`, card {rec['card']}, commit `{rec['commit'][:12]}`")
    lines += ["", markdown_table(body, ["model", "epochs", "stopped", "training s", "best F1 % (tau)", "F1 at 0.5 %",
                                        "tau_c", "FN % at tau 0.5", "conservative tau (FN <= 0.1 %)",
                                        "precision there %", "1 pair ms", "pairs/s",
                                        *[f"best F1 % on {_stem(a)}" for a in s.get("also", [])]],
                                        "lrlrlrrrrrrr" + "r" * len(s.get("also", []))),
              "", "Learning curves: `runs/<model>/curve.png`.", ""]
    path = root / "comparison.md"
    atomic_write_text(path, "\n".join(lines))
    return path


def _also_cells(root: Path, name: str, also) -> list[str]:
    """Variant ``name``'s best F1 (tau) on each other store, ``-`` where it was not scored."""
    cells = []
    for other in also:
        f = also_folder(root, name, other) / "summary.json"
        if f.exists():
            m = json.loads(f.read_text())
            cells.append(f"[{m['best_f1_pct']:.2f} ({m['tau_best_f1']:.2f})]({f.parent.name}/report.md)")
        else:
            cells.append("-")
    return cells


def _spec_line(spec: dict) -> str:
    """What made the store, from its spec: ``robot sawyer, 100,000 samples, seed 0, ...``."""
    steps = f"{spec['steps']} steps" if spec.get("steps") else (f"dt {spec['dt']}" if spec.get("dt") else "Table II dt")
    return (f"robot {spec['robot']}{' (user URDF)' if spec.get('urdf') else ''}, {spec['samples']:,} samples, "
            f"seed {spec['seed']}, {steps}, {spec['semantics']} semantics, {spec['geometry']} geometry"
            f"{', certified' if spec.get('certified') else ''}, eval fraction {spec['eval_fraction']}"
            f"{' (first rows)' if spec.get('eval_first') else ''}, generator revision {spec['generator']}")


def _fn_at(path: Path, tau: float) -> float:
    import csv

    for row in csv.DictReader(open(path)):
        if abs(float(row["tau"]) - tau) < 1e-9:
            return 100 * float(row["fn_rel"])
    return float("nan")
