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
import functools
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F

from factory.devices import bf16_native, resolve_device
from factory.distributed import join
from factory.files import atomic_file, atomic_write_text

from .data import DeviceSplit, StoreStream, open_for_training
from .models import (
    BOX_LEGACY_PER_LINK,
    BOX_PER_LINK,
    IMPLICIT_NEAR_SURFACE,
    IMPLICIT_QUERIES,
    KEYPOINT_MODELS,
    KIN_LEGACY_POSES,
    KIN_POSES,
    build_model,
)
from .options import AMPS, COMPILERS, LOSSES, OPTIMIZERS, SCHEDULES

__all__ = ["TrainConfig", "train", "load_checkpoint", "LOSSES", "CheckpointError", "bf16_native", "effective_amp",
           "recipe", "RECIPE_KEYS"]

log = logging.getLogger(__name__)

#: rows of the eval split each epoch's eval loss takes by default (its first ones): the whole split of the
#: paper's 100k stores; a 1M store's 100k would cost implicit ~20 s an epoch on an H100
EVAL_ROWS = 10_000

# Fields added after the first checkpoints: in a run's model key only when not at their default,
# so runs made before them still resume.
_LATER_KEYS = {"train_samples": None, "optimizer": "adam", "weight_decay": 0.0, "schedule": "constant",
               "warmup": 0, "decay_epochs": None, "amp": "off", "poses": None,
               "boxes_per_link": None, "queries": None, "near_surface": None, "eval_rows": EVAL_ROWS,
               "compile": "off"}


def _stored_key(key: dict) -> dict:
    """A checkpoint's model key (or config) with what it predates filled in (kin before poses
    took 5, box before boxes_per_link swept one box a link)."""
    if key.get("model") == "kin" and "poses" not in key:
        return {**key, "poses": KIN_LEGACY_POSES}
    if key.get("model") == "box" and "boxes_per_link" not in key:
        return {**key, "boxes_per_link": BOX_LEGACY_PER_LINK}
    return key


class CheckpointError(ValueError):
    """A checkpoint that cannot be used for what was asked; the message says why."""


