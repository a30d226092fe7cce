"""``factory train``: the training subcommand, registered with the ``factory`` command as a
plugin (entry point group ``swept_factory.commands``), so that ``factory`` never imports
``training``."""

from __future__ import annotations

import json

__all__ = ["register"]


def _cmd_train(a):
    from .options import VARIANTS
    from .trainer import TrainConfig, train

    recipe = VARIANTS[a.recipe] if a.recipe else {}
    given = {k: getattr(a, k) for k in ("loss", "batch", "lr", "optimizer", "weight_decay", "schedule",
                                        "warmup", "decay_epochs", "amp", "poses", "boxes_per_link", "queries",
                                        "near_surface", "epochs", "eval_rows")
             if getattr(a, k) is not None}
    model = a.model or recipe.get("model", "paper")
    name = a.model or a.recipe or model  # the default folder: runs/<store>-<model, or the recipe's name>
    cfg = TrainConfig(dataset=a.dataset, out=a.out or f"runs/{_stem(a.dataset)}-{name}",
                      patience=a.patience, seed=a.seed, device=a.device, workers=a.workers,
                      in_memory=a.in_memory, max_minutes=a.max_minutes,
                      pos_weight=a.pos_weight, hidden=a.hidden, save_every=a.save_every, resume=a.resume,
                      overwrite=a.overwrite, progress=not a.no_progress, tf32=not a.no_tf32, cuda_graph=a.cuda_graph,
                      compile=a.compile, **{**recipe, **given, "model": model})
    summary = train(cfg)
    if summary["rank"] == 0:
        print(json.dumps(summary, indent=2))


def _stem(path: str) -> str:
    from pathlib import PurePath

    name = PurePath(str(path).rstrip("/")).name
    return name[:-5] if name.endswith(".zarr") else name


def _cmd_evaluate(a):
    from .evaluate import evaluate

    row = evaluate(a.checkpoint, a.dataset, out=a.out, device=a.device, batch=a.batch,
                   distance_samples=a.distance_samples, timing=not a.no_timing,
                   fn_max=a.fn_max, obstacles=a.obstacles, obstacle_seed=a.obstacle_seed,
                   progress=not a.no_progress)
    print(f"{row['report']}/report.md: best F1 {row['best_f1_pct']:.2f} % at tau "
          f"{row['tau_best_f1']:.2f}, tau_c {row['tau_c']:.3f}")


def _cmd_study(a):
    from factory.devices import command_line

    from .study import StudyConfig, run_study

    command = command_line()
    if a.study == "data":
        return _cmd_data_scale(a, command)
    if a.sizes or a.models or a.eval_samples:
        raise ValueError("--sizes, --models and --eval-samples belong to 'factory study data'")
    run_study(StudyConfig(a.study, samples=a.samples, out=a.out, device=a.device, robots=a.robot,
                          steps=a.steps, max_minutes=a.max_minutes, patience=a.patience,
                          epochs=a.epochs, hidden=a.hidden, model=a.model, ours=a.ours, workers=a.workers,
                          jobs=a.jobs, cuda_graph=a.cuda_graph, command=command, progress=not a.no_progress))
    print(f"{a.out or 'reports/' + a.study}/report.md")


def _cmd_data_scale(a, command: str) -> None:
    from .datascale import DataScaleConfig, run_data_scale

    if not a.robot or len(a.robot) != 1:
        raise ValueError("factory study data takes one --robot (e.g. --robot sawyer)")
    opts = {k: v for k, v in (("sizes", a.sizes), ("models", a.models), ("max_minutes", a.max_minutes),
                              ("eval_samples", a.eval_samples)) if v is not None}
    print(run_data_scale(DataScaleConfig(a.robot[0], out=a.out, device=a.device, patience=a.patience,
                                         steps=a.steps, hidden=a.hidden, command=command,
                                         progress=not a.no_progress, **opts)))


