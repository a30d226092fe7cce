"""Where a figure comes from: the device a command resolves to, the card's name, and the
commit of the code that ran. Every report, benchmark and figure names all three.

    from factory.devices import card, git_commit, resolve_device
    card(resolve_device("auto"))
    # 'NVIDIA H100 80GB HBM3', or 'CPU Intel(R) Xeon(R) Processor @ 2.00GHz, 2 cores, native bfloat16'
"""

from __future__ import annotations

import functools
import os
import platform
import subprocess
from pathlib import Path

__all__ = ["resolve_device", "card", "bf16_native", "git_commit", "command_line"]


def resolve_device(device: str) -> str:
    """``auto`` -> ``cuda:0`` when Warp and torch both see a GPU, else ``cpu``; ``cuda`` ->
    ``cuda:0``; a CUDA device that Warp or torch cannot see is an error."""
    import torch
    import warp as wp

    import kernels  # noqa: F401  (Warp set quiet before it initialises)

    wp.init()
    if device == "auto":
        return "cuda:0" if wp.get_cuda_device_count() > 0 and torch.cuda.is_available() else "cpu"
    if device == "cuda":
        device = "cuda:0"
    if device.startswith("cuda"):
        if wp.get_cuda_device_count() == 0 or not torch.cuda.is_available():
            raise ValueError(f"--device {device}: no CUDA device is visible to Warp and torch")
        idx = int(device.split(":")[1]) if ":" in device else 0
        if idx >= wp.get_cuda_device_count():
            raise ValueError(f"--device {device}: only {wp.get_cuda_device_count()} CUDA devices")
    elif device != "cpu":
        raise ValueError(f"Expected --device auto, cpu or cuda[:N]. Got {device!r}")
    return device


@functools.cache  # asked at every training step (the autocast): the answer is the machine's
def bf16_native(device) -> bool:
    """Whether ``device`` computes bfloat16 natively: a CUDA GPU that supports it, or a CPU with
    AVX512-BF16 or AMX (oneDNN's check). Elsewhere bfloat16 is emulated, several times slower
    than float32."""
    import torch

    d = torch.device(device)
    if d.type == "cuda":
        return torch.cuda.is_bf16_supported()
    check = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
    return d.type == "cpu" and check is not None and bool(check())


def _cpu_model() -> str:
    """The processor's model name (Linux: /proc/cpuinfo), else what ``platform`` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and value.strip():
                return value.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def card(device: str) -> str:
    """The hardware behind ``device``: the GPU's name, or ``CPU <model>, <N> cores[, native
    bfloat16]`` (the cores this process may use; whether the bf16 recipes' autocast is taken)."""
    import torch

    if str(device).startswith("cuda"):
        return torch.cuda.get_device_name(torch.device(device))
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return f"CPU {_cpu_model()}, {cores} cores" + (", native bfloat16" if bf16_native("cpu") else "")


def command_line() -> str:
    """The ``factory`` command this process runs, as a user would type it again."""
    import shlex
    import sys

    return "factory " + shlex.join(sys.argv[1:])


def git_commit() -> str:
    """The checkout's commit, and whether its tracked files differ from it (a figure made
    from a changed tree must not claim the commit alone); ``unknown`` outside a checkout."""
    def git(*args):
        return subprocess.run(["git", *args], capture_output=True, text=True, cwd=Path(__file__).parent,
                              timeout=10).stdout.strip()

    try:
        head = git("rev-parse", "HEAD") or "unknown"
        changed = head != "unknown" and git("status", "--porcelain", "--untracked-files=no")
        return f"{head} + uncommitted changes" if changed else head
    except Exception:
        return "unknown"