@dataclass(frozen=True)
class TrainConfig:
    dataset: str
    out: str = "runs/run"
    model: str = "paper"            # paper | fc | conv
    loss: str | None = None         # default: mse for paper, bce for fc, bce_dice for conv
    epochs: int = 100_000           # upper bound; early stopping ends runs first (0: the model as built, scored once)
    patience: int = 100             # epochs without a lower eval loss before stopping
    batch: int = 100
    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    seed: int = 0
    device: str = "auto"
    workers: int = 0                # DataLoader workers for the streaming path
    in_memory: str = "auto"         # auto | yes | no: load the packed split onto the device
    max_minutes: float | None = None  # wall-clock budget: no step starts after it (several ranks: the epoch ends)
    hidden: tuple[int, ...] | None = None  # FC widths; None: the paper's (or the conv default)
    poses: int | None = None        # kin: poses per motion whose keypoints it takes (None: KIN_POSES)
    boxes_per_link: int | None = None  # box: in its sweep (None: BOX_PER_LINK)
    queries: int | None = None      # implicit: voxels a training step asks for (None: IMPLICIT_QUERIES)
    near_surface: float | None = None  # implicit: of them, drawn by the surface (None: IMPLICIT_NEAR_SURFACE)
    save_every: int = 1             # write last.pt (and best.pt, if it changed) every this many epochs
    train_samples: int | None = None  # train on the first N of the train split (None: all of it)
    eval_rows: int | None = EVAL_ROWS  # each epoch's eval loss on the first N of the eval split (None or 0: all)
    pos_weight: float = 20.0        # for loss=conservative: weight of on voxels in BCE
    optimizer: str = "adam"         # adam (the paper's) | adamw (decoupled weight decay)
    weight_decay: float = 0.0
    schedule: str = "constant"      # constant | cosine: to zero at decay_epochs or max_minutes, the sooner
    warmup: int = 0                 # steps of linear warm-up before the schedule
    decay_epochs: int | None = None  # cosine's horizon in epochs (None: `epochs`)
    amp: str = "off"                # off | bf16: forward and loss under bfloat16 autocast
    tf32: bool = True               # CUDA: TF32 tensor-core matmuls and convolutions (False: strict FP32)
    cuda_graph: bool = False        # CUDA: each full-size step replayed from a CUDA graph (GraphedStep)
    compile: str = "off"            # off | inductor | eager: the training forward through torch.compile (COMPILERS)
    resume: bool = False
    overwrite: bool = False         # replace a finished or partial run in ``out``
    progress: bool = True
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.model in KEYPOINT_MODELS and self.poses is None:  # recorded: a checkpoint rebuilds its inputs
            object.__setattr__(self, "poses", KIN_POSES)
        if self.model not in KEYPOINT_MODELS and self.poses is not None:
            raise ValueError(f"--poses is the kin, box and implicit models' (keypoints of that many poses); --model is "
                             f"{self.model!r}")
        if self.model == "box" and self.boxes_per_link is None:  # recorded: a checkpoint rebuilds them
            object.__setattr__(self, "boxes_per_link", BOX_PER_LINK)
        if self.model != "box" and self.boxes_per_link is not None:
            raise ValueError(f"--boxes-per-link is the box model's; --model is {self.model!r}")
        for name, default in (("queries", IMPLICIT_QUERIES), ("near_surface", IMPLICIT_NEAR_SURFACE)):
            if self.model == "implicit" and getattr(self, name) is None:  # recorded: a resume draws the same voxels
                object.__setattr__(self, name, default)
            if self.model != "implicit" and getattr(self, name) is not None:
                raise ValueError(f"--{name.replace('_', '-')} is the implicit model's; --model is {self.model!r}")
        if self.near_surface is not None and not 0 <= self.near_surface <= 1:
            raise ValueError(f"Expected --near-surface in [0, 1]. Got {self.near_surface}")
        if self.queries is not None and self.queries < 1:
            raise ValueError(f"Expected --queries >= 1. Got {self.queries}")
        if self.boxes_per_link is not None and self.boxes_per_link < 1:
            raise ValueError(f"Expected --boxes-per-link >= 1. Got {self.boxes_per_link}")
        if self.loss is None:
            object.__setattr__(self, "loss", {"paper": "mse", "conv": "bce_dice"}.get(self.model, "bce"))
        if self.loss not in LOSSES:
            raise ValueError(f"Expected --loss one of {', '.join(LOSSES)}. Got {self.loss!r}")
        if self.model == "paper" and self.loss != "mse":
            raise ValueError("the paper's network ends in ReLU and trains with --loss mse; "
                             "use --model conv for the other losses")
        if self.model != "paper" and self.loss == "mse":
            raise ValueError(f"--model {self.model} outputs logits; use --loss bce, bce_dice "
                             "or conservative")
        for name, allowed in (("optimizer", OPTIMIZERS), ("schedule", SCHEDULES), ("amp", AMPS),
                              ("compile", COMPILERS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"Expected --{name} one of {', '.join(allowed)}. Got {getattr(self, name)!r}")
        if self.compile != "off" and self.cuda_graph:
            raise ValueError("--compile and --cuda-graph: choose one (a compiled step is not captured)")
        if self.decay_epochs is not None and self.decay_epochs < 1:
            raise ValueError(f"Expected --decay-epochs >= 1. Got {self.decay_epochs}")
        if self.weight_decay < 0 or self.warmup < 0 or self.lr <= 0:
            raise ValueError(f"Expected --lr > 0, --weight-decay >= 0 and --warmup >= 0. Got {self.lr}, "
                             f"{self.weight_decay}, {self.warmup}")
        if self.optimizer == "adam" and self.weight_decay:
            raise ValueError("--weight-decay needs --optimizer adamw (Adam's L2 penalty is not offered)")
        if int(self.epochs) < 0:
            raise ValueError(f"Expected --epochs >= 0. Got {self.epochs}")
        for name in ("patience", "batch"):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"Expected --{name} > 0. Got {getattr(self, name)}")
        if self.eval_rows is not None and self.eval_rows < 0:
            raise ValueError(f"Expected --eval-rows >= 0 (0: the whole eval split). Got {self.eval_rows}")
        if self.eval_rows == 0:
            object.__setattr__(self, "eval_rows", None)
        if self.train_samples is not None and self.train_samples < 1:
            raise ValueError(f"Expected train_samples >= 1 (or None: the whole train split). Got {self.train_samples}")
        object.__setattr__(self, "betas", tuple(self.betas))
        object.__setattr__(self, "hidden", None if self.hidden is None else tuple(int(h) for h in self.hidden))

    def model_key(self) -> dict:
        """What must match for a resume to continue the same run."""
        key = {k: getattr(self, k) for k in ("model", "loss", "batch", "lr", "betas", "eps",
                                              "seed", "pos_weight", "hidden")}
        key.update({k: getattr(self, k) for k, default in _LATER_KEYS.items() if getattr(self, k) != default})
        return key


