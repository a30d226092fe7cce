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
import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy import stats

from evaluation import paper
from evaluation.report import TIMING_KEYS, comparison_table, plot_curves, plot_fp_fn, plot_learning_curves, plot_points
from factory.build import spawnable
from factory.devices import git_commit, resolve_device
from factory.figures import markdown_table
from factory.files import atomic_write_text

from .options import STUDIES, VARIANTS

__all__ = ["STUDIES", "StudyConfig", "run_study", "run_robot", "study_report", "combined_report", "study_folders",
           "index_reports", "recipe_lines", "held_recipes", "variant_args"]


@dataclass(frozen=True)
class StudyConfig:
    """One study's settings. Everything but ``robots``, ``device``, ``workers``, ``jobs``,
    ``cuda_graph``, ``command``, ``progress`` and ``recipes`` decides its results and is recorded in
    ``<out>/study.json``: a rerun over the folder with other settings is refused (nothing finished is
    touched). ``recipes`` (``{variant: recipe}``, :func:`~training.trainer.recipe`) are what ``model``
    and ``ours`` train with: the folder's, recorded when it began (None: today's defaults)."""

    study: str
    samples: int = 100_000
    out: str | None = None
    robots: tuple[str, ...] | None = None
    steps: int | None = None
    max_minutes: float | None = None
    patience: int = 100
    epochs: int = 100_000
    hidden: tuple[int, ...] | None = None
    model: str = "paper"
    ours: str | None = None        # a model trained beside ``model`` for the time ``model`` took
    shard_size: int | None = None
    device: str = "auto"
    workers: int = 1               # CPU build processes per robot
    jobs: int = 1                  # robots built, trained and evaluated at once
    cuda_graph: bool = False       # training steps replayed from CUDA graphs where they can be (the same arithmetic)
    command: str = ""
    progress: bool = True
    recipes: dict | None = None

    def __post_init__(self):
        if self.study not in STUDIES:
            raise ValueError(f"Expected a study among {', '.join(STUDIES)}. Got {self.study!r}")
        for name in ("samples", "patience", "epochs", "workers", "jobs"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"Expected --{name} >= 1. Got {getattr(self, name)}")

        for what in ("model", "ours"):
            if getattr(self, what) is not None and getattr(self, what) not in VARIANTS:
                raise ValueError(f"Expected --{what} among {', '.join(VARIANTS)}. Got {getattr(self, what)!r}")
        unknown = [r for r in self.robots or () if r not in STUDIES[self.study]]
        if unknown:
            raise ValueError(f"Expected robots of the {self.study} study ({', '.join(STUDIES[self.study])}). "
                             f"Got {', '.join(unknown)}")
        if self.hidden is not None:
            object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        if self.robots is not None:
            object.__setattr__(self, "robots", tuple(self.robots))

    @property
    def root(self) -> Path:
        return Path(self.out or f"reports/{self.study}")

    def settings(self) -> dict:
        """What a resume must match (``study.json``)."""
        from factory.spec import GENERATOR

        keys = ("study", "samples", "steps", "max_minutes", "patience", "epochs", "model", "ours", "shard_size")
        return {**{k: getattr(self, k) for k in keys},
                "hidden": None if self.hidden is None else list(self.hidden), "generator": GENERATOR}

    def spec(self, robot: str):
        from factory.spec import BuildSpec, default_chunk_size

        shard = self.shard_size or max(1, min(1000, self.samples // 8 or 1))
        return BuildSpec(robot=robot, samples=self.samples, shard_size=shard,
                         chunk_size=default_chunk_size(shard), steps=self.steps)


def held_settings(path: Path, want: dict, what: str, accumulated=()) -> dict:
    """The settings a report folder recorded in ``path`` (``{}`` if it has none). A folder whose
    recorded value of any key, those it ``accumulated`` run by run aside, differs from ``want``'s
    is refused in one line naming each difference (``what``: the kind of folder); nothing in it
    is touched."""
    if not path.exists():
        return {}
    have = json.loads(path.read_text())
    keys = sorted((set(have) - set(accumulated)) | set(want))
    diff = [f"{k}: {have.get(k)!r} there vs {want.get(k)!r} asked" for k in keys if have.get(k) != want.get(k)]
    if diff:
        raise ValueError(f"{path.parent}: {what} made with other settings ({'; '.join(diff)}); rerun with its "
                         "settings or choose another --out")
    return have


def _check_settings(cfg: StudyConfig) -> dict:
    """Refuse a folder made with other settings; record them in a new one, with the recipes its
    models train with (a folder without them records today's). Returns the folder's recipes."""
    path, want = cfg.root / "study.json", cfg.settings()
    have = held_settings(path, want, "a study", accumulated=("recipes",))
    recipes = held_recipes(have.get("recipes"), [m for m in (cfg.model, cfg.ours) if m])
    if have.get("recipes") != recipes:
        cfg.root.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, json.dumps({**(have or want), "recipes": recipes}, indent=1) + "\n")
    return recipes


def held_recipes(recorded: dict | None, models) -> dict:
    """``{model: recipe}`` of ``models``: the recipe a study folder ``recorded`` for it, or today's
    (:func:`~training.trainer.recipe`) for one it has none of."""
    from .trainer import recipe

    return {m: (recorded or {}).get(m) or recipe(VARIANTS[m]) for m in models}


def variant_args(name: str, recipes: dict | None) -> dict:
    """The training arguments of variant ``name``: its :data:`VARIANTS` entry under its recipe in ``recipes``."""
    return {**VARIANTS[name], **(recipes or {}).get(name, {})}


def run_robot(cfg: StudyConfig, name: str) -> str:
    """Build, train and evaluate one robot of the study (each step skipped when finished)."""
    from .evaluate import evaluate
    from .trainer import TrainConfig, train

    root = cfg.root
    store, run, report = root / "data" / f"{name}.zarr", root / "runs" / name, root / name
    spec = cfg.spec(name)
    finished = (run / "summary.json").exists()
    # a robot trained and evaluated (by an earlier run, maybe on another machine whose
    # folders were copied here without data/) needs no store
    ours_done = cfg.ours is None or (root / f"{name}-{cfg.ours}" / "summary.json").exists()
    if not (finished and (report / "summary.json").exists() and ours_done):
        ensure_store(store, spec, device=cfg.device, workers=cfg.workers, progress=cfg.progress)
    if not finished:
        train(TrainConfig(dataset=str(store), out=str(run), device=cfg.device,
                          patience=cfg.patience, epochs=cfg.epochs, max_minutes=cfg.max_minutes,
                          hidden=cfg.hidden, resume=(run / "last.pt").exists(), save_every=10,
                          progress=cfg.progress, cuda_graph=cfg.cuda_graph, **variant_args(cfg.model, cfg.recipes)))
    if not (report / "summary.json").exists():
        evaluate(str(run), str(store), out=str(report), device=cfg.device, progress=cfg.progress)
        write_run_record(report, cfg.device, cfg.command or f"factory study {cfg.study}", cfg.jobs)
    if cfg.ours is not None:
        _run_ours(cfg, name, store)
    return name


def _run_ours(cfg: StudyConfig, name: str, store: Path) -> None:
    """``cfg.ours`` on the robot's store for as long as ``cfg.model`` trained there
    (``runs/<robot>-<ours>``, evaluated into ``<robot>-<ours>/``)."""
    from .evaluate import evaluate
    from .trainer import TrainConfig, train

    root = cfg.root
    run, report = root / "runs" / f"{name}-{cfg.ours}", root / f"{name}-{cfg.ours}"
    if not (run / "summary.json").exists():
        seconds = _read(root / "runs" / name / "summary.json")["seconds"]
        train(TrainConfig(dataset=str(store), out=str(run), device=cfg.device, patience=cfg.patience,
                          epochs=cfg.epochs, max_minutes=seconds / 60, hidden=cfg.hidden,
                          resume=(run / "last.pt").exists(), save_every=10, progress=cfg.progress,
                          cuda_graph=cfg.cuda_graph, **variant_args(cfg.ours, cfg.recipes)))
    if not (report / "summary.json").exists():
        evaluate(str(run), str(store), out=str(report), device=cfg.device, progress=cfg.progress)
        write_run_record(report, cfg.device, cfg.command or f"factory study {cfg.study}", cfg.jobs)


def ensure_store(store: Path, spec, *, device: str, workers: int = 1, progress: bool = True) -> None:
    """Build (or finish) the store a study needs; one made with other settings is refused."""
    from factory.build import build
    from factory.store import open_dataset

    have = open_dataset(str(store)) if store.exists() else None
    if have is not None and have.spec.content_key() != spec.content_key():
        raise ValueError(f"{store}: built with other settings than this study's; delete it "
                         "to rebuild")
    if not (have is not None and have.is_complete):
        build(spec, str(store), device=device, workers=workers, progress=progress)


def write_run_record(report: Path, device: str, command: str, jobs: int = 1) -> None:
    """``<report>/run.json``: the card, commit and command that produced an evaluation, and how
    many jobs shared the card then (a study's ``--jobs``)."""
    from .evaluate import device_name

    atomic_write_text(report / "run.json", json.dumps(
        {"card": device_name(device), "commit": git_commit(), "command": command, "jobs": jobs}, indent=1) + "\n")


def _run_robot_quiet(cfg: StudyConfig, name: str) -> str:
    import torch

    torch.set_num_threads(1)
    return run_robot(cfg, name)


def run_study(cfg: StudyConfig) -> dict:
    """Run (or resume) one study. Returns ``{robot: summary row}`` and writes the report.

    ``jobs > 1`` runs that many robots at once, each in its own process: op by op the paper's
    network at batch 100 leaves most of a GPU idle, but replayed from CUDA graphs one
    sawyer-sized training nearly fills it, and jobs sharing a card stretch the seconds each
    training reports (``--ours`` trains for those seconds)."""
    # jobs that spawn cannot start run one at a time here, and their records say so (jobs 1)
    cfg = replace(cfg, device=resolve_device(cfg.device), jobs=spawnable(cfg.jobs, "the study's robots one at a time"))
    cfg = replace(cfg, recipes=_check_settings(cfg))
    names = list(cfg.robots or STUDIES[cfg.study])
    (cfg.root / "data").mkdir(parents=True, exist_ok=True)
    # each robot of the folder evaluated earlier beside other jobs (asked for now or not), while the card is idle
    time_alone(cfg, list(dict.fromkeys([*STUDIES[cfg.study], *names])))
    if cfg.jobs == 1:
        for name in names:
            run_robot(cfg, name)
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        from tqdm import tqdm

        quiet = replace(cfg, progress=False)
        with ProcessPoolExecutor(min(cfg.jobs, len(names)), mp_context=mp.get_context("spawn")) as pool:
            futs = [pool.submit(_run_robot_quiet, quiet, n) for n in names]
            bar = tqdm(as_completed(futs), total=len(futs), unit="robot", desc=cfg.study,
                       disable=not cfg.progress)
            for f in bar:
                bar.set_postfix_str(f"{f.result()} done")
        time_alone(cfg, names)
    study_report(cfg.root)
    return {n: json.loads((cfg.root / n / "summary.json").read_text()) for n in names}


RETIMED = ("Prediction timed again alone on {card}, outside the study's jobs (`timing.json`: this network's "
           "architecture, fresh weights); the evaluation ran beside other jobs on a shared card.")


def time_alone(cfg: StudyConfig, names) -> None:
    """Time again each network evaluated beside other jobs (its ``run.json`` says ``jobs`` > 1: they
    shared the card), one at a time before the study's jobs start and once they are done, into
    ``<robot>/timing.json`` (what the reports show). The network is the robot's architecture under
    the study's model (and ours) with fresh weights, on which its timing does not depend, so robots
    evaluated on an earlier machine are timed too; one timed already is not timed again."""
    import torch

    from evaluation.report import retime_report
    from factory.pipeline import robot_for

    from .evaluate import device_and_cpu_timing, device_name
    from .models import build_model

    for name in names:
        spec, robot = cfg.spec(name), None
        for folder, variant in ((cfg.root / name, cfg.model), (cfg.root / f"{name}-{cfg.ours}", cfg.ours)):
            if variant is None or not (folder / "summary.json").exists() or _shared_jobs(folder) == 1:
                continue
            robot = robot or robot_for(spec, "cpu")  # loaded once for the model and ours
            torch.manual_seed(0)
            net = build_model(VARIANTS[variant]["model"], robot.dof, robot.grid.shape, cfg.hidden, spec)
            timing = device_and_cpu_timing(net.to(cfg.device).eval(), robot.dof, math.prod(robot.grid.shape),
                                           cfg.device)
            card = device_name(cfg.device)
            atomic_write_text(folder / "timing.json", json.dumps(
                {**timing, "card": card, "commit": git_commit(), "alone": True}, indent=1) + "\n")
            retime_report(folder, _evaluation(folder), RETIMED.format(card=card))


def _f1_against_size(rows: dict) -> str | None:
    names = list(rows)
    if len(names) < 3:
        return None
    size = np.array([math.prod(paper.TABLE_I[n][1]) for n in names])
    rho = stats.spearmanr(size, [rows[n]["best_f1_pct"] for n in names]).statistic
    return (f"- F1 against grid size (paper: F1 falls as resolution rises): Spearman rho = {rho:.2f} "
            f"over {len(names)} robots ({'agrees' if rho < 0 else 'does not agree'}).")


def _f1_against_usage(rows: dict) -> str | None:
    names = list(rows)
    usage = np.array([rows[n].get("space_usage_pct") or math.nan for n in names])
    if len(names) < 3 or not np.isfinite(usage).all():
        return None
    rho = stats.spearmanr(usage, [rows[n]["best_f1_pct"] for n in names]).statistic
    return (f"- F1 against space usage (paper: positively correlated in the base set): "
            f"Spearman rho = {rho:.2f} over {len(names)} robots ({'agrees' if rho > 0 else 'does not agree'}).")


def _within3(rows: dict) -> str:
    within3 = [np.nanmin([math.nan if rows[n].get(k) is None else rows[n][k]
                          for k in ("fp_within3_pct", "fn_within3_pct")]) for n in rows]
    return ("- Errors within 3 voxels of the true surface, the smaller of FP and FN (paper: almost all, "
            "except kuka80 and planar): " + ", ".join(f"{n} {w:.0f} %" for n, w in zip(rows, within3)) + ".")


DIFF_POINTS = 5.0  # a figure of ours this many points or more from the paper's is discussed

# The measured cause of a known difference, by (robot, figure); the report states the size of
# every difference from the rows, and this where it is known.
CAUSES = {
    ("mico", "space usage"): (
        "Most likely the paper's Mico is smaller than ours (Kinova m1n6s200 with its hand link): the "
        "same 100,000 samples under the voxel-centre rule, which moves the covered region's surface in "
        "by about half a voxel, cover {mico_center} % (docs/figures/31-space-usage-center-cpu.json), near "
        "the paper's figure; yet the paper's rule is not the centre rule, since ur3 and kuka10 under it "
        "cover {ur3_center} % and {kuka10_center} %, far below their Table I figures, which our overlap "
        "union matches within 4 points (docs/figures/30-space-usage-cpu.json)."),
}
CAUSE_FIGURES = {"mico_center": 35.4, "ur3_center": 27.0, "kuka10_center": 41.1}


def _paper_figures(name: str) -> dict:
    """The paper's space usage and best F1 (where its text gives one) of ``name``."""
    out = {"space usage": paper.TABLE_I[name][3]} if name in paper.TABLE_I else {}
    if name in paper.TEXT["f1"]:
        out["best F1"] = paper.TEXT["f1"][name][0]
    return out


_ENDED_BY = {"time budget": "its time budget", "epochs": "its epoch limit"}


def _f1_cause(name: str, rows: dict, training: dict, diff: float) -> str | None:
    """What the runs measured about a best-F1 difference: a training that did not end by early
    stop (the paper's did); else, where our space usage differs from the paper's, how much of
    the difference ``diff`` (points) the F1-against-space-usage line of the other robots of
    ``rows`` predicts."""
    t = training.get(name) or {}
    if t.get("stopped") in _ENDED_BY:
        theirs = paper.TABLE_II.get(name, (None,))[0]
        return (f"Its training ended by {_ENDED_BY[t['stopped']]} after {t.get('epochs')} epochs "
                f"({t.get('seconds', math.nan):.0f} s" + (f"; the paper's took {theirs} s" if theirs else "")
                + "), not by early stop: not yet the network's F1 on these data.")
    usage, theirs = rows[name].get("space_usage_pct"), paper.TABLE_I[name][3]
    others = [n for n, r in rows.items() if n != name
              and r.get("space_usage_pct") is not None and r.get("best_f1_pct") is not None]
    if usage is None or abs(usage - theirs) < DIFF_POINTS or len(others) < 3:
        return None
    slope = np.polyfit([rows[n]["space_usage_pct"] for n in others], [rows[n]["best_f1_pct"] for n in others], 1)[0]
    return (f"Our {name} covers {usage:.1f} % of its grid against the paper's {theirs} %; over the other "
            f"{len(others)} robots here F1 changes {slope:+.2f} points per point of space usage (least "
            f"squares), which accounts for {slope * (usage - theirs):+.1f} of the {diff:+.1f} points.")


def difference_lines(rows: dict, samples: dict | None = None, training: dict | None = None) -> list[str]:
    """One line per figure of ``rows`` (robot -> evaluation summary) at least
    :data:`DIFF_POINTS` from the paper's: by how much, and its measured cause where known
    (``samples``: robot -> samples of its store, a union of fewer than the paper's 100,000
    covers less of the workspace; ``training``: robot -> its training's summary, for a best F1:
    :func:`_f1_cause`)."""
    keys = {"space usage": "space_usage_pct", "best F1": "best_f1_pct"}
    samples, training = samples or {}, training or {}
    lines = []
    for name, r in rows.items():
        for what, theirs in _paper_figures(name).items():
            ours = r.get(keys[what])
            if ours is None or abs(ours - theirs) < DIFF_POINTS:
                continue
            n = samples.get(name) or 100_000
            few = what == "space usage" and n < 100_000 and (name, what) not in CAUSES
            measured = _f1_cause(name, rows, training, ours - theirs) if what == "best F1" else None
            cause = (f"Measured on {n:,} samples: a union of fewer than Table I's 100,000 covers less." if few
                     else measured or CAUSES.get((name, what), "Cause not measured.").format(**CAUSE_FIGURES))
            lines.append(f"- {name}: {what} {ours:.1f} % against the paper's {theirs} % "
                         f"({ours - theirs:+.1f} points). {cause}")
    return lines or [f"- None: every figure the paper gives is within {DIFF_POINTS:g} points of ours."]


def _trend_lines(study: str, rows: dict) -> list[str]:
    lines = [_f1_against_size(rows) if study == "resolution" else None, _f1_against_usage(rows),
             _within3(rows)]
    return [ln for ln in lines if ln]


def combined_report(dirs: list[str], out: str) -> Path:
    """One report over finished study folders (``factory study`` outputs): every robot they
    hold in Table I's order, the paper's three trends checked on the set each is about (F1
    against grid size on the resolution set, F1 against space usage on the base set, error
    distances on all), and two figures. A robot in several folders is taken from the first."""
    rows, source, samples, training, where = {}, {}, {}, {}, {}
    headers = []
    for d in map(Path, dirs):
        settings = _study_settings(d)
        headers.append((d, f"study {settings['study']}: " + _settings_line(settings)))
        for f in sorted(d.glob("*/summary.json")):
            name = f.parent.name
            if name in paper.TABLE_I and name not in rows:
                rows[name], source[name], samples[name] = _evaluation(f.parent), d.name, settings.get("samples")
                training[name], where[name] = _read(d / "runs" / name / "summary.json"), f.parent
    if not rows:
        raise ValueError(f"no robot summaries under {', '.join(dirs)}")
    rows = {n: rows[n] for n in paper.TABLE_I if n in rows}
    res = {n: r for n, r in rows.items() if n in paper.RESOLUTION_SET}
    base = {n: r for n, r in rows.items() if n in paper.BASE_SET}
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    figs = []
    if base:
        plot_points({n: (r["space_usage_pct"], r["best_f1_pct"]) for n, r in base.items()},
                    root / "f1_vs_space_usage.png", "space usage (%)", "best F1 (%)",
                    "base set: F1 against space usage",
                    paper_points={n: (paper.TABLE_I[n][3], f1) for n, (f1, _) in paper.TEXT["f1"].items()})
        figs.append("f1_vs_space_usage.png")
    if res:
        plot_points({n: (math.prod(paper.TABLE_I[n][1]), r["best_f1_pct"]) for n, r in res.items()},
                    root / "f1_vs_grid_size.png", "voxels in the grid", "best F1 (%)",
                    "resolution set: F1 against grid size", logx=True)
        figs.append("f1_vs_grid_size.png")
    missing = [n for n in paper.TABLE_I if n not in rows]
    lines = ["# Our trends against the paper's (both studies)", "",
             f"Written by `factory report {' '.join(map(str, dirs))} --out {out}` from:", ""]
    for d, head in headers:
        lines.append(f"- [`{d.name}`]({os.path.relpath(d / 'report.md', root)}): {head}")
    lines += ["", "## Every robot of Table I, ours beside the paper's", "",
              comparison_table([{**r, "robot": n} for n, r in rows.items()]), "",
              "Robots from: " + ", ".join(f"{n} ({source[n]})" for n in rows) + "."
              + (f" Missing: {', '.join(missing)}." if missing else ""), ""]
    lines += _shared_timing_line({n: where[n] for n in rows})
    for d in map(Path, dirs):
        mine = {n: r for n, r in rows.items() if source[n] == d.name}
        lines += _ours_lines(d, _study_settings(d), mine, os.path.relpath(d, root) + "/")
    lines += ["## The paper's trends on our numbers", ""]
    lines += [t for t in (_f1_against_size(res), _f1_against_usage(base), _within3(rows)) if t]
    lines += ["", f"## Where we differ from the paper by {DIFF_POINTS:g} points or more", ""]
    lines += difference_lines(rows, samples, training)
    lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in figs] + [""]
    path = root / "report.md"
    atomic_write_text(path, "\n".join(lines))
    atomic_write_text(root / "combined.json", json.dumps(
        {"dirs": [os.path.relpath(d, root) for d in map(Path, dirs)]}, indent=1) + "\n")
    return path


