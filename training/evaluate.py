"""``factory evaluate CHECKPOINT [DATASET]``: a trained model against a store's eval split.

Ties ``evaluation`` (metrics on arrays) to checkpoints and stores: predicts the evaluation
samples in batches on the device, accumulates the threshold counts there, measures error
distances at tau 0.5 on the CPU, times prediction (one pair and batched, GPU and CPU), and
writes a report folder (``report.md``, CSVs, PNGs) with the paper's numbers beside ours.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from evaluation import CollisionCounts, ErrorDistances, ThresholdCounts, write_report
from factory.build import spawnable
from factory.devices import card, resolve_device
from factory.files import atomic_write_text

from .data import DeviceSplit, StoreStream, open_for_training
from .models import Refined, build_model, probabilities, refinement
from .trainer import CheckpointError, _stored_key, load_checkpoint, set_tf32

__all__ = ["load_model", "evaluate", "EvalConfig", "GraphedPredictor", "on_grid", "device_name", "prediction_timing",
           "prediction_work", "device_and_cpu_timing", "training_times", "tf32_matmuls"]


def load_model(checkpoint, device="cpu"):
    """(model in eval mode, checkpoint dict) from a run folder (its best.pt) or a .pt file."""
    ck = load_checkpoint(checkpoint, map_location=device)
    c = _stored_key(ck["config"])  # what a checkpoint from before a field took
    model = build_model(c["model"], int(c["dof"]), tuple(c["grid_shape"]), c.get("hidden"),
                        ck["dataset"]["spec"], poses=c.get("poses"), boxes_per_link=c.get("boxes_per_link"))
    model.load_state_dict(ck["model_state"])
    return model.to(device).eval(), ck


def run_folder(checkpoint) -> Path:
    """The run folder of ``checkpoint`` (a run folder itself, or a .pt file in one)."""
    path = Path(checkpoint)
    return path if path.is_dir() else path.parent


def training_times(ck: dict, checkpoint) -> dict:
    """Seconds of training to the best epoch and in all. The run's ``log.csv`` beside the
    checkpoint has every epoch; the checkpoint's own history ends where it was written (best.pt
    is not rewritten after the best epoch), so it is the fallback for a checkpoint moved alone."""
    log = run_folder(checkpoint) / "log.csv"
    hist = ck.get("history") or []
    if log.is_file():
        with open(log, newline="") as f:
            rows = [{"epoch": int(r["epoch"]), "elapsed_seconds": float(r["elapsed_seconds"])}
                    for r in csv.DictReader(f)]
        hist = rows if len(rows) >= len(hist) else hist
    if not hist:
        return {}
    best = ck.get("best_epoch", -1)
    upto = [h for h in hist if h["epoch"] <= best] or hist
    return {"training_seconds_to_best": upto[-1]["elapsed_seconds"],
            "training_seconds": hist[-1]["elapsed_seconds"]}


def safe_batch(voxels: int, device, want: int) -> int:
    """A batch whose activations fit: about 16 floats per voxel per sample (the decoders' widest
    layer), within 4 GiB on a GPU and 256 MiB on a CPU."""
    budget = (1 << 30) if torch.device(device).type == "cuda" else (1 << 26)
    return max(1, min(want, budget // (16 * voxels)))


def _sync(device):
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


class GraphedPredictor:
    """``model``'s probabilities for batches of exactly ``batch`` inputs, replayed from one CUDA
    graph: a call is one input copy and one graph launch, whatever the number of kernels inside
    (kin's keypoint FK is dozens). ``predict(x)`` returns a tensor that the next call overwrites."""

    @torch.no_grad()
    def __init__(self, model, batch: int, in_dim: int, device):
        self.x = torch.zeros(batch, in_dim, device=device)
        side = torch.cuda.Stream(device)
        side.wait_stream(torch.cuda.current_stream(device))
        with torch.cuda.stream(side):  # warm-up off the default stream, as capture requires
            for _ in range(3):
                probabilities(model, model(self.x))
        torch.cuda.current_stream(device).wait_stream(side)
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph):
            self.y = probabilities(model, model(self.x))

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape != self.x.shape:
            raise ValueError(f"Expected inputs of shape {tuple(self.x.shape)}. Got {tuple(x.shape)}")
        self.x.copy_(x)
        self.graph.replay()
        return self.y