#: what a training learns with, of a recipe (a :data:`~training.options.VARIANTS` entry) and the defaults
#: it leaves: what a study records in its folder and keeps when it resumes, so that a default changed
#: later does not mix two recipes in one study
RECIPE_KEYS = ("loss", "batch", "lr", "optimizer", "weight_decay", "schedule", "warmup", "amp", "queries",
               "near_surface")


def recipe(variant: dict) -> dict:
    """``variant``'s :data:`RECIPE_KEYS` with the defaults filled in (those a model does not take
    left out, and an untrained one's training-step draws)."""
    cfg = TrainConfig(dataset="-", **variant)
    untrained = cfg.epochs == 0
    return {k: getattr(cfg, k) for k in RECIPE_KEYS
            if getattr(cfg, k) is not None and not (untrained and k in ("queries", "near_surface"))}


def set_tf32(enabled: bool) -> tuple[bool, bool]:
    """TF32 tensor-core matmuls and convolutions on or off (CUDA); returns the flags before."""
    was = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = enabled
    return was


def make_optimizer(cfg: TrainConfig, model: torch.nn.Module, device) -> torch.optim.Optimizer:
    """The paper's Adam (or AdamW); on CUDA the fused implementation (one kernel for all
    parameters) and, unless ``cfg.tf32`` is off, TF32 matmuls and convolutions."""
    cuda = torch.device(device).type == "cuda"
    if cuda:
        set_tf32(cfg.tf32)
    # a graphed step captures the optimizer's too: its step counts stay on the device (the
    # fused kernel's arithmetic is the same either way)
    extra = {"capturable": True} if cuda and cfg.cuda_graph else {}
    if cfg.optimizer == "adamw":
        return torch.optim.AdamW(model.parameters(), lr=cfg.lr, betas=cfg.betas, eps=cfg.eps,
                                 weight_decay=cfg.weight_decay, fused=cuda, **extra)
    return torch.optim.Adam(model.parameters(), lr=cfg.lr, betas=cfg.betas, eps=cfg.eps, fused=cuda, **extra)


@dataclass
class Schedule:
    """The learning rate at a step: linear warm-up over ``cfg.warmup`` steps, then constant or a
    cosine to zero at the horizon, ``total_steps`` steps or ``budget_s`` seconds of training,
    whichever is nearer. A function of (step, elapsed seconds) only, so a resumed run continues
    it from the checkpoint's step and time. The trainer passes the elapsed time at the start of
    each epoch, agreed by all ranks, so DDP ranks step with the same rate."""

    cfg: TrainConfig
    total_steps: int
    budget_s: float | None = None

    def __call__(self, step: int, elapsed: float = 0.0) -> float:
        cfg = self.cfg
        if step < cfg.warmup:
            return cfg.lr * (step + 1) / cfg.warmup
        if cfg.schedule == "constant":
            return cfg.lr
        done = (step - cfg.warmup) / max(1, self.total_steps - cfg.warmup)
        if self.budget_s:
            done = max(done, elapsed / self.budget_s)
        return 0.5 * cfg.lr * (1 + math.cos(math.pi * min(1.0, done)))

    @classmethod
    def for_run(cls, cfg: TrainConfig, n_train: int) -> Schedule:
        steps = (cfg.decay_epochs or cfg.epochs) * math.ceil(n_train / cfg.batch)
        return cls(cfg, steps, None if cfg.max_minutes is None else 60 * cfg.max_minutes)


def effective_amp(cfg: TrainConfig, device) -> str:
    """The autocast a run takes on ``device``: ``cfg.amp``, but ``off`` where bf16 is not native."""
    return "bf16" if cfg.amp == "bf16" and bf16_native(device) else "off"


def _autocast(cfg: TrainConfig, device, cache: bool = True):
    """The run's autocast; ``cache=False`` inside a CUDA graph's capture (no weight-cast cache)."""
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16, cache_enabled=cache,
                          enabled=effective_amp(cfg, device) == "bf16")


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
    """(rank, world, this rank's device): under torchrun each rank joins the group (NCCL on
    CUDA) and takes its own GPU."""
    use_cuda = device != "cpu" and torch.cuda.is_available()
    rank, world, local = join("nccl" if use_cuda else "gloo")
    if world > 1 and use_cuda:
        torch.cuda.set_device(local)
        device = f"cuda:{local}"
    return rank, world, device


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