def combined_folders(root) -> list[tuple[list[str], str]]:
    """``(study folders, out)`` of every combined report under ``root``, from its
    ``combined.json``, as paths relative to here (what ``factory report`` was given)."""
    found = []
    for f in sorted(Path(root).glob("*/combined.json")):
        dirs = [os.path.relpath(os.path.normpath(f.parent / d)) for d in _read(f)["dirs"]]
        found.append((dirs, os.path.relpath(f.parent)))
    return found


def study_folders(root, study: str | None = None) -> list[str]:
    """The folders under ``root`` whose ``study.json`` names ``study`` (None: a robot-set
    study, the robots study first: a robot in both, kuka10, is reported from it)."""
    kinds = {p.parent: _read(p).get("study") for p in sorted(Path(root).glob("*/study.json"))}
    if study is not None:
        return [str(d) for d, k in kinds.items() if k == study]
    order = list(STUDIES)[::-1]  # robots, then resolution
    return [str(d) for d in sorted((d for d, k in kinds.items() if k in STUDIES), key=lambda d: order.index(kinds[d]))]


def _read(path: Path) -> dict:
    return json.loads(path.read_text()) if path.exists() else {}


def _shared_jobs(folder: Path) -> int:
    """How many jobs shared the card when the evaluation in ``folder`` timed its network (its
    ``run.json``), where those figures still stand; 1 once :func:`time_alone` timed it again alone
    (``timing.json``)."""
    return 1 if (folder / "timing.json").exists() else _read(folder / "run.json").get("jobs", 1)