def _cmd_report(a):
    from pathlib import Path

    from factory.figures import render_docs

    from .compare import compare_report
    from .datascale import data_scale_report
    from .study import combined_folders, combined_report, index_reports, study_folders, study_report

    dirs = a.dirs or study_folders("reports")
    data = [] if a.dirs else study_folders("reports", "data")
    compared = [] if a.dirs else sorted(f.parent for f in Path("reports").glob("*/compare.json"))
    if not dirs and not data and not compared and not Path("docs/figures").is_dir():
        raise ValueError("no report folders under reports/ (with a study.json or compare.json) and "
                         "no docs/figures/; name the study folders")
    for d in dirs:
        print(study_report(d))
    # named folders: one combined report over them; none named: every combined report again
    for over, out in [(a.dirs, a.out)] if a.dirs else combined_folders("reports"):
        print(combined_report(over, out))
    if not a.dirs:  # every committed report: also the data-scale studies, figures and the index
        for d in data:
            print(data_scale_report(d))
        for d in compared:
            print(compare_report(d))
        if Path("docs/figures").is_dir():
            print(render_docs("docs"))
        print(index_reports("reports"))


def register(sub) -> None:
    """Add ``train``, ``evaluate``, ``compare``, ``study`` and ``report`` to the ``factory`` subcommands, and
    ``--train STORE`` (training and prediction rates) to ``factory bench``."""
    for add in (_add_train, _add_evaluate, _add_compare, _add_study, _add_report, _extend_bench):
        add(sub)


def _extend_bench(sub) -> None:
    from .options import COMPILERS, MODELS

    b = sub.choices.get("bench")
    if b is None:
        return
    g = b.add_argument_group("training and prediction")
    g.add_argument("--train", metavar="STORE",
                   help="time a training step, the data paths (device split, Zarr stream) and "
                        "prediction on this store, on the first --device (kernel rates too only "
                        "when --robot is given)")
    g.add_argument("--model", choices=MODELS, default="paper",
                   help="with --train: the model, trained by its recipe (default: paper)")
    g.add_argument("--batch", type=int, default=None,
                   help="with --train: batch size (default: the model's recipe's, paper 100, fc 1024)")
    g.add_argument("--loader-workers", type=int, default=4,
                   help="with --train: DataLoader workers of the streamed path (default: 4)")
    g.add_argument("--steps", type=int, default=200,
                   help="with --train: training steps timed, after 10 warm-up steps (default: 200)")
    g.add_argument("--compile", nargs="?", const="inductor", default="off", choices=COMPILERS,
                   help="with --train: also the step with its forward through torch.compile "
                        "(inductor unless named), beside the op-by-op one")
    kernels = b.get_default("func")
    b.set_defaults(func=lambda a: _cmd_bench(a, kernels))


def _cmd_bench(a, kernels) -> None:
    if not a.train or a.robot:
        kernels(a)
    if not a.train:
        return
    import json
    from pathlib import Path

    from factory.figures import write_figures

    from .bench import training_rows, training_table

    rows = training_rows(a.train, (a.device or ["auto"])[0], model=a.model, batch=a.batch,
                         workers=a.loader_workers, steps=a.steps, compile=a.compile)
    print(training_table(rows))
    if a.json:  # beside the kernel rows this run wrote, if any
        earlier = json.loads(Path(a.json).read_text())["rows"] if a.robot else []
        write_figures(a.json, earlier + rows)