def _agreed(seconds: float, world: int) -> float:
    """The largest of the ranks' ``seconds`` (this one's alone without DDP)."""
    if world <= 1:
        return seconds
    import torch.distributed as dist

    t = torch.tensor([seconds], dtype=torch.float64,
                     device="cuda" if dist.get_backend() == "nccl" else "cpu")
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return float(t[0])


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


class RunFolder:
    """A run's folder: its checkpoints, ``log.csv`` and (optional) TensorBoard events. Only the
    main rank writes."""

    FIELDS = ["epoch", "step", "train_loss", "eval_loss", "best_eval_loss", "epoch_seconds",
              "train_samples_per_s", "elapsed_seconds"]

    def __init__(self, cfg: TrainConfig, is_main: bool):
        self.path, self.cfg, self.is_main = Path(cfg.out), cfg, is_main
        if is_main:
            self.path.mkdir(parents=True, exist_ok=True)
        self.tb = None

    def resume_state(self, spec, device) -> dict | None:
        """``last.pt`` when resuming (checked against this config and store); None for a
        fresh run, after clearing a replaced one."""
        last = self.path / "last.pt"
        if self.cfg.resume and last.exists():
            ck = load_checkpoint(last, map_location=device)
            if _stored_key(ck["config"]["model_key"]) != json.loads(json.dumps(self.cfg.model_key())):
                raise CheckpointError(f"{last}: made with {ck['config']['model_key']}, "
                                      f"not {self.cfg.model_key()}; use another --out or drop --resume")
            if ck["dataset"]["content_key"] != spec.content_key():
                raise CheckpointError(f"{last}: trained on another dataset "
                                      f"({ck['dataset']['spec']['robot']}); use another --out")
            return ck
        if last.exists():
            if not self.cfg.overwrite:
                raise CheckpointError(f"{self.path} already holds a run; pass --resume to continue it or "
                                      "--overwrite to replace it")
            if self.is_main:
                for f in ("last.pt", "best.pt", "log.csv", "summary.json", "curve.png"):
                    (self.path / f).unlink(missing_ok=True)
        return None

    def open_log(self, history: list[dict]) -> None:
        """``log.csv`` from the history so far (a resume rewrites it), and TensorBoard."""
        if not self.is_main:
            return
        with open(self.path / "log.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(self.FIELDS)
            w.writerows([h[k] for k in self.FIELDS] for h in history)
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(self.path / "tb"))
        except Exception:  # TensorBoard is optional
            self.tb = None

    def log(self, row: dict) -> None:
        with open(self.path / "log.csv", "a", newline="") as f:
            csv.writer(f).writerow([row[k] for k in self.FIELDS])
        if self.tb is not None:
            self.tb.add_scalar("loss/train", row["train_loss"], row["epoch"])
            self.tb.add_scalar("loss/eval", row["eval_loss"], row["epoch"])

    def save(self, name: str, state: dict) -> None:
        with atomic_file(self.path / name) as f:
            torch.save(state, f)

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


@dataclass
class Batches:
    """Where an epoch's batches come from: the split on the device, or the store's stream."""

    train: object            # epoch -> iterable of (x, y, rows)
    eval: object             # () -> iterable of (x, y, rows)
    n_train: int
    in_memory: bool


def make_batches(cfg: TrainConfig, device) -> Batches:
    train_rows, eval_rows = open_for_training(cfg.dataset).split()
    eval_limit = cfg.eval_rows if cfg.eval_rows is not None and cfg.eval_rows < len(eval_rows) else None
    n = (cfg.train_samples or len(train_rows)) + (eval_limit or len(eval_rows))  # the rows loaded
    in_memory = cfg.in_memory == "yes" or (cfg.in_memory == "auto" and DeviceSplit.fits(cfg.dataset, device, samples=n))
    if in_memory:
        tr = DeviceSplit(cfg.dataset, "train", device, seed=cfg.seed, limit=cfg.train_samples)
        ev = DeviceSplit(cfg.dataset, "eval", device, seed=cfg.seed, limit=eval_limit)
        return Batches(lambda epoch: tr.batches(cfg.batch, epoch), lambda: ev.batches(cfg.batch), len(tr), True)
    stream = StoreStream(cfg.dataset, "train", seed=cfg.seed, limit=cfg.train_samples)
    evals = StoreStream(cfg.dataset, "eval", seed=cfg.seed, shuffle=False, limit=eval_limit)

    def train_batches(epoch):
        stream.set_epoch(epoch)
        return stream.device_batches(device, cfg.batch, cfg.workers)

    return Batches(train_batches, lambda: evals.device_batches(device, cfg.batch, cfg.workers),
                   len(stream), False)


