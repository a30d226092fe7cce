"""Training swept-volume predictors on factory stores (the paper's networks and ours).

Its names load on first use (PEP 562), so that importing a light submodule (``training.cli``,
``training.options``: what ``factory`` needs to build its command line) imports no torch.
"""

from __future__ import annotations

import importlib

_EXPORTS = {"DeviceSplit": "data", "StoreStream": "data", "collate": "data", "normalizer": "data",
            "open_for_training": "data", "pack_bits_torch": "data", "unpack_bits_torch": "data",
            "MODELS": "options", "LOSSES": "options", "build_model": "models", "probabilities": "models",
            "CheckpointError": "trainer", "TrainConfig": "trainer", "load_checkpoint": "trainer",
            "train": "trainer"}

__all__ = list(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted([*globals(), *__all__])