def _graph_latency(model, x1, device, repeats: int) -> dict:
    """One pair's latency through a :class:`GraphedPredictor` (CUDA only)."""
    why = getattr(model, "not_graphable", None)
    if why:
        return {"graph_error": why}
    try:
        predict = GraphedPredictor(model, 1, x1.shape[1], device)
    except RuntimeError as e:  # a model that cannot be captured keeps its eager figure alone
        return {"graph_error": str(e).splitlines()[0][:200]}
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        predict(x1)
        _sync(device)
        times.append(time.perf_counter() - t0)
    return {"latency_ms_cuda_graph": 1e3 * float(np.median(times))}


@torch.no_grad()
def prediction_work(model, dof: int, device) -> dict:
    """What one pair's prediction computes, whatever the card: ``gflop_per_pair``, the
    floating-point operations of its PyTorch ops (``torch.utils.flop_counter``: matrix products
    and convolutions, two a multiply-add), and where the model also reads distance fields per
    voxel (``implicit``'s reach, a Warp kernel the counter does not see) ``field_lookups_per_pair``,
    at most (before its cap's skips). Times a batched rate gives the rate the card sustains."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:
        model(torch.zeros(1, 2 * dof, device=device))
    out = {"gflop_per_pair": counter.get_total_flops() / 1e9}
    lookups = getattr(model, "field_lookups", None)
    if lookups is not None:
        out["field_lookups_per_pair"] = int(lookups)
    return out


@torch.no_grad()
def prediction_timing(model, dof: int, voxels: int, device, batch: int = 4096,
                      repeats: int = 50, *, seconds: float = 2.0, work: bool = True) -> dict:
    """Median latency of one pair (ms) and batched throughput (pairs/s) on ``device``; the
    batch is capped by :func:`safe_batch` for the model's ``voxels``, and by what one call
    answers in about ``seconds / 10`` (a model that takes seconds a pair is timed in seconds,
    not hours: the batch doubles from 1 until a call takes that long). Each figure takes up to
    ``repeats`` calls, at least 3, within about ``seconds``. On CUDA also one pair's latency
    replayed from a CUDA graph (``latency_ms_cuda_graph``). With :func:`prediction_work`'s
    figures unless ``work`` is off (they are the same on every device)."""
    dev_type = torch.device(device).type
    cap = safe_batch(voxels, device, batch)
    x1 = torch.zeros(1, 2 * dof, device=device)

    def timed(x) -> float:
        t0 = time.perf_counter()
        probabilities(model, model(x))
        _sync(device)
        return time.perf_counter() - t0

    def enough(times) -> bool:
        return len(times) >= repeats or (len(times) >= 3 and sum(times) >= seconds)

    for _ in range(2):  # warm-up
        timed(x1)
    times = []
    while not enough(times):
        times.append(timed(x1))
    batch = 1
    while batch < cap and timed(torch.rand(batch, 2 * dof, device=device) * 2 - 1) < seconds / 10:
        batch = min(cap, 2 * batch)  # each size below the last one called once
    xb = torch.rand(batch, 2 * dof, device=device) * 2 - 1
    timed(xb)  # warm-up at the batch's size
    spent = []
    while not enough(spent):
        spent.append(timed(xb))
    out = {f"latency_ms_{dev_type}": 1e3 * float(np.median(times)),
           f"pairs_per_s_{dev_type}": len(spent) * batch / sum(spent), f"batch_{dev_type}": batch}
    if dev_type == "cuda":
        out.update(_graph_latency(model, x1, device, repeats))
    return {**out, **(prediction_work(model, dof, device) if work else {})}


def _batches(path, device, batch):
    if DeviceSplit.fits(path, device):
        return DeviceSplit(path, "eval", device).batches(batch)
    return StoreStream(path, "eval", shuffle=False).device_batches(device, batch)


@contextlib.contextmanager
def tf32_matmuls(device, enabled: bool):
    """On CUDA, TF32 tensor-core matmuls and convolutions on (the trainer's default) or off
    inside the block; the flags are restored after it. Nothing changes on other devices."""
    if torch.device(device).type != "cuda":
        yield
        return
    was = set_tf32(enabled)
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = was


MIN_EVAL = 1  # eval samples below which no score is reported (an empty split scored F1 100 %)


@dataclass(frozen=True)
class EvalConfig:
    """How an evaluation runs; nothing here changes a score but ``fn_max`` (the conservative
    operating point) and ``distance_samples`` (how many samples the error distances take)."""

    batch: int = 256                      # eval samples predicted at once (lowered to fit memory)
    distance_samples: int | None = None   # samples for the error distances (None: all)
    examples: int = 4                     # samples drawn in examples.png
    timing: bool = True                   # time prediction (one pair, batched; GPU and CPU)
    fn_max: float = 0.001                 # conservative point: FN <= this share of the volume
    progress: bool = True
    distance_workers: int | None = None   # processes for the distances (None: by size)
    obstacles: int = 64                   # obstacle sets per pair for the collision queries (0: none)
    obstacle_seed: int = 0

    def __post_init__(self):
        if self.batch < 1 or self.examples < 0:
            raise ValueError(f"Expected batch >= 1 and examples >= 0. Got {self.batch}, {self.examples}")
        if self.distance_samples is not None and self.distance_samples < 0:
            raise ValueError(f"Expected distance_samples >= 0. Got {self.distance_samples}")
        if self.obstacles < 0:
            raise ValueError(f"Expected obstacles >= 0. Got {self.obstacles}")
        if not 0 < self.fn_max < 1:
            raise ValueError(f"Expected fn_max in (0, 1). Got {self.fn_max}")


@torch.no_grad()
def evaluate(checkpoint, dataset: str | None = None, *, out: str | None = None,
             device: str = "auto", **options) -> dict:
    """Evaluate ``checkpoint`` on ``dataset``'s eval split (default: the store it was trained
    on). ``options``: the fields of :class:`EvalConfig`. Returns the summary row; writes the
    report into ``out`` (default ``<run folder>/eval``)."""
    cfg = EvalConfig(**options)
    device = resolve_device(device)
    model, ck = load_model(checkpoint, device)
    path, ds = _matching_store(checkpoint, ck, dataset)
    model = on_grid(model, ck, ds.robot.grid)
    out = Path(out) if out else run_folder(checkpoint) / "eval"
    # the model is evaluated (and timed) at the matmul precision it was trained with
    with tf32_matmuls(device, bool(ck["config"].get("tf32", True))):
        counts, dists, shown, seconds, hits = _score(model, path, ds, device, cfg)
        dof, voxels = int(ck["config"]["dof"]), getattr(model, "voxels", math.prod(ck["config"]["grid_shape"]))
        timings = device_and_cpu_timing(model, dof, voxels, device) if cfg.timing else {}
        header = _header(ck, checkpoint, path, ds, device)
    rec = ds.records()
    per = [rec[k]["per_sample_seconds"] for k in ds.complete_shards()]
    timings["generation_ms_per_sample"] = 1e3 * float(np.mean(per)) if per else math.nan
    timings["evaluation_seconds"] = seconds
    timings.update(training_times(ck, checkpoint))
    row = write_report(out, ds.spec.robot, counts.metrics(), dists.summary(), examples=shown,
                       timing=timings, usage=ds.space_usage(), header=header, fn_max=cfg.fn_max,
                       collisions=hits)
    row.update({"checkpoint": str(checkpoint), "dataset": str(path), "report": str(out),
                "eval_samples": len(ds.split()[1])})
    atomic_write_text(out / "summary.json", json.dumps(row, indent=2, default=str))  # last: marks it done
    return row


# what makes two stores' robots the same robot whatever their grids (kuka20 and kuka80)
SAME_ROBOT = ("dof", "joint_names", "joint_types", "lower", "upper", "links", "geometry", "kind", "source")


def _matching_store(checkpoint, ck: dict, dataset):
    """(path, open store) of the evaluation; refuses a store of another robot, grid or joint
    count, and an eval split too small to score. Where both stores are ``center`` ones of the
    same robot (the same function of a point), an implicit model may answer on any other grid,
    and any model on one that cuts each of its voxels into r^3 (:func:`on_grid`)."""
    path = dataset or ck["dataset"]["path"]
    ds = open_for_training(path)
    c, trained, robot = ck["config"], ck["dataset"], ds.robot
    if robot.grid != trained["robot"]["grid"] and (c["model"] == "implicit" or refinement(trained["robot"]["grid"],
                                                                                           robot.grid)):
        _check_regrid(checkpoint, trained, path, ds)
    else:
        if list(robot.shape) != list(c["grid_shape"]) or robot.dof != c["dof"]:
            raise CheckpointError(f"{checkpoint}: trained for {c['dof']} joints and grid "
                                  f"{c['grid_shape']}; {path} has {robot.dof} and {list(robot.shape)}")
        if trained["spec"]["robot"] != ds.spec.robot or trained["robot"]["grid"] != robot.grid:
            raise CheckpointError(f"{checkpoint}: trained for robot {trained['spec']['robot']!r} on grid "
                                  f"{trained['robot']['grid']}; {path} holds {ds.spec.robot!r} on "
                                  f"{robot.grid}")
    n_eval = len(ds.split()[1])
    if n_eval < MIN_EVAL:
        raise CheckpointError(f"{path}: its eval split holds {n_eval} samples; scores need at least "
                              f"{MIN_EVAL} (build it with --eval-fraction > 0)")
    return path, ds


def on_grid(model, ck: dict, grid: dict):
    """``model`` answering on ``grid``: itself on its training grid; elsewhere only a model trained
    on a ``center`` store (the same function of a point on any grid): an implicit model asked for
    ``grid``'s voxels, any other model's answers repeated onto a grid r times finer
    (:class:`Refined`, nearest); a grid that does not cut such a model's voxels is refused."""
    trained = ck["dataset"]["robot"]["grid"]
    if grid == trained:
        return model
    semantics = ck["dataset"]["spec"].get("semantics", "overlap")
    if semantics != "center":
        raise CheckpointError(f"a model answers on another grid only when trained on a center store (a voxel "
                              f"centre inside the robot); trained on {semantics}")
    if hasattr(model, "at_grid"):
        return model.at_grid(grid)
    r = refinement(trained, grid)
    if not r:
        raise CheckpointError(f"a {ck['config']['model']} model answers only on its grid {trained} cut into r^3 "
                              f"voxels; asked {grid}")
    return Refined(model, trained["shape"], r).eval()


