"""Where a figure comes from: the device a command resolves to, the card's name, and the
commit of the code that ran. Every report, benchmark and figure names all three.

    from factory.devices import card, git_commit, resolve_device
    card(resolve_device("auto"))        # 'NVIDIA H100 80GB HBM3' or 'CPU x86_64'
"""

from __future__ import annotations

import subprocess
from pathlib import Path

__all__ = ["resolve_device", "card", "git_commit", "command_line"]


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


def card(device: str) -> str:
    """The hardware behind ``device``: the GPU's name, or ``CPU <processor>``."""
    import torch

    if str(device).startswith("cuda"):
        return torch.cuda.get_device_name(torch.device(device))
    import platform

    return f"CPU {platform.processor() or platform.machine()}"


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