def _add_train(sub) -> None:
    from .options import AMPS, LOSSES, MODELS, OPTIMIZERS, SCHEDULES
    from .options import VARIANTS as RECIPES

    t = sub.add_parser(
        "train", help="train a swept-volume predictor on a store (the paper's network by default)",
        description="Train on DATASET's train split, evaluate on its eval split every epoch, stop "
                    "after --patience epochs without improvement and keep the best parameters. "
                    "Defaults are the paper's (Sec. IV-C). Under torchrun it trains with DDP.")
    t.add_argument("dataset", help="a store written by factory build")
    t.add_argument("--out", help="run folder (default runs/<store>-<model>)")
    t.add_argument("--model", choices=MODELS, default=None,
                   help="default: paper, or the --recipe's. paper: FC [500,1000,2000,4000] (deconv decoder for "
                        "80^3); fc: the same widths with logits (ours; train it with --recipe fc); kin: fc fed also "
                        "the motion's link keypoints by the robot's FK (--recipe kin); box: kin carving the links' "
                        "bounding-box sweep, which holds the true volume (--recipe box); implicit: per voxel centre, "
                        "the rule 'some link's mesh passes within a threshold of it' corrected by an MLP of kin's "
                        "code and the links' distances, any grid (--recipe implicit; --recipe rule: the rule "
                        "untrained); conv: a 3D transposed-convolution decoder")
    t.add_argument("--recipe", choices=RECIPES, default=None,
                   help="a model's training recipe (loss, batch, optimizer, schedule, autocast) as one name; flags "
                        "given as well win (fc: BCE, batch 1024, AdamW 1e-3 wd 0.01, 100 warm-up steps, cosine to "
                        "zero at the budget, bf16)")
    t.add_argument("--loss", choices=LOSSES, default=None, help="default mse for paper, bce_dice for conv, else "
                   "bce; conservative = BCE with --pos-weight on occupied voxels (few false negatives)")
    t.add_argument("--epochs", type=int, default=None,
                   help="upper bound on epochs (default: 100000; early stop or --max-minutes end runs first); "
                        "0 (--recipe rule's): no step, the model as built is saved and scored")
    t.add_argument("--patience", type=int, default=100,
                   help="early stop after this many epochs without a lower eval loss (default: 100, the paper's)")
    t.add_argument("--batch", type=int, default=None, help="default: 100, the paper's")
    t.add_argument("--lr", type=float, default=None, help="default: 1e-4, the paper's")
    t.add_argument("--optimizer", choices=OPTIMIZERS, default=None, help="default: adam, the paper's")
    t.add_argument("--weight-decay", type=float, default=None, help="adamw's (default: 0)")
    t.add_argument("--schedule", choices=SCHEDULES, default=None,
                   help="learning rate: constant (default) or cosine to zero at --decay-epochs "
                        "or --max-minutes, whichever is sooner")
    t.add_argument("--warmup", type=int, default=None, help="linear warm-up steps (default: 0)")
    t.add_argument("--decay-epochs", type=int, default=None,
                   help="cosine: the epochs it decays over (default: --epochs; --max-minutes if sooner)")
    t.add_argument("--amp", choices=AMPS, default=None,
                   help="bf16: forward and loss under bfloat16 autocast (default: off)")
    t.add_argument("--seed", type=int, default=0, help="initial weights and batch order (default: 0)")
    t.add_argument("--max-minutes", type=float, default=None,
                   help="wall-clock budget: no step starts after it, then the epoch is scored (under "
                        "torchrun: stops after the epoch that passes it; default: none)")
    t.add_argument("--pos-weight", type=float, default=20.0,
                   help="--loss conservative: weight of occupied voxels (default: 20)")
    _add_model_shape(t)
    _add_device(t)
    t.add_argument("--save-every", type=int, default=1, help="write last.pt every N epochs (default: 1)")
    t.add_argument("--resume", action="store_true", help="continue the run in --out")
    t.add_argument("--overwrite", action="store_true", help="replace the run in --out")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    t.set_defaults(func=_cmd_train)


def _add_device(t) -> None:
    """``factory train``'s options of where it runs and how fast."""
    from .options import COMPILERS

    g = t.add_argument_group("device and speed")
    g.add_argument("--device", default="auto", help="auto, cpu or cuda[:N] (default: auto, a GPU if present)")
    g.add_argument("--workers", type=int, default=0, help="DataLoader workers when streaming (default: 0)")
    g.add_argument("--in-memory", choices=("auto", "yes", "no"), default="auto",
                   help="load the packed split onto the device once (auto: when it fits)")
    g.add_argument("--no-tf32", action="store_true",
                   help="CUDA: strict FP32 matmuls (default: TF32 tensor cores, as torch allows)")
    g.add_argument("--cuda-graph", action="store_true",
                   help="CUDA: replay each full-size step from a CUDA graph (one launch a step instead of "
                        "each kernel's; the same arithmetic). Needs a constant learning rate and a model "
                        "that answers every voxel (not implicit); otherwise the steps run op by op and a "
                        "line says why")
    g.add_argument("--compile", nargs="?", const="inductor", default="off", choices=COMPILERS,
                   help="the training forward through torch.compile: inductor (the default of a bare "
                        "--compile) fuses its kernels, a first step slower by the compilation and an "
                        "arithmetic not op by op's, so a resume must match it; eager traces without "
                        "compiling (op by op's arithmetic: a check of the tracing). Evaluation and "
                        "prediction stay op by op")