def _shared_timing_line(folders: dict) -> list[str]:
    """A line naming the robots (``folders``: robot -> its evaluation folder) whose prediction
    figures were measured beside other jobs on the card (``run.json`` says ``jobs`` > 1) and not
    yet timed again alone (no ``timing.json``, :func:`time_alone`): they are not one network's
    latency. None such: no line."""
    shared = {n: j for n, f in folders.items() if (j := _shared_jobs(f)) > 1}
    if not shared:
        return []
    return [f"Prediction figures (1 pair ms, batched pairs/s) of {', '.join(shared)}: measured while other trainings "
            "shared the card (their study's --jobs " + "/".join(map(str, sorted(set(shared.values()))))
            + "), not one network's alone; the next `factory study` run over the folder times them again alone.", ""]


def _evaluation(folder: Path) -> dict:
    """An evaluation's summary, its prediction figures replaced by those of ``timing.json``
    (:func:`time_alone`) where the network was timed again alone on the card."""
    row = _read(folder / "summary.json")
    return {**row, **{k: v for k, v in _read(folder / "timing.json").items() if k in TIMING_KEYS}} if row else row


def _study_settings(folder: Path) -> dict:
    """A study folder's ``study.json``; a folder without one is refused."""
    settings = _read(folder / "study.json")
    if settings.get("study") not in STUDIES:
        raise ValueError(f"{folder}: not a study folder (no study.json); run 'factory study' first")
    return settings


