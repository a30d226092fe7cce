"""Training a swept-volume predictor on a store, as the paper does and better.

    from training import TrainConfig, train
    result = train(TrainConfig(dataset="datasets/sawyer.zarr", out="runs/sawyer"))

Defaults are the paper's (Sec. IV-C): its network, MSE (Eq. 2), Adam (lr 1e-4, betas 0.9 and
0.999, eps 1e-8), batch 100, the store's train/eval split, and early stopping after 100 epochs
without a lower evaluation loss, keeping the best parameters.

The run folder holds ``last.pt`` (model, optimizer, config, the dataset's spec, history) and
``best.pt`` (the best epoch's parameters, config and spec; no optimizer state). The best
parameters are copied on the device at each improvement and written with ``last.pt`` (every
``save_every`` epochs) and at the end, so an 80M-parameter network does not write a
gigabyte per improving epoch; ``best.pt`` and ``last.pt`` on disk always agree. Also
``log.csv`` (one row per epoch), ``curve.png`` (Fig. 3's learning curve) and,
if TensorBoard is installed, its event files. ``resume=True`` continues from ``last.pt``:
batch order depends only on (seed, epoch), so a resumed run ends where an uninterrupted one
does. Under ``torchrun`` the same call trains with DDP (NCCL on GPUs, gloo on CPUs); rank 0
writes the run folder.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F

from .data import DeviceSplit, StoreStream, open_for_training
from .models import build_model

__all__ = ["TrainConfig", "train", "load_checkpoint", "LOSSES", "CheckpointError"]

LOSSES = ("mse", "bce", "bce_dice", "conservative")


class CheckpointError(ValueError):
    """A checkpoint that cannot be used for what was asked; the message says why."""


@dataclass
class TrainConfig:
    dataset: str
    out: str = "runs/run"
    model: str = "paper"            # paper | conv
    loss: str | None = None         # default: mse for paper, bce_dice for conv
    epochs: int = 100_000           # upper bound; early stopping ends runs first
    patience: int = 100             # epochs without a lower eval loss before stopping
    batch: int = 100
    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    seed: int = 0
    device: str = "auto"
    workers: int = 0                # DataLoader workers for the streaming path
    in_memory: str = "auto"         # auto | yes | no: load the packed split onto the device
    max_minutes: float | None = None  # wall-clock budget; stops after the epoch that passes it
    hidden: tuple[int, ...] | None = None  # FC widths; None: the paper's (or the conv default)
    save_every: int = 1             # write last.pt (and best.pt, if it changed) every this many epochs
    pos_weight: float = 20.0        # for loss=conservative: weight of on voxels in BCE
    tf32: bool = True               # CUDA: TF32 tensor-core matmuls and convolutions (False: strict FP32)
    resume: bool = False
    overwrite: bool = False         # replace a finished or partial run in ``out``
    progress: bool = True
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.loss is None:
            self.loss = "mse" if self.model == "paper" else "bce_dice"
        if self.loss not in LOSSES:
            raise ValueError(f"Expected --loss one of {', '.join(LOSSES)}. Got {self.loss!r}")
        if self.model == "paper" and self.loss != "mse":
            raise ValueError("the paper's network ends in ReLU and trains with --loss mse; "
                             "use --model conv for the other losses")
        if self.model != "paper" and self.loss == "mse":
            raise ValueError(f"--model {self.model} outputs logits; use --loss bce, bce_dice "
                             "or conservative")
        for name in ("epochs", "patience", "batch"):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"Expected --{name} > 0. Got {getattr(self, name)}")
        self.betas = tuple(self.betas)
        self.hidden = None if self.hidden is None else tuple(int(h) for h in self.hidden)

    def model_key(self) -> dict:
        """What must match for a resume to continue the same run."""
        return {k: getattr(self, k) for k in ("model", "loss", "batch", "lr", "betas", "eps",
                                               "seed", "pos_weight", "hidden")}


def set_tf32(enabled: bool) -> tuple[bool, bool]:
    """TF32 tensor-core matmuls and convolutions on or off (CUDA); returns the flags before."""
    was = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = enabled
    return was


def make_optimizer(cfg: TrainConfig, model: torch.nn.Module, device) -> torch.optim.Optimizer:
    """The paper's Adam; on CUDA the fused implementation (one kernel for all parameters) and,
    unless ``cfg.tf32`` is off, TF32 matmuls and convolutions."""
    cuda = torch.device(device).type == "cuda"
    if cuda:
        set_tf32(cfg.tf32)
    return torch.optim.Adam(model.parameters(), lr=cfg.lr, betas=cfg.betas, eps=cfg.eps, fused=cuda)


def _loss(cfg: TrainConfig, out: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Mean over samples of the per-sample loss."""
    if cfg.loss == "mse":
        return F.mse_loss(out, y)
    if cfg.loss == "conservative":
        w = torch.tensor(cfg.pos_weight, device=out.device)
        return F.binary_cross_entropy_with_logits(out, y, pos_weight=w)
    bce = F.binary_cross_entropy_with_logits(out, y)
    if cfg.loss == "bce":
        return bce
    p = torch.sigmoid(out)
    dice = 1 - (2 * (p * y).sum(1) + 1) / (p.sum(1) + y.sum(1) + 1)
    return bce + dice.mean()