def _add_model_shape(t) -> None:
    """The options that shape the model itself (recorded in its checkpoint)."""
    t.add_argument("--hidden", type=int, nargs="+", default=None, help="FC widths (default: the model's)")
    t.add_argument("--poses", type=int, default=None,
                   help="kin, box, implicit: poses per motion whose link keypoints it takes (default: 17)")
    t.add_argument("--boxes-per-link", type=int, default=None,
                   help="box: boxes per link in its sweep, slabs of the link's box shrunk to its surface "
                        "(default: 4; more: tighter, slower)")
    t.add_argument("--queries", type=int, default=None,
                   help="implicit: voxels a training step asks of each sample (default: 512)")
    t.add_argument("--eval-rows", type=int, default=None,
                   help="rows of the eval split whose loss each epoch takes (early stop, the best epoch): its "
                        "first N (default: 10000, the paper's 100k stores' whole split; 0: all of it); "
                        "factory evaluate scores the whole split")
    t.add_argument("--near-surface", type=float, default=None,
                   help="implicit: the fraction of those drawn within a voxel of the sample's surface, "
                        "the rest uniform over the grid (default: 0.5)")


def _add_evaluate(sub) -> None:
    e = sub.add_parser(
        "evaluate", help="metrics, tables and figures of a trained model (the paper's Sec. V)",
        description="Predict DATASET's eval split (default: the store the checkpoint was trained "
                    "on) and write a report folder: accuracy/F1/FP/FN against tau, tau_c, error "
                    "distances, timing, and the paper's numbers beside ours.")
    e.add_argument("checkpoint", help="a run folder (its best.pt) or a .pt file")
    e.add_argument("dataset", nargs="?", help="a store (default: the training store)")
    e.add_argument("--out", help="report folder (default <run>/eval)")
    e.add_argument("--device", default="auto", help="auto, cpu or cuda[:N] (default: auto)")
    e.add_argument("--batch", type=int, default=256, help="prediction batch (default: 256)")
    e.add_argument("--distance-samples", type=int, default=None,
                   help="error distances from the first N eval samples (default all)")
    e.add_argument("--fn-max", type=float, default=0.001,
                   help="conservative operating point: FN at most this fraction of the volume "
                        "(default: 0.001)")
    e.add_argument("--obstacles", type=int, default=64,
                   help="seeded obstacle sets (half boxes, half point clusters) each eval pair is "
                        "queried against: missed collisions and false alarms (default: 64; 0: skip)")
    e.add_argument("--obstacle-seed", type=int, default=0, help="which obstacle sets (default: 0)")
    e.add_argument("--no-timing", action="store_true", help="skip the prediction timing")
    e.add_argument("--no-progress", action="store_true", help="no progress bar")
    e.set_defaults(func=_cmd_evaluate)


def _add_compare(sub) -> None:
    from .options import VARIANTS

    c = sub.add_parser(
        "compare", help="the paper's network and ours on one store, the same training budget each",
        description="Train each --variant (a model and its recipe) for --minutes on STORE, evaluate "
                    "each on its eval split and write comparison.md (one row per model) into --out. "
                    "Finished variants are kept, so rerunning adds the missing ones.")
    c.add_argument("store", help="a store written by factory build")
    c.add_argument("--minutes", type=float, default=5.0, help="training budget per model (default: 5)")
    c.add_argument("--out", default="reports/compare", help="report folder (default: reports/compare)")
    c.add_argument("--variant", action="append", choices=list(VARIANTS),
                   help="repeat; default: all of them")
    c.add_argument("--patience", type=int, default=100, help="early stop (default: 100, the paper's)")
    c.add_argument("--device", default="auto", help="auto, cpu or cuda[:N] (default: auto)")
    c.add_argument("--hidden", type=int, nargs="+", default=None, help="FC widths (default: the models')")
    c.add_argument("--also", action="append", default=[], metavar="STORE",
                   help="repeat; score every model also on this store's eval split: another grid of the robot's "
                        "workspace (center stores; implicit asked for its voxels, the others' voxels repeated "
                        "onto a grid r times finer), a column of comparison.md")
    c.add_argument("--no-progress", action="store_true", help="no progress bars")
    c.set_defaults(func=_cmd_compare)