def study_report(root) -> Path:
    """Write ``<root>/report.md`` and its figures from the folder alone: ``study.json`` (the
    settings), and per finished robot its evaluation (``<robot>/summary.json``,
    ``metrics.csv``, ``run.json``: card, commit, command) and training (``runs/<robot>/
    summary.json``). ``factory report`` calls it again to regenerate a committed study."""
    root = Path(root)
    settings = _study_settings(root)
    study = settings["study"]
    names = [n for n in STUDIES[study] if (root / n / "summary.json").exists()]
    rows = {n: _evaluation(root / n) for n in names}
    metrics = {}
    for n in names:
        m = np.genfromtxt(root / n / "metrics.csv", delimiter=",", names=True)
        metrics[n] = {k: m[k] for k in m.dtype.names}
    figs = _study_figures(study, root, metrics)
    missing = [n for n in STUDIES[study] if n not in rows]
    runs = {n: _read(root / n / "run.json") for n in names}
    commands = sorted({r["command"] for r in runs.values() if r.get("command")})
    lines = [f"# Study: {study}", "", _settings_line(settings), ""]
    lines += [f"Command: `{c}`  " for c in commands]
    lines += ([f"Not yet run: {', '.join(missing)}.", ""] if missing else [""])
    recipes = recipe_lines(settings.get("recipes") or {})
    lines += recipes + [""] if recipes else []
    lines += ["## Ours beside the paper (Tables I-III)", "", comparison_table(list(rows.values())), ""]
    lines += _shared_timing_line({n: root / n for n in rows})
    lines += _ours_lines(root, settings, rows)
    lines += ["## Training", ""]
    body = []
    training = {n: _read(root / "runs" / n / "summary.json") for n in rows}
    for n, r in rows.items():
        t, p2 = training[n], paper.TABLE_II.get(n, (None,))[0]
        rate = r.get("pairs_per_s_cuda", r.get("pairs_per_s_cpu"))
        commit, card = runs[n].get("commit", "-"), runs[n].get("card", "-")
        timed_on = _read(root / n / "timing.json").get("card", card)  # a network timed again alone: that card
        body.append([n, settings.get("model"), t.get("epochs"), t.get("best_epoch"), t.get("stopped"),
                     f"{t.get('seconds', math.nan):.0f} ({p2})", "-" if rate is None else f"{rate:,.0f}",
                     timed_on, card, runs[n].get("jobs", "-"), f"`{commit[:12]}{commit[40:]}`"])
    lines.append(markdown_table(body, ["robot", "model", "epochs", "best epoch", "stopped", "training s (paper)",
                                       "batched pairs/s", "prediction timed on", "card", "--jobs", "commit"],
                                "llrrlrrllrl"))
    lines += ["", "## The paper's trends on our numbers", ""] + _trend_lines(study, rows)
    lines += ["", f"## Where we differ from the paper by {DIFF_POINTS:g} points or more", ""]
    lines += difference_lines(rows, dict.fromkeys(rows, settings.get("samples")), training)
    lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in figs]
    lines += ["", "Per-robot reports: " + ", ".join(f"[{n}]({n}/report.md)" for n in rows), ""]
    path = root / "report.md"
    atomic_write_text(path, "\n".join(lines))
    return path