def _forward(net, x, rows):
    """``net(x)``, told the store ``rows`` of ``x`` when it keeps work per row (``takes_rows``:
    box's sweeps)."""
    return net(x, rows) if getattr(getattr(net, "module", net), "takes_rows", False) else net(x)


def _train_pair(cfg: TrainConfig, net, x, y, rows, step: int):
    """(output, target) of a training step. implicit learns from ``cfg.queries`` voxels of each
    sample a step (:func:`near_surface_queries`), drawn from (seed, step) and the targets alone,
    so a resumed run draws the same ones; the other models answer every voxel."""
    if not cfg.queries:
        return _forward(net, x, rows), y
    g = torch.Generator(y.device).manual_seed(cfg.seed * 1_000_003 + step)
    index = near_surface_queries(y, getattr(net, "module", net).grid_shape, cfg.queries, g, cfg.near_surface)
    return net(x, index), y.gather(1, index)


def near_surface_queries(y: torch.Tensor, grid_shape, count: int, generator: torch.Generator,
                         near: float = IMPLICIT_NEAR_SURFACE) -> torch.Tensor:
    """``(B, count)`` voxel indices for each sample of targets ``y`` ``(B, voxels)``: a fraction
    ``near`` of them drawn among the voxels within one voxel (of 26 neighbours) of a voxel of the
    other value, the rest uniform over the grid (a sample with no surface draws all uniform)."""
    B = len(y)
    v = y.view(B, 1, *grid_shape).float()
    surface = (F.max_pool3d(v, 3, 1, 1) != -F.max_pool3d(-v, 3, 1, 1)).view(B, -1)
    k = round(count * near)
    drawn = torch.multinomial(surface.float() + 1e-6, k, replacement=True, generator=generator) if k else None
    uniform = torch.randint(y.shape[1], (B, count - k), generator=generator, device=y.device)
    return uniform if drawn is None else torch.cat([drawn, uniform], dim=1)


def train_epoch(cfg: TrainConfig, net, opt, batches, world: int, *, lr=None, step: int = 0,
                deadline: float | None = None, stepper=None) -> tuple[float, int, int]:
    """One pass over the training batches: ``(mean loss over ranks, steps taken, samples seen
    here)``. ``lr``: a function of the global step (from ``step``) that sets the learning rate
    before each step. ``deadline`` (``time.perf_counter()``; one process only: ranks would have
    to agree): no step starts after it, but the first. ``stepper``: what takes a step
    (:class:`EagerStep` unless given; a :class:`GraphedStep` lives across epochs)."""
    net.train()
    device = next(net.parameters()).device
    stepper = stepper or EagerStep(cfg, net, opt)
    tot, steps, seen = torch.zeros((), device=device), 0, 0
    with _join(net, world):  # ranks may hold a few samples more or fewer
        for x, y, rows in batches:
            if steps and deadline is not None and time.perf_counter() >= deadline:
                break
            if lr is not None:
                for group in opt.param_groups:
                    group["lr"] = lr(step + steps)
            loss = stepper(x, y, rows, step + steps)
            steps += 1
            seen += len(x)
            tot += loss * len(x)
    return _all_mean(tot, torch.tensor(float(seen), device=device), world), steps, seen


class EagerStep:
    """One training step, op by op: the loss of ``(x, y)``, its gradients, the optimizer's step;
    returns the loss (detached)."""

    def __init__(self, cfg: TrainConfig, net, opt):
        self.cfg, self.net, self.opt = cfg, net, opt
        self.device = next(net.parameters()).device
        # compiled: the forward alone (the module keeps its parameters and state_dict; Warp's launches stay outside)
        self.forward = net if cfg.compile == "off" else torch.compile(net, backend=cfg.compile)

    def __call__(self, x, y, rows, step: int) -> torch.Tensor:
        with _autocast(self.cfg, self.device):
            loss = _loss(self.cfg, *_train_pair(self.cfg, self.forward, x, y, rows, step))
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        return loss.detach()


