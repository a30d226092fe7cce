"""Does the data path keep the GPU busy? Samples/s that each data path delivers (unpacked on
the device) against samples/s that a training step consumes, and prediction timing.

    python -m training.bench datasets/sawyer.zarr --device cuda --workers 4

Prints a Markdown table; the ratio column is data samples/s over training samples/s.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from factory.figures import markdown_table

from .data import DeviceSplit, StoreStream, open_for_training
from .evaluate import _sync, prediction_timing
from .models import build_model
from .trainer import TrainConfig, _loss, make_optimizer

__all__ = ["data_rates", "main", "stream_rates"]


def stream_rates(path: str, device: str, batch: int, workers: int) -> tuple[int, float, float]:
    """Two training epochs streamed from the store, as the trainer sees them: ``(samples per
    epoch, samples/s of the first (the workers start in it), samples/s of the second (the
    workers kept))``."""
    stream = StoreStream(path, "train")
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


def data_rates(path: str, device: str, model: str = "paper", batch: int = 100, workers: int = 4,
               steps: int = 200) -> list[tuple[str, float]]:
    ds = open_for_training(path)
    shape = tuple(ds.grid_shape)
    voxels = int(np.prod(shape))
    dof = ds.robot.dof
    rows = []
    net = build_model(model, dof, shape).to(device)
    cfg = TrainConfig(dataset=path, model=model)
    opt = make_optimizer(cfg, net, device)
    x = torch.rand(batch, 2 * dof, device=device)
    y = (torch.rand(batch, voxels, device=device) < 0.1).float()
    for i in range(steps + 10):
        if i == 10:
            _sync(device)
            t0 = time.perf_counter()
        loss = _loss(cfg, net(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    _sync(device)
    train_rate = steps * batch / (time.perf_counter() - t0)
    rows.append((f"training step ({model}, batch {batch})", train_rate))

    if DeviceSplit.fits(path, device):
        split = DeviceSplit(path, "train", device)
        n = 0
        _sync(device)
        t0 = time.perf_counter()
        for xb, _yb, _ in split.batches(batch, epoch=0):
            n += len(xb)
        _sync(device)
        rows.append(("in-memory device split (shuffled, unpacked on device)",
                     n / (time.perf_counter() - t0)))
    for w in sorted({0, workers}):
        _n, first, later = stream_rates(path, device, batch, w)
        rows.append((f"Zarr stream, {w} DataLoader workers, first epoch (unpacked on device)", first))
        rows.append((f"Zarr stream, {w} DataLoader workers, later epochs (workers kept)", later))
    timing = prediction_timing(net.eval(), dof, voxels, device)
    return rows, train_rate, timing


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dataset")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--model", default="paper")
    p.add_argument("--workers", type=int, default=4)
    a = p.parse_args(argv)
    rows, train_rate, timing = data_rates(a.dataset, a.device, a.model, workers=a.workers)
    body = [[name, f"{rate:,.0f}", f"{rate / train_rate:.1f}"] for name, rate in rows]
    body += [[f"prediction {k}", f"{v:,.4g}", ""] for k, v in timing.items()]
    print(markdown_table(body, ["path", "samples/s", "x training"], "lrr"))


if __name__ == "__main__":
    main()
