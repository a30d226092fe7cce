"""torchrun's process group, for the build and the trainer: which rank this is, joining the
group, and rank 0's object on every rank. Outside torchrun (``WORLD_SIZE`` unset or 1) every
function answers for one process and nothing is initialised.

    rank, world, local = join("gloo")     # (0, 1, 0) outside torchrun
    todo = broadcast(todo, world)         # rank 0's value everywhere
"""

from __future__ import annotations

import os

__all__ = ["join", "rank_world", "broadcast", "rank_device"]


def join(backend: str = "gloo") -> tuple[int, int, int]:
    """(rank, world size, local rank), joining torchrun's process group with ``backend``
    (``nccl`` for CUDA tensors, ``gloo`` for objects and CPU tensors) when there are several."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, 0
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group(backend)
    return dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0"))


def rank_world() -> tuple[int, int]:
    """(rank, world size) of the joined group, (0, 1) when none is."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def broadcast(obj, world: int):
    """Rank 0's ``obj`` on every rank (an exception object on rank 0 reaches all)."""
    if world <= 1:
        return obj
    import torch.distributed as dist

    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def rank_device(device: str, local: int, world: int) -> str:
    """The device of local rank ``local``: ``auto``/``cuda`` name its own GPU under torchrun."""
    if world > 1 and device in ("auto", "cuda"):
        import torch

        if torch.cuda.is_available():
            return f"cuda:{local % torch.cuda.device_count()}"
    return device