class GraphedStep(EagerStep):
    """The same step, captured once into a CUDA graph and replayed for every batch of the
    run's batch size (the host launches one graph, not each kernel: a small model's step is
    otherwise bound by the host's launches). The first :data:`GRAPH_WARMUP` steps run op by op
    on a side stream (as capture requires), a batch of another size (an epoch's last) op by op
    too; replays compute what those would. Only where every step is the same work:
    :func:`graphable`."""

    def __init__(self, cfg: TrainConfig, net, opt):
        super().__init__(cfg, net, opt)
        self.graph, self.taken, self.side = None, 0, torch.cuda.Stream(self.device)

    def __call__(self, x, y, rows, step: int) -> torch.Tensor:
        if len(x) != self.cfg.batch:
            return super().__call__(x, y, rows, step)
        if self.graph is None and self.taken < GRAPH_WARMUP:
            self.side.wait_stream(torch.cuda.current_stream(self.device))
            with torch.cuda.stream(self.side):
                loss = super().__call__(x, y, rows, step)
            torch.cuda.current_stream(self.device).wait_stream(self.side)
            self.taken += 1
            return loss
        if self.graph is None:
            self._capture(x, y)
        self.x.copy_(x)
        self.y.copy_(y)
        self.graph.replay()
        return self.loss.clone()

    def _capture(self, x, y) -> None:
        self.x, self.y = x.clone(), y.clone()
        self.opt.zero_grad(set_to_none=True)  # the graph's backward makes the gradients it steps with
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph), _autocast(self.cfg, self.device, cache=False):
            loss = _loss(self.cfg, self.net(self.x), self.y)
            loss.backward()
            self.opt.step()
        self.loss = loss.detach()


def check_compiler(compile: str, device) -> None:
    """Refuses, in one line, ``--compile inductor`` where inductor cannot build its kernels: without
    Triton on CUDA, without the C++ compiler it calls on the CPU."""
    import importlib.util
    import shutil

    if compile != "inductor":
        return
    if torch.device(device).type == "cuda":
        missing = None if importlib.util.find_spec("triton") else "Triton (torch's CUDA wheels bring it)"
    else:
        from torch._inductor import config

        cxx = config.cpp.cxx[-1]
        missing = None if shutil.which(cxx) else f"a C++ compiler ({cxx} not found; $CXX names another)"
    if missing:
        raise ValueError(f"--compile inductor needs {missing} on {device}: install it, or train with "
                         "--compile eager or without --compile")


def _stepper(cfg: TrainConfig, net, opt, device, world: int, *, main: bool):
    """The run's :class:`GraphedStep` where ``cuda_graph`` is asked for and :func:`graphable`
    allows it (where it does not, a line says why); an :class:`EagerStep` whose forward is
    compiled where ``compile`` is asked for; else None (op by op)."""
    if not cfg.cuda_graph:  # a compiled forward made once, for every epoch
        return None if cfg.compile == "off" else EagerStep(cfg, net, opt)
    why = graphable(cfg, net, device, world)
    if why is None:
        return GraphedStep(cfg, net, opt)
    if main:
        log.warning("--cuda-graph: the steps run op by op (a graph needs %s)", why)
    return None


GRAPH_WARMUP = 3  # op-by-op steps before a GraphedStep captures (CUDA's and cuBLAS's lazy set-up)


def scheduled(cfg: TrainConfig) -> bool:
    """Whether the run's learning rate changes from step to step (a warm-up or a decay)."""
    return cfg.schedule != "constant" or bool(cfg.warmup)


def graphable(cfg: TrainConfig, net, device, world: int = 1) -> str | None:
    """What replaying a run's steps from a CUDA graph needs and the run lacks, or None: they can on one CUDA
    device, at a constant learning rate (a captured step keeps the one it was captured with), for a
    model that answers every voxel from ``x`` alone (implicit's queries are drawn per step)."""
    model = getattr(net, "module", net)
    for why, bad in (("a CUDA device", torch.device(device).type != "cuda"),
                     ("one process", world > 1), ("a constant learning rate", scheduled(cfg)),
                     (f"fixed inputs ({cfg.model} draws its queries or rows per step)", bool(cfg.queries)
                      or getattr(model, "takes_rows", False))):
        if bad:
            return why
    return None


@torch.no_grad()
def eval_loss(cfg: TrainConfig, model, batches, world: int) -> float:
    """Mean loss over the evaluation batches (and ranks)."""
    model.eval()
    device = next(model.parameters()).device
    tot, cnt = torch.zeros((), device=device), torch.zeros((), device=device)
    for x, y, rows in batches:
        with _autocast(cfg, device):  # no DDP collectives: ranks may differ in count
            tot += _loss(cfg, _forward(model, x, rows), y).float() * len(x)
        cnt += len(x)
    return _all_mean(tot, cnt, world)


