"""``factory bench --train STORE``: does the data path keep the GPU busy? Samples/s that a
training step consumes, samples/s each data path delivers (unpacked on the device), and
prediction timing, as figure rows (:mod:`factory.figures`).

    factory bench --train datasets/sawyer.zarr --device cuda --loader-workers 4

The ``x training`` column is a data path's samples/s over the training step's.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import torch

from factory.devices import card, resolve_device
from factory.figures import format_value, markdown_table

from .data import DeviceSplit, StoreStream, open_for_training
from .evaluate import _sync, prediction_timing
from .models import build_model
from .options import VARIANTS
from .trainer import EagerStep, GraphedStep, TrainConfig, check_compiler, graphable, make_optimizer

__all__ = ["stream_rates", "step_rate", "training_rows", "training_table"]


STREAM_ROWS = 200_000  # of a larger train split, the rows the stream is timed over (a 10M one: 3 min an epoch)


def stream_rates(path: str, device: str, batch: int, workers: int, *, limit: int | None = None
                 ) -> tuple[int, float, float]:
    """Two training epochs streamed from the store, as the trainer sees them (of its first
    ``limit`` train rows, as a training of that size does): ``(samples per epoch, samples/s of
    the first (the workers start in it), samples/s of the second (the workers kept))``."""
    stream = StoreStream(path, "train", limit=limit)
    rates = []
    for epoch in (0, 1):
        stream.set_epoch(epoch)
        n = 0
        _sync(device)
        t0 = time.perf_counter()
        for xb, _yb, _ in stream.device_batches(device, batch, workers):
            n += len(xb)
        _sync(device)
        rates.append(n / (time.perf_counter() - t0))
    return n, rates[0], rates[1]


def step_rate(net, cfg: TrainConfig, *, dof: int, voxels: int, device: str, steps: int = 200) -> float:
    """Samples/s of the trainer's step (forward, loss, backward, optimizer; replayed from a CUDA
    graph where ``cfg.cuda_graph``) on random batches, after 10 warm-up steps."""
    opt = make_optimizer(cfg, net, device)
    step = (GraphedStep if cfg.cuda_graph else EagerStep)(cfg, net, opt)
    x = torch.rand(cfg.batch, 2 * dof, device=device)
    y = (torch.rand(cfg.batch, voxels, device=device) < 0.1).float()
    for i in range(steps + 10):
        if i == 10:
            _sync(device)
            t0 = time.perf_counter()
        step(x, y, None, i)  # implicit: its queries, as trained
    _sync(device)
    return steps * cfg.batch / (time.perf_counter() - t0)


def _split_rate(path: str, device: str, batch: int) -> float:
    split = DeviceSplit(path, "train", device)
    n = 0
    _sync(device)
    t0 = time.perf_counter()
    for xb, _yb, _ in split.batches(batch, epoch=0):
        n += len(xb)
    _sync(device)
    return n / (time.perf_counter() - t0)


def training_rows(path: str, device: str = "auto", *, model: str = "paper", batch: int | None = None,
                  workers: int = 4, steps: int = 200, compile: str = "off") -> list[dict]:
    """The training step's samples/s (``model`` trained by its recipe,
    :data:`training.compare.VARIANTS`; ``batch`` overrides the recipe's), each data path's (the
    in-memory device split where it fits; the Zarr stream with 0 and ``workers`` DataLoader
    workers, first and later epochs) and prediction (one pair's latency, batched pairs/s) on
    ``path``'s robot and grid; with ``compile`` (a :data:`~training.options.COMPILERS` backend)
    the step with its forward compiled beside the op-by-op one (its warm-up steps hold the compilation)."""
    device = resolve_device(device)
    check_compiler(compile, device)
    ds = open_for_training(path)
    robot, dof, voxels = ds.robot.name, ds.robot.dof, int(np.prod(ds.grid_shape))
    net = build_model(model, dof, tuple(ds.grid_shape), spec=ds.spec).to(device)
    cfg = TrainConfig(dataset=path, **{**VARIANTS[model], **({} if batch is None else {"batch": batch})})
    batch = cfg.batch
    base = {"robot": robot, "device": device, "card": card(device)}
    train = step_rate(net, cfg, dof=dof, voxels=voxels, device=device, steps=steps)
    rows = [{"figure": f"training step, {model} network, {robot}, batch {batch}", "value": train,
             "unit": "samples/s", **base}]
    if graphable(cfg, net, device) is None:  # the same step replayed from a CUDA graph
        graphed = step_rate(net, replace(cfg, cuda_graph=True), dof=dof, voxels=voxels, device=device, steps=steps)
        rows.append({"figure": f"training step from a CUDA graph (--cuda-graph), {model} network, {robot}, "
                               f"batch {batch} ({graphed / train:.2f}x op by op)", "value": graphed,
                     "unit": "samples/s", **base})
    if compile != "off":
        compiled = step_rate(net, replace(cfg, compile=compile), dof=dof, voxels=voxels, device=device, steps=steps)
        rows.append({"figure": f"training step, forward compiled (--compile {compile}), {model} network, {robot}, "
                               f"batch {batch} ({compiled / train:.2f}x op by op)", "value": compiled,
                     "unit": "samples/s", **base})
    paths = []
    if DeviceSplit.fits(path, device):
        paths.append(("in-memory device split (shuffled, unpacked on the device)", _split_rate(path, device, batch)))
    n_train = len(ds.split()[0])
    limit = STREAM_ROWS if n_train > STREAM_ROWS else None
    rows_of = "" if limit is None else f" of {limit:,} rows"
    for w in sorted({0, workers}):
        _n, first, later = stream_rates(path, device, batch, w, limit=limit)
        paths += [(f"Zarr stream, {w} DataLoader workers, first epoch{rows_of}", first),
                  (f"Zarr stream, {w} DataLoader workers, later epochs{rows_of}", later)]
    rows += [{"figure": f"{what}, {robot}, batch {batch}", "value": rate, "unit": "samples/s",
              "x_training": rate / train, **base} for what, rate in paths]
    timing = prediction_timing(net.eval(), dof, voxels, device)
    kind = torch.device(device).type
    rows += [{"figure": f"prediction, {model} network, {robot}, one pair", "unit": "ms",
              "value": timing[f"latency_ms_{kind}"], **base},
             {"figure": f"prediction, {model} network, {robot}, batched (batch {timing[f'batch_{kind}']:,})",
              "unit": "pairs/s", "value": timing[f"pairs_per_s_{kind}"], **base}]
    if "latency_ms_cuda_graph" in timing:
        rows.append({"figure": f"prediction, {model} network, {robot}, one pair from a CUDA graph", "unit": "ms",
                     "value": timing["latency_ms_cuda_graph"], **base})
    return rows


def training_table(rows: list[dict]) -> str:
    body = [[r["figure"], f"{format_value(r['value'])} {r['unit']}",
             f"{r['x_training']:.1f}" if "x_training" in r else "", r["card"]] for r in rows]
    return markdown_table(body, ["measure", "value", "x training", "card"], "lrrl")