def _check_regrid(checkpoint, trained: dict, path, ds) -> None:
    """Refuses another grid unless the robot is the same and both stores hold voxel centres
    (``center``)."""
    attrs = ds.robot.to_attrs()
    other = [k for k in SAME_ROBOT if attrs.get(k) != trained["robot"].get(k)]
    if other:
        raise CheckpointError(f"{checkpoint}: trained for robot {trained['spec']['robot']!r}; {path} holds "
                              f"{ds.spec.robot!r}, another robot ({', '.join(other)} differ)")
    semantics = (trained["spec"].get("semantics", "overlap"), ds.spec.semantics)
    if semantics != ("center", "center"):
        raise CheckpointError(f"{checkpoint}: a model answers on another grid only between center "
                              f"stores (a voxel centre inside the robot); trained on {semantics[0]}, {path} "
                              f"is {semantics[1]}")


def _score(model, path, ds, device, cfg: EvalConfig):
    """Threshold counts over the whole eval split, error distances at tau 0.5 over its first
    ``cfg.distance_samples``, the first ``cfg.examples`` drawn, the collision queries: (counts,
    distances, shown, seconds, collisions)."""
    from tqdm import tqdm

    shape = tuple(ds.grid_shape)
    n_eval = len(ds.split()[1])
    limit = n_eval if cfg.distance_samples is None else min(cfg.distance_samples, n_eval)
    workers = cfg.distance_workers
    if workers is None:  # processes pay off once the transforms dominate
        big = limit * math.prod(shape) > 50_000_000
        workers = max(1, min(8, (os.cpu_count() or 1) - 1)) if big else 1
    counts, dists = ThresholdCounts(), ErrorDistances(workers=spawnable(workers, "error distances"))
    hits = CollisionCounts(shape, cfg.obstacles, cfg.obstacle_seed) if cfg.obstacles else None
    seen, shown = 0, None
    t0 = time.perf_counter()
    bar = tqdm(total=n_eval, unit="samples", disable=not cfg.progress, desc="evaluate")
    for x, y, _ in _batches(path, device, safe_batch(math.prod(shape), device, cfg.batch)):
        prob = probabilities(model, model(x))  # (b, voxels)
        counts.update(prob, y)
        if hits is not None:
            hits.update(prob, y)
        if seen < limit:
            k = min(len(x), limit - seen)
            dists.update((prob[:k] > 0.5).cpu().numpy().reshape(k, *shape),
                         y[:k].bool().cpu().numpy().reshape(k, *shape))
        if shown is None and cfg.examples:
            k = min(cfg.examples, len(x))
            shown = (prob[:k].cpu().numpy().reshape(k, *shape),
                     y[:k].bool().cpu().numpy().reshape(k, *shape), 0.5)
        seen += len(x)
        bar.update(len(x))
    bar.close()
    return counts, dists, shown, time.perf_counter() - t0, hits