def _ours_lines(root: Path, settings: dict, rows: dict, link: str = "") -> list[str]:
    """The ``--ours`` model beside the study's on each robot's store, trained as long: a section
    with one row per robot where both are finished and a line naming those where only the
    study's model is (none without ``--ours``); ``link``: the study folder's path from the page."""
    ours, model = settings.get("ours"), settings.get("model")
    if not ours:
        return []
    body, missing = [], []
    for n, r in rows.items():
        o, t = _read(root / f"{n}-{ours}" / "summary.json"), _read(root / "runs" / f"{n}-{ours}" / "summary.json")
        if not (o and t):
            missing.append(n)
            continue
        fp, fn = o.get("fp_within1_pct"), o.get("fn_within1_pct")
        body.append([f"[{n}]({link}{n}-{ours}/report.md)", f"{r['best_f1_pct']:.1f} ({r['tau_best_f1']:.2f})",
                     f"{o['best_f1_pct']:.1f} ({o['tau_best_f1']:.2f})", f"{o['best_f1_pct'] - r['best_f1_pct']:+.1f}",
                     t["epochs"], t["stopped"], f"{t['seconds']:.0f}",
                     f"{'-' if fp is None else f'{fp:.0f}'}/{'-' if fn is None else f'{fn:.0f}'}"])
    if not (body or missing):
        return []
    head = [f"## {ours} beside {model}: the same store, trained as long as {model} trained", ""]
    if body:
        head += [markdown_table(body, ["robot", f"{model} best F1 % (tau)", f"{ours} best F1 % (tau)", "difference",
                                       f"{ours} epochs", "stopped", f"{ours} training s", "FP/FN within 1 voxel %"],
                                "lllrrlrl"), ""]
    if missing:  # the study's model finished there, ours not yet
        head += [f"{ours} not yet run beside {model} on: {', '.join(missing)}.", ""]
    return head