@dataclass
class _State:
    """What a checkpoint carries besides the parameters, and what the loop updates."""

    history: list = field(default_factory=list)
    epoch: int = -1
    step: int = 0
    best_loss: float = math.inf
    best_epoch: int = -1
    best_params: dict | None = None  # the best epoch's parameters on the device, not yet on disk


@dataclass
class _Parts:
    """What one run trains and where it writes."""

    cfg: TrainConfig
    model: torch.nn.Module
    opt: torch.optim.Optimizer
    ds: object  # factory.Dataset
    run: RunFolder


def _checkpoint(p: _Parts, st: _State, epoch: int, params=None) -> dict:
    """``last.pt``'s content (``params`` None: the model's, with the optimizer state) or
    ``best.pt``'s (``params``: the best epoch's, no optimizer state)."""
    cfg, spec, robot = p.cfg, p.ds.spec, p.ds.robot
    state = {"model_state": p.model.state_dict() if params is None else params,
             "config": {**dataclasses.asdict(cfg), "model_key": json.loads(json.dumps(cfg.model_key())),
                        "grid_shape": list(robot.shape), "dof": robot.dof},
             "dataset": {"path": cfg.dataset, "spec": spec.to_dict(),
                         "content_key": spec.content_key(), "robot": robot.to_attrs()},
             "epoch": epoch, "step": st.step, "best_loss": st.best_loss, "best_epoch": st.best_epoch,
             "history": st.history}
    if params is None:
        state["optimizer_state"] = p.opt.state_dict()
    return state


def _save(p: _Parts, st: _State, epoch: int) -> None:
    """``best.pt`` (if the best changed since the last save) and ``last.pt``."""
    if st.best_params is not None:
        p.run.save("best.pt", _checkpoint(p, st, st.best_epoch, params=st.best_params))
        st.best_params = None
    p.run.save("last.pt", _checkpoint(p, st, epoch))


def _stop_reason(cfg: TrainConfig, st: _State, elapsed: float) -> str | None:
    if st.epoch - st.best_epoch >= cfg.patience:
        return "early stop"
    if cfg.max_minutes is not None and elapsed >= 60 * cfg.max_minutes:
        return "time budget"
    return None


def _start(cfg: TrainConfig, rank: int, device) -> tuple[_Parts, _State]:
    """The model, optimizer and run folder of a fresh run, or of the one ``last.pt`` resumes."""
    ds = open_for_training(cfg.dataset)
    run = RunFolder(cfg, is_main=rank == 0)
    torch.manual_seed(cfg.seed)
    model = build_model(cfg.model, ds.robot.dof, ds.robot.shape, cfg.hidden, ds.spec, poses=cfg.poses,
                        boxes_per_link=cfg.boxes_per_link).to(device)
    opt = make_optimizer(cfg, model, device)
    st = _State()
    ck = run.resume_state(ds.spec, device)
    if ck is not None:
        model.load_state_dict(ck["model_state"])
        opt.load_state_dict(ck["optimizer_state"])
        for group in opt.param_groups:  # the run's own choice, not the checkpoint's
            group.update({k: v for k, v in opt.defaults.items() if k in ("capturable", "fused")})
        st = _State(ck["history"], ck["epoch"], ck["step"], ck["best_loss"], ck["best_epoch"])
    run.open_log(st.history)
    if cfg.amp != effective_amp(cfg, device) and run.is_main:
        log.info("bf16 autocast off: %s computes bfloat16 without native support, slower than float32", device)
    return _Parts(cfg, model, opt, ds, run), st