def device_and_cpu_timing(model, dof: int, voxels: int, device) -> dict:
    """Prediction time of one pair and batched on ``device``, and on the CPU beside it."""
    timings = prediction_timing(model, dof, voxels, device)
    if torch.device(device).type != "cpu":
        timings.update(prediction_timing(model.cpu(), dof, voxels, "cpu", batch=256, repeats=20, work=False))
        model.to(device)
    return timings


def _header(ck: dict, checkpoint, path, ds, device) -> str:
    spec = ds.spec
    return (f"Checkpoint `{checkpoint}` ({ck['config']['model']}, loss {ck['config']['loss']}, "
            f"best epoch {ck.get('best_epoch')}); store `{path}` ({spec.robot}, {spec.samples} "
            f"samples, {len(ds.split()[1])} evaluated, {spec.semantics}"
            + (f"; trained on grid {'x'.join(map(str, ck['config']['grid_shape']))}"
               if list(ds.grid_shape) != list(ck["config"]["grid_shape"]) else "")
            + f"); device {device_name(device)}"
            + (f", TF32 {'on' if torch.backends.cuda.matmul.allow_tf32 else 'off'}."
               if torch.device(device).type == "cuda" else "."))


def device_name(device) -> str:
    """``cuda:0 (NVIDIA H100 80GB HBM3)``, ``cpu (Intel(R) Xeon(R) Processor @ 2.00GHz, 2 cores)``."""
    name = card(device)
    return f"{device} ({name[4:] if name.startswith('CPU ') else name})"