def recipe_lines(recipes: dict, untrained=()) -> list[str]:
    """A line per model of what it trains with (``recipes``: ``{model: recipe}``, as ``study.json``
    records them; ``untrained``: those that take no training step)."""
    return [f"- {m}: " + ("no training step: the model as built" if m in untrained else
                           ", ".join(f"{k} {v}" for k, v in r.items())) for m, r in recipes.items()]


def _settings_line(s: dict) -> str:
    steps = "Table II dt" if s.get("steps") is None else f"{s['steps']} steps"
    stop = (f"early stop after {s.get('patience')} epochs without a lower eval loss"
            + (f" or {s['max_minutes']} minutes" if s.get("max_minutes") else "")
            + f" (at most {s.get('epochs')} epochs)")
    return (f"{s.get('samples')} samples per robot ({steps}, generator revision {s.get('generator')}), "
            f"model {s.get('model')}" + (f" {s['hidden']}" if s.get("hidden") else "") + f", {stop}"
            + (f"; {s['ours']} beside it on the same store for as long." if s.get("ours") else "."))


def _study_figures(study: str, root: Path, metrics: dict) -> list[str]:
    if not metrics:
        return []
    which = "7" if study == "resolution" else "4"
    plot_curves(metrics, "accuracy", root / "accuracy.png", "accuracy (%)",
                f"accuracy against tau (Fig. {which})")
    which = "8" if study == "resolution" else "5"
    plot_curves(metrics, "f1", root / "f1.png", "F1 (%)", f"F1 against tau (Fig. {which})")
    figs = ["accuracy.png", "f1.png"]
    logs = {n: np.genfromtxt(root / "runs" / n / "log.csv", delimiter=",", names=True) for n in metrics
            if (root / "runs" / n / "log.csv").exists()}
    if logs:
        plot_learning_curves({n: (np.atleast_1d(g["epoch"]), np.atleast_1d(g["eval_loss"])) for n, g in logs.items()},
                             root / "eval_loss.png", "evaluation loss against epochs (Fig. 3); dot: the epoch kept")
        figs.insert(0, "eval_loss.png")
    for n in ("pr", "mico"):
        if n in metrics:
            plot_fp_fn(metrics[n], root / f"fp_fn_{n}.png", f"{n}: FP / FN (Fig. 6)")
            figs.append(f"fp_fn_{n}.png")
    return figs


_MAIN = ("report.md", "README.md", "comparison.md")  # a report folder's page, in this order


def index_reports(root="reports") -> Path:
    """``<root>/README.md``: every report folder under ``root`` with its page's title."""
    root = Path(root)
    lines = ["# Reports", "", "Written by `factory report`; each folder's page names its card, commit and "
             "command.", ""]
    body = []
    for d in sorted(p for p in root.iterdir() if p.is_dir()):
        page = next((d / m for m in _MAIN if (d / m).exists()), None)
        if page is None:
            continue
        title = next((ln.lstrip("# ").strip() for ln in page.read_text().splitlines() if ln.startswith("#")), d.name)
        body.append([f"[{d.name}]({d.name}/{page.name})", title])
    lines.append(markdown_table(body, ["report", "what"]))
    path = root / "README.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path
