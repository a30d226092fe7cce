"""Warp's set-up for every kernel module of this package: quiet unless ``FACTORY_VERBOSE``,
initialised once, and the module options each kernel module sets (``MODULE_OPTIONS``)."""

from __future__ import annotations

import os

import warp as wp

_BLOCK_DIM = 64  # CUDA threads per block: sawyer's kernel rate on an H100 is 90k samples/s at 64, 79k at 256

# Warp's start-up banner and module-load lines stay out of the output (and of progress bars),
# unless FACTORY_VERBOSE is set (``factory --verbose`` sets it, for its workers too)
if not os.environ.get("FACTORY_VERBOSE"):
    wp.config.quiet = True                   # Warp <= 1.19
    if hasattr(wp, "LOG_ERROR"):
        wp.config.log_level = wp.LOG_ERROR   # Warp >= 1.20


def _init_warp() -> None:
    """``wp.init()``; where no CUDA driver is installed, without the native warning that says
    so (printed by Warp's C library, past its log level): the CPU path is the one meant there."""
    import ctypes.util
    import sys

    if ctypes.util.find_library("cuda") is not None or os.environ.get("FACTORY_VERBOSE"):
        wp.init()
        return
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            wp.init()
    finally:
        os.dup2(saved, 2)
        os.close(saved)


_init_warp()
# every kernel module of the package takes these options (kernels.occupancy, kernels.dense):
# no FMA contraction, so that clang (CPU) and NVRTC (CUDA) round every product
# and sum alike and threshold decisions (distance against w/2, the separating axes) agree across
# devices, and the dense layout's voxels equal the sparse one's bit for bit; one block size for
# every launch of a module: Warp compiles a module once per block size it is launched with
# (~11 s each on a fresh H100 machine), so the sparse sweep's 64 is the default; and no adjoint
# code (nothing here is differentiated): half the compile time
MODULE_OPTIONS = {"fuse_fp": False, "block_dim": _BLOCK_DIM, "enable_backward": False}


def launch(kernel, dim, **kwargs):
    """``wp.launch`` at the module's block size: Warp launches at 256 threads a block unless told
    (the module option names only the default of the compile), and compiles a module once per
    block size, so a launch that did not say would compile (and preload would miss) a variant."""
    return wp.launch(kernel, dim, block_dim=kernel.module.options["block_dim"], **kwargs)