def _setup_distributed(device: str):
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, device
    import torch.distributed as dist

    local = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = device != "cpu" and torch.cuda.is_available()
    if not dist.is_initialized():
        dist.init_process_group("nccl" if use_cuda else "gloo")
    if use_cuda:
        torch.cuda.set_device(local)
        device = f"cuda:{local}"
    else:
        device = "cpu"
    return dist.get_rank(), dist.get_world_size(), device


def resolve_device(device: str) -> str:
    """``auto`` -> ``cuda`` when torch sees a GPU, else ``cpu``; a ``cuda`` request without one
    is an error."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {device}: torch sees no CUDA device")
    return device


def load_checkpoint(path: str | Path, map_location="cpu") -> dict:
    path = Path(path)
    if path.is_dir():
        path = path / "best.pt"
    if not path.exists():
        raise CheckpointError(f"{path}: no checkpoint there (expected a run folder or a .pt file)")
    try:
        # tensors and plain data only: a crafted file cannot run code on load
        ck = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__})") from exc
    if not isinstance(ck, dict) or "model_state" not in ck or "config" not in ck:
        raise CheckpointError(f"{path}: not a swept-factory checkpoint")
    return ck


def _join(net, world: int):
    import contextlib

    if world <= 1:
        return contextlib.nullcontext()
    from torch.distributed.algorithms.join import Join

    return Join([net])


def _all_mean(total: torch.Tensor, count: torch.Tensor, world: int) -> float:
    if world > 1:
        import torch.distributed as dist

        t = torch.stack([total, count]).double()
        dist.all_reduce(t)
        total, count = t[0], t[1]
    return float(total / count.clamp(min=1))


def _plot_curve(history: list[dict], out: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, ax = plt.subplots(figsize=(6, 4), constrained_layout=True)
    ax.plot(ep, [h["train_loss"] for h in history], label="training loss", alpha=0.7)
    ax.plot(ep, [h["eval_loss"] for h in history], label="evaluation loss")
    best = min(history, key=lambda h: h["eval_loss"])
    ax.axvline(best["epoch"], color="0.6", ls="--", lw=1, label=f"best (epoch {best['epoch']})")
    ax.set(xlabel="epoch", ylabel="loss", title=title, yscale="log")
    ax.legend()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def train(cfg: TrainConfig) -> dict:
    """Train to early stop (or ``epochs``/``max_minutes``). Returns a summary dict."""
    rank, world, device = _setup_distributed(resolve_device(cfg.device))
    ds = open_for_training(cfg.dataset)
    spec = ds.spec
    robot = ds.attrs["robot"]
    grid_shape = tuple(robot["grid"]["shape"])
    out = Path(cfg.out)
    is_main = rank == 0
    if is_main:
        out.mkdir(parents=True, exist_ok=True)

    torch.manual_seed(cfg.seed)
    model = build_model(cfg.model, int(robot["dof"]), grid_shape, cfg.hidden).to(device)
    opt = make_optimizer(cfg, model, device)
    history: list[dict] = []
    start_epoch, step, best_loss, best_epoch = 0, 0, math.inf, -1
    if cfg.resume and (out / "last.pt").exists():
        ck = load_checkpoint(out / "last.pt", map_location=device)
        if ck["config"]["model_key"] != json.loads(json.dumps(cfg.model_key())):
            raise CheckpointError(f"{out / 'last.pt'}: made with {ck['config']['model_key']}, "
                                  f"not {cfg.model_key()}; use another --out or drop --resume")
        if ck["dataset"]["content_key"] != spec.content_key():
            raise CheckpointError(f"{out / 'last.pt'}: trained on another dataset "
                                  f"({ck['dataset']['spec']['robot']}); use another --out")
        model.load_state_dict(ck["model_state"])
        opt.load_state_dict(ck["optimizer_state"])
        history, step = ck["history"], ck["step"]
        start_epoch, best_loss, best_epoch = ck["epoch"] + 1, ck["best_loss"], ck["best_epoch"]
    elif (out / "last.pt").exists():
        if not cfg.overwrite:
            raise CheckpointError(f"{out} already holds a run; pass --resume to continue it or "
                                  "--overwrite to replace it")
        if is_main:
            for f in ("last.pt", "best.pt", "log.csv", "summary.json", "curve.png"):
                (out / f).unlink(missing_ok=True)
    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[torch.device(device).index] if device.startswith("cuda") else None)

    in_memory = cfg.in_memory == "yes" or (cfg.in_memory == "auto" and DeviceSplit.fits(cfg.dataset, device))
    if in_memory:
        train_split = DeviceSplit(cfg.dataset, "train", device, seed=cfg.seed)
        eval_split = DeviceSplit(cfg.dataset, "eval", device, seed=cfg.seed)
        def train_batches(epoch):  # noqa: E306
            return train_split.batches(cfg.batch, epoch)
        def eval_batches():  # noqa: E306
            return eval_split.batches(cfg.batch)
        n_train = len(train_split)
    else:
        stream = StoreStream(cfg.dataset, "train", seed=cfg.seed)
        evals = StoreStream(cfg.dataset, "eval", seed=cfg.seed, shuffle=False)

        def train_batches(epoch):
            stream.set_epoch(epoch)
            return stream.device_batches(device, cfg.batch, cfg.workers)

        def eval_batches():
            return evals.device_batches(device, cfg.batch, cfg.workers)
        n_train = len(stream)

    tb = None
    if is_main:
        try:
            from torch.utils.tensorboard import SummaryWriter

            tb = SummaryWriter(str(out / "tb"))
        except Exception:  # TensorBoard is optional
            tb = None
    log_path = out / "log.csv"
    fields = ["epoch", "step", "train_loss", "eval_loss", "best_eval_loss", "epoch_seconds",
              "train_samples_per_s", "elapsed_seconds"]
    if is_main:  # on resume, the log is rewritten from the checkpoint's history
        with open(log_path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(fields)
            w.writerows([h[k] for k in fields] for h in history)

    def checkpoint(name: str, epoch: int, model_state=None):
        state = {"model_state": model.state_dict() if model_state is None else model_state,
                 "config": {**dataclasses.asdict(cfg), "model_key": json.loads(json.dumps(cfg.model_key())),
                            "grid_shape": list(grid_shape), "dof": int(robot["dof"])},
                 "dataset": {"path": cfg.dataset, "spec": spec.to_dict(),
                             "content_key": spec.content_key(), "robot": robot},
                 "epoch": epoch, "step": step, "best_loss": best_loss, "best_epoch": best_epoch,
                 "history": history}
        if model_state is None:
            state["optimizer_state"] = opt.state_dict()
        tmp = out / f".{name}.tmp"
        torch.save(state, tmp)
        os.replace(tmp, out / name)

    best_state = None  # the best epoch's parameters, on the device, while not yet on disk

    def save(epoch: int):
        nonlocal best_state
        if best_state is not None:
            checkpoint("best.pt", best_epoch, best_state)
            best_state = None
        checkpoint("last.pt", epoch)

    from tqdm import tqdm

    elapsed0 = history[-1]["elapsed_seconds"] if history else 0.0
    t_start = time.perf_counter()
    bar = tqdm(total=None, unit="epoch", disable=not (cfg.progress and is_main), desc="train",
               initial=start_epoch)
    stopped = "epochs"
    epoch = start_epoch - 1
    for epoch in range(start_epoch, cfg.epochs):
        t0 = time.perf_counter()
        net.train()
        tot, cnt = torch.zeros((), device=device), torch.zeros((), device=device)
        with _join(net, world):  # ranks may hold a few samples more or fewer
            for x, y, _ in train_batches(epoch):
                out_ = net(x)
                loss = _loss(cfg, out_, y)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                step += 1
                tot += loss.detach() * len(x)
                cnt += len(x)
        train_loss = _all_mean(tot, cnt, world)
        net.eval()
        tot, cnt = torch.zeros((), device=device), torch.zeros((), device=device)
        with torch.no_grad():
            for x, y, _ in eval_batches():
                tot += _loss(cfg, model(x), y) * len(x)  # no DDP collectives: ranks may differ in count
                cnt += len(x)
        eval_loss = _all_mean(tot, cnt, world)
        secs = time.perf_counter() - t0
        improved = eval_loss < best_loss
        if improved:
            best_loss, best_epoch = eval_loss, epoch
        elapsed = elapsed0 + time.perf_counter() - t_start
        row = {"epoch": epoch, "step": step, "train_loss": train_loss, "eval_loss": eval_loss,
               "best_eval_loss": best_loss, "epoch_seconds": secs,
               "train_samples_per_s": n_train * world / secs, "elapsed_seconds": elapsed}
        history.append(row)
        if is_main:
            with open(log_path, "a", newline="") as f:
                csv.writer(f).writerow([row[k] for k in fields])
            if tb is not None:
                tb.add_scalar("loss/train", train_loss, epoch)
                tb.add_scalar("loss/eval", eval_loss, epoch)
            if improved:
                best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
            if (epoch + 1) % cfg.save_every == 0:
                save(epoch)
            bar.update(1)
            bar.set_postfix(train=f"{train_loss:.4g}", eval=f"{eval_loss:.4g}", best=best_epoch)
        if epoch - best_epoch >= cfg.patience:
            stopped = "early stop"
            break
        if cfg.max_minutes is not None and elapsed >= 60 * cfg.max_minutes:
            stopped = "time budget"
            break
    bar.close()
    if is_main and history and (epoch + 1) % cfg.save_every:
        save(epoch)
    if tb is not None:
        tb.close()
    summary = {"run": str(out), "epochs": len(history), "last_epoch": epoch, "best_epoch": best_epoch,
               "best_eval_loss": best_loss, "stopped": stopped, "steps": step,
               "seconds": history[-1]["elapsed_seconds"] if history else 0.0,
               "in_memory": bool(in_memory), "world_size": world, "rank": rank,
               "device": device}
    if is_main and history:
        _plot_curve(history, out / "curve.png",
                    f"{spec.robot}: {cfg.model} ({cfg.loss}), {len(ds.split()[0])} training samples")
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
