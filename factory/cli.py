"""The ``factory`` command.

    factory build --robot sawyer --samples 100000          # datasets/sawyer.zarr
    factory robots                                          # the presets
    factory info datasets/sawyer.zarr
    factory verify datasets/sawyer.zarr --recompute 16
    factory bench --robot sawyer --device cuda
    factory show datasets/sawyer.zarr --index 7 --out sv.png
    factory export datasets/sawyer.zarr --index 7 --out sv.stl

Errors reach the user as one line on stderr and a non-zero exit, never a traceback
(set FACTORY_DEBUG=1 to see one).
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys

__all__ = ["main"]


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows an option's default where it has a real one (not None or off) and its help
    does not already say it."""

    def _get_help_string(self, action):
        d = action.default
        if d is None or d is False or d is argparse.SUPPRESS or "default" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)


def _add_build(sub):
    p = sub.add_parser(
        "build", help="sample configuration pairs and write their swept volumes to a store",
        description="Build (or resume) a sharded Zarr v3 swept-volume dataset. Sample i depends "
                    "only on (--seed, i): the same command gives the same data on any shard "
                    "size or worker count. Rerunning a stopped build resumes it. Under "
                    "'torchrun --nproc-per-node N -m factory build ...' each rank (one GPU each) "
                    "owns whole shards and the store is the same as from one process.",
        formatter_class=HelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--robot", help="a preset (see 'factory robots')")
    src.add_argument("--urdf", help="a URDF file (needs --base, --tip, --grid, --voxel)")
    p.add_argument("--base", help="base link of --urdf")
    p.add_argument("--tip", action="append", help="tip link of --urdf (repeat for branches)")
    p.add_argument("--grid", type=int, nargs=3, metavar=("X", "Y", "Z"), help="grid shape")
    p.add_argument("--voxel", type=float, help="voxel width in metres")
    p.add_argument("--origin", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="grid lower corner of --urdf in metres (default: the grid centred on the base)")
    p.add_argument("--samples", type=int, required=True, help="number of configuration pairs")
    p.add_argument("--out", help="store path or fsspec URL (default datasets/<robot>.zarr)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    p.add_argument("--seed", type=int, default=0, help="sample i is drawn from (seed, i)")
    p.add_argument("--shard-size", type=int, default=1000, help="samples per shard (work unit)")
    p.add_argument("--chunk-size", type=int, default=None,
                   help="samples per chunk, the read unit; it divides the shard size "
                        "(default: the largest divisor of --shard-size up to 100)")
    t = p.add_mutually_exclusive_group()
    t.add_argument("--dt", type=float, help="interpolation step on t in [0, 1] (default: Table II)")
    t.add_argument("--steps", type=int, help="number of poses, both ends included")
    p.add_argument("--certified", action="store_true",
                   help="dilate each step by half the motion bound: contains the continuous sweep")
    p.add_argument("--semantics", choices=("overlap", "center"), default="overlap",
                   help="overlap: voxel cell meets the robot; center: voxel centre inside it")
    p.add_argument("--geometry", choices=("visual", "collision"), default="visual",
                   help="which URDF elements make the robot's solid")
    p.add_argument("--workers", type=int, default=1,
                   help="CPU processes, each computing whole shards (one per core is the fastest)")
    p.add_argument("--writers", type=int, default=None,
                   help="processes writing a GPU build's shards (default: up to 8, leaving two cores; "
                        "0: threads of the builder, the CPU build's default)")
    p.add_argument("--eval-fraction", type=float, default=0.1, help="last fraction for evaluation")
    p.add_argument("--overwrite", action="store_true", help="replace a store with another spec")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_cmd_build)


def _spec_from_args(a):
    from .spec import BuildSpec, default_chunk_size

    urdf = None
    name = a.robot
    if a.urdf:
        missing = [f"--{n}" for n in ("base", "tip", "grid", "voxel") if not getattr(a, n)]
        if missing:
            raise ValueError(f"--urdf needs {', '.join(missing)}")
        urdf = {"path": os.path.abspath(a.urdf), "base": a.base, "tip": list(a.tip),
                "shape": list(a.grid), "voxel": a.voxel,
                "origin": list(a.origin) if a.origin else None}
        name = os.path.splitext(os.path.basename(a.urdf))[0]
    else:
        from robots import PRESETS

        given = [f"--{n}" for n in ("base", "tip", "grid", "voxel", "origin") if getattr(a, n, None) is not None]
        if given:
            raise ValueError(f"{', '.join(given)} apply to --urdf only: a preset has its Table I grid "
                             "(see 'factory robots')")
        if a.robot not in PRESETS:
            raise ValueError(f"unknown robot {a.robot!r}; presets: {', '.join(PRESETS)}")
    return BuildSpec(robot=name, samples=a.samples, seed=a.seed, shard_size=a.shard_size,
                     chunk_size=a.chunk_size or default_chunk_size(a.shard_size), dt=a.dt, steps=a.steps,
                     certified=a.certified, semantics=a.semantics, geometry=a.geometry,
                     eval_fraction=a.eval_fraction, urdf=urdf)


def _cmd_build(a):
    if a.workers == 1 and int(os.environ.get("WORLD_SIZE", "1")) == 1:
        import kernels  # the kernels compile while torch loads (build() would start later)

        kernels.preload(a.device)
    from .build import build

    spec = _spec_from_args(a)
    out = a.out or os.path.join("datasets", f"{spec.robot}.zarr")
    argv = [x for x in sys.argv[1:] if x != "--overwrite"]
    hint = "factory " + " ".join(shlex.quote(x) for x in argv)
    ds = build(spec, out, device=a.device, workers=a.workers, writers=a.writers, overwrite=a.overwrite,
               progress=not a.no_progress, resume_hint=hint)
    if int(os.environ.get("RANK", "0")) == 0:  # under torchrun, rank 0 reports
        _print_info(ds)


def _cmd_robots(a):
    from robots import PRESETS, TABLE_I_DOF

    print(f"{'robot':8} {'dof':>3}  {'grid':12} {'voxel':>6} {'dt':>6}  source")
    for name, s in PRESETS.items():
        dof = TABLE_I_DOF[name]
        grid = "x".join(map(str, s.grid.shape))
        src = s.source.get("package", "")
        src = f"{src} {s.source.get('version', '')}".strip()
        print(f"{name:8} {dof!s:>3}  {grid:12} {s.grid.voxel:>6} {s.dt:>6}  {src}")


def _print_info(ds):
    import numpy as np

    spec, attrs = ds.spec, ds.attrs
    rec = ds.records()
    done = ds.complete_shards()
    n_done = sum(rec[k]["stop"] - rec[k]["start"] for k in done)
    secs = np.array([rec[k]["per_sample_seconds"] for k in done]) if done else np.array([])
    r = ds.robot
    print(f"{ds.path}: robot {spec.robot} ({r.dof} DOF), grid {'x'.join(map(str, r.shape))} "
          f"at {r.voxel} m, {r.steps} steps, {spec.semantics}"
          f"{', certified' if spec.certified else ''}, {spec.geometry} geometry, seed {spec.seed}")
    print(f"  progress: {len(done)}/{spec.num_shards} shards, {n_done}/{spec.samples} samples")
    if len(secs):
        print(f"  generation: {secs.mean() * 1e3:.3f} ms/sample ({1 / secs.mean():.1f} samples/s "
              f"per writer) on {rec[done[0]]['device']}")
    paper = r.space_usage_paper
    paper_s = f" (paper: {paper} %)" if paper is not None else ""
    print(f"  space usage: {ds.space_usage():.1f} % of the grid{paper_s}")
    tr, ev = attrs["split"]["train"], attrs["split"]["eval"]
    print(f"  split: train [{tr[0]}, {tr[1]}), eval [{ev[0]}, {ev[1]})")


def _cmd_info(a):
    from .store import open_dataset

    _print_info(open_dataset(a.path))


def _cmd_verify(a):
    from .verify import verify

    bad = verify(a.path, recompute=a.recompute, device=a.device, seed=a.seed)
    if bad:
        raise SystemExit(1)


def _cmd_bench(a):
    from .bench import (
        bench,
        box_sweep_rows,
        box_sweep_table,
        dt_table,
        revision_diff,
        revision_table,
        space_usage_rows,
        space_usage_table,
    )
    from .figures import write_figures

    if a.revision_diff:
        from robots import PRESETS

        rows = revision_diff(a.revision_diff, a.robot or list(PRESETS), a.samples or 256)
        print(revision_table(rows))
        if a.json:
            write_figures(a.json, rows)
        return
    if a.dt_study or a.space_usage or a.box_sweep:
        from robots import PRESETS

        names, device = a.robot or list(PRESETS), (a.device or ["auto"])[0]
        n = a.samples or 256
        if a.box_sweep:
            per_link = a.boxes_per_link or [1]
            if min(per_link) < 1:
                raise ValueError(f"Expected --boxes-per-link counts >= 1. Got {per_link}")
            rows = box_sweep_rows(names, device, n, per_link)
            print(box_sweep_table(rows))
            if a.json:
                write_figures(a.json, rows)
        if a.space_usage:
            rows = space_usage_rows(names, device, n, a.semantics)
            print(space_usage_table(rows))
            if a.json:
                write_figures(a.json, rows)
        if a.dt_study:
            print(dt_table(names, device, n))
        return
    bench(a.robot, devices=a.device, samples=a.samples, naive=a.naive, out=a.out, workers=a.workers,
          layout=a.layout, end_to_end=a.end_to_end, cold_start=a.cold_start, json_path=a.json)


def _cmd_show(a):
    from .show import show

    print(show(a.path, a.index, a.out, robot=not a.no_robot))


def _cmd_export(a):
    from .show import export

    print(export(a.path, a.index, a.out))


def _build_parser():
    p = argparse.ArgumentParser(
        prog="factory", description="Robot swept-volume datasets at GPU speed.")
    p.add_argument("-v", "--verbose", action="store_true",
                   help="also Warp's own messages (module loads, compilation) and debug lines")
    sub = p.add_subparsers(dest="command", required=True)
    _add_build(sub)
    r = sub.add_parser("robots", help="list the presets (Table I)")
    r.set_defaults(func=_cmd_robots)
    i = sub.add_parser("info", help="spec, progress, throughput and space usage of a store")
    i.add_argument("path")
    i.set_defaults(func=_cmd_info)
    v = sub.add_parser("verify", help="check shard checksums and recompute random samples")
    v.add_argument("path")
    v.add_argument("--recompute", type=int, default=0, metavar="K",
                   help="recompute K random samples and compare bit for bit")
    v.add_argument("--device", default="auto")
    v.add_argument("--seed", type=int, default=0, help="which samples --recompute picks")
    v.set_defaults(func=_cmd_verify)
    b = sub.add_parser("bench", help="kernel and build samples/s per robot and device (a naive "
                                     "reference beside them); --train: training and prediction")
    b.add_argument("--robot", action="append", help="preset(s); default sawyer")
    b.add_argument("--device", action="append", help="device(s); default: cpu and cuda if present")
    b.add_argument("--samples", type=int, default=None, help="samples per measurement")
    b.add_argument("--naive", type=int, default=2, help="samples for the naive reference (0: skip)")
    b.add_argument("--workers", type=int, default=1,
                   help="also time this many CPU processes at once (CPU parallelism is processes)")
    b.add_argument("--layout", choices=("auto", "sparse", "dense"), default="auto",
                   help="kernel layout (all give the same voxels; auto: the default)")
    b.add_argument("--end-to-end", type=int, default=0, metavar="N",
                   help="also build N samples with 'factory build' on each device and print the "
                        "pipeline rate beside the kernel rate, with its stages' own: the poses alone "
                        "(sampling, FK), the compute without writes (over at most 1M samples) and one "
                        "shard writer (0: skip)")
    b.add_argument("--cold-start", type=int, default=0, metavar="N",
                   help="also time 'factory build' of N samples as a new process on each device, over an "
                        "empty Warp kernel cache (a fresh machine's first build: every kernel compiled) "
                        "and then a warm one, in wall seconds (0: skip)")
    b.add_argument("--dt-study", action="store_true",
                   help="instead: what the paper's fixed dt misses against a 16x finer sweep, per "
                        "robot (default every preset; --samples default 256)")
    b.add_argument("--space-usage", action="store_true",
                   help="instead: Table I's space usage per robot from --samples samples")
    b.add_argument("--box-sweep", action="store_true",
                   help="instead: the links' bounding-box sweep (what the box model carves) as a predictor of "
                        "the meshes' sweep, per robot (default every preset): F1, FP, FN and both rates")
    b.add_argument("--boxes-per-link", type=int, nargs="+", metavar="K",
                   help="--box-sweep: each K boxes per link, slabs of the link's box shrunk to its surface "
                        "(default 1: the links' boxes)")
    b.add_argument("--semantics", choices=("overlap", "center"), default="overlap",
                   help="--space-usage: when a voxel is on (default overlap, the stores'; center: its "
                        "centre inside the robot)")
    b.add_argument("--revision-diff", metavar="CHECKOUT",
                   help="instead: voxels per sample that differ from the generator of the older "
                        "checkout at CHECKOUT, per robot (default every preset; --samples default 256; CPU)")
    b.add_argument("--out", help="append the table (Markdown) to this file")
    b.add_argument("--json", help="write the rows, card, commit and command to this JSON file "
                                  "(docs/figures/*.json: 'factory report' renders docs/figures.md)")
    b.set_defaults(func=_cmd_bench)
    s = sub.add_parser("show", help="a PNG of one swept volume: 3D voxels, the robot at c0 and "
                                    "c1, and slices")
    s.add_argument("path")
    s.add_argument("--index", type=int, default=0, help="sample number (negative counts from the end)")
    s.add_argument("--out", default="sv.png", help="PNG file to write (default sv.png)")
    s.add_argument("--no-robot", action="store_true", help="draw the swept volume only")
    s.set_defaults(func=_cmd_show)
    e = sub.add_parser("export", help="the marching-cubes surface of one swept volume "
                                      "(.stl, .obj or .npz)")
    e.add_argument("path")
    e.add_argument("--index", type=int, default=0, help="sample number (negative counts from the end)")
    e.add_argument("--out", default="sv.stl", help="file to write: .stl, .obj or .npz (default sv.stl)")
    e.set_defaults(func=_cmd_export)
    _add_plugins(sub)
    return p


# Subcommands of packages built on factory (train, evaluate, study). factory never imports
# them: they register through the entry point group below (declared in pyproject.toml); a
# source checkout that is not installed falls back to the same list.
_PLUGIN_GROUP = "swept_factory.commands"
_PLUGINS_FALLBACK = ("training.cli:register",)


def _add_plugins(sub) -> None:
    import importlib
    from importlib.metadata import entry_points

    targets = [ep.value for ep in entry_points(group=_PLUGIN_GROUP)] or list(_PLUGINS_FALLBACK)
    for target in dict.fromkeys(targets):
        module, _, attr = target.partition(":")
        try:
            register = getattr(importlib.import_module(module), attr)
        except ImportError:
            continue  # a plugin that is not importable here adds no commands
        register(sub)


PACKAGES = ("kernels", "robots", "factory", "training", "evaluation")


def _setup_logging(verbose: bool) -> None:
    """The project's messages on stderr, as plain lines (the CLI's; libraries only log)."""
    import logging

    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(message)s"))
    for name in PACKAGES:
        logger = logging.getLogger(name)
        logger.handlers = [handler]
        logger.setLevel(logging.DEBUG if verbose else logging.INFO)
        logger.propagate = False
    if verbose:  # Warp's own messages too (kernels reads it when first imported)
        os.environ["FACTORY_VERBOSE"] = "1"


def main(argv=None) -> int:
    args = _build_parser().parse_args(argv)
    _setup_logging(args.verbose)
    try:
        args.func(args)
    except KeyboardInterrupt:
        print("factory: interrupted", file=sys.stderr)
        return 130
    except SystemExit as exc:
        return int(exc.code or 0)
    except Exception as exc:  # one line for the user; FACTORY_DEBUG=1 for the traceback
        if os.environ.get("FACTORY_DEBUG"):
            raise
        from .build import BuildInterrupted

        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"factory: {msg}", file=sys.stderr)
        return 130 if isinstance(exc, BuildInterrupted) else 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