def _cmd_compare(a):
    from .compare import compare
    from .options import VARIANTS

    print(compare(a.store, a.minutes, a.out, a.device, patience=a.patience,
                  variants=tuple(a.variant or VARIANTS), hidden=a.hidden, progress=not a.no_progress,
                  also=tuple(a.also)))


def _add_study(sub) -> None:
    from .options import MODELS, STUDIES, VARIANTS

    s = sub.add_parser(
        "study", help="build, train and evaluate a robot set (resolution, robots) or one robot "
                      "against training-set size (data)",
        description="resolution: kuka10, kuka15, kuka20, kuka25, kuka30, kuka80 (Figs 7/8, Table "
                    "III rows); robots: the base set (Tables I-III, Figs 4-6); data: one --robot, "
                    "F1 against --sizes for --models on one fixed eval set (the store's first "
                    "--eval-samples rows, the same for any size, so sizes and models can be added by "
                    "later runs), each run given --max-minutes (default 10). Finished steps are "
                    "skipped, so rerunning resumes; a rerun with other settings is refused.")
    s.add_argument("study", choices=[*STUDIES, "data"])
    s.add_argument("--samples", type=int, default=100_000, help="samples per robot (paper: 100000)")
    s.add_argument("--out", help="report folder (default reports/<study>)")
    s.add_argument("--robot", action="append", help="only these robots (repeat)")
    s.add_argument("--device", default="auto", help="auto, cpu or cuda[:N] (default: auto)")
    s.add_argument("--model", choices=MODELS, default="paper",
                   help="robot sets: the model, trained by its recipe (default: paper)")
    s.add_argument("--ours", choices=MODELS, default=None,
                   help="robot sets: also train this model (by its recipe) on each robot's store for "
                        "as long as --model trained there, and report it beside (default: none)")
    s.add_argument("--steps", type=int, default=None, help="interpolation steps (default: Table II dt)")
    s.add_argument("--max-minutes", type=float, default=None,
                   help="training budget per robot (default: none; data: 10)")
    s.add_argument("--patience", type=int, default=100, help="early stop (default: 100, the paper's)")
    s.add_argument("--epochs", type=int, default=100_000, help="upper bound on epochs (default: 100000)")
    s.add_argument("--hidden", type=int, nargs="+", default=None, help="FC widths (default: the model's)")
    s.add_argument("--workers", type=int, default=1, help="CPU build processes per robot (default: 1)")
    s.add_argument("--jobs", type=int, default=1,
                   help="robots built, trained and evaluated at once, each in its own process; on one GPU "
                        "several paper networks op by op train faster together (default: 1)")
    s.add_argument("--cuda-graph", action="store_true",
                   help="robot sets, CUDA: replay each training step from a CUDA graph where the recipe allows "
                        "(factory train --cuda-graph; the same arithmetic, so not a setting a resume must match)")
    s.add_argument("--sizes", type=int, nargs="+", default=None,
                   help="data: training-set sizes (default 10000 100000 1000000)")
    s.add_argument("--models", nargs="+", choices=list(VARIANTS), default=None,
                   help="data: the models compared, each with its recipe (default: paper fc; rule: implicit's "
                        "geometry rule untrained, the same at every size)")
    s.add_argument("--eval-samples", type=int, default=None,
                   help="data: the fixed eval set every run is scored on (default 10000)")
    s.add_argument("--no-progress", action="store_true", help="no progress bars")
    s.set_defaults(func=_cmd_study)


def _add_report(sub) -> None:
    r = sub.add_parser(
        "report", help="write every report again from its folder (studies, comparisons, the "
                       "combined one, docs/figures.md)",
        description="Regenerates each 'factory study' folder's report.md and figures from what the "
                    "folder holds (study.json, per-robot summaries), then joins them: Table I-III "
                    "rows of every robot, F1 against grid size (resolution set) and against space "
                    "usage (base set), error distances, with figures. A robot in several folders "
                    "is taken from the first.")
    r.add_argument("dirs", nargs="*", help="study folders (default: every folder under reports/ "
                                           "with a study.json, every combined report there "
                                           "(its combined.json names its folders), "
                                           "docs/figures.md and reports/README.md)")
    r.add_argument("--out", default="reports/combined", help="report folder (default reports/combined)")
    r.set_defaults(func=_cmd_report)