def train(cfg: TrainConfig) -> dict:
    """Train to early stop (or ``epochs``/``max_minutes``). Returns a summary dict."""
    from tqdm import tqdm

    rank, world, device = _setup_distributed(resolve_device(cfg.device))
    check_compiler(cfg.compile, device)  # before the run's folder is made
    parts, st = _start(cfg, rank, device)
    model, opt, run = parts.model, parts.opt, parts.run
    net = model if world <= 1 else torch.nn.parallel.DistributedDataParallel(
        model, device_ids=[torch.device(device).index] if device.startswith("cuda") else None)
    batches = make_batches(cfg, device)
    elapsed0, t_start = (st.history[-1]["elapsed_seconds"] if st.history else 0.0), time.perf_counter()
    first = st.epoch + 1
    # one process stops mid-epoch at the budget (the budget is the same for every model, whatever its epoch)
    deadline = (t_start + 60 * cfg.max_minutes - elapsed0) if cfg.max_minutes is not None and world <= 1 else None
    sched = Schedule.for_run(cfg, batches.n_train) if scheduled(cfg) else None
    stepper = _stepper(cfg, net, opt, device, world, main=run.is_main)
    bar = tqdm(total=cfg.epochs, unit="epoch", disable=not (cfg.progress and run.is_main), desc="train",
               initial=first)
    stopped = "epochs" if cfg.epochs else _untrained(parts, st, batches.eval(), world)
    for st.epoch in range(first, cfg.epochs):
        t0 = time.perf_counter()
        lr = None if sched is None else functools.partial(sched, elapsed=_agreed(
            elapsed0 + time.perf_counter() - t_start, world))
        train_loss, steps, seen = train_epoch(cfg, net, opt, batches.train(st.epoch), world, lr=lr, step=st.step,
                                              deadline=deadline, stepper=stepper)
        loss = eval_loss(cfg, model, batches.eval(), world)
        st.step += steps
        secs = time.perf_counter() - t0
        improved = loss < st.best_loss
        if improved:
            st.best_loss, st.best_epoch = loss, st.epoch
        elapsed = elapsed0 + time.perf_counter() - t_start
        row = {"epoch": st.epoch, "step": st.step, "train_loss": train_loss, "eval_loss": loss,
               "best_eval_loss": st.best_loss, "epoch_seconds": secs,
               "train_samples_per_s": seen * world / secs, "elapsed_seconds": elapsed}
        st.history.append(row)
        if run.is_main:
            run.log(row)
            if improved:
                st.best_params = {k: v.detach().clone() for k, v in model.state_dict().items()}
            if (st.epoch + 1) % cfg.save_every == 0:
                _save(parts, st, st.epoch)
            bar.update(1)
            bar.set_postfix(train=f"{train_loss:.4g}", eval=f"{loss:.4g}", best=st.best_epoch)
        stopped = _stop_reason(cfg, st, elapsed) or stopped
        if stopped != "epochs":
            break
    bar.close()
    summary = {"epochs": len(st.history) if cfg.epochs else 0, "last_epoch": st.epoch, "best_epoch": st.best_epoch,
               "best_eval_loss": st.best_loss, "stopped": stopped, "steps": st.step,
               "seconds": st.history[-1]["elapsed_seconds"] if st.history else 0.0,
               "in_memory": batches.in_memory, "world_size": world, "rank": rank, "device": device,
               "amp": effective_amp(cfg, device)}
    return _finish(parts, st, summary)


def _untrained(p: _Parts, st: _State, batches, world: int) -> str:
    """``epochs=0``: the model as built (implicit's: its geometry rule alone), its eval loss
    logged as epoch 0 and its parameters kept as the best; returns the stop reason."""
    if st.history:  # a finished run resumed: nothing to score again
        return "untrained"
    t0 = time.perf_counter()
    loss = eval_loss(p.cfg, p.model, batches, world)
    st.epoch, st.best_epoch, st.best_loss = 0, 0, loss
    st.history.append({"epoch": 0, "step": 0, "train_loss": math.nan, "eval_loss": loss, "best_eval_loss": loss,
                       "epoch_seconds": time.perf_counter() - t0, "train_samples_per_s": 0.0,
                       "elapsed_seconds": 0.0})
    if p.run.is_main:
        p.run.log(st.history[-1])
        st.best_params = {k: v.detach().clone() for k, v in p.model.state_dict().items()}
    return "untrained"


def _finish(p: _Parts, st: _State, summary: dict) -> dict:
    """The last checkpoints (where the last epoch, or a best not yet on disk, was not saved),
    the curve and the summary."""
    run, cfg, ds = p.run, p.cfg, p.ds
    if run.is_main and st.history and ((st.epoch + 1) % cfg.save_every or st.best_params is not None):
        _save(p, st, st.epoch)
    run.close()
    summary = {"run": str(run.path), **summary}
    if run.is_main and st.history:
        _plot_curve(st.history, run.path / "curve.png",
                    f"{ds.spec.robot}: {cfg.model} ({cfg.loss}), {len(ds.split()[0])} training samples")
        atomic_write_text(run.path / "summary.json", json.dumps(summary, indent=2))  # marks the run finished
    return summary
