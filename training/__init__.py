"""Training swept-volume predictors on factory stores (the paper's networks and ours).

Its names load on first use (``lazy_loader``, SPEC 1), so that importing a light submodule
(``training.cli``, ``training.options``: what ``factory`` needs to build its command line)
imports no torch.
"""

import lazy_loader as lazy

__getattr__, __dir__, __all__ = lazy.attach(__name__, submod_attrs={
    "data": ["DeviceSplit", "StoreStream", "collate", "joint_normalizer", "normalizer", "open_for_training",
             "pack_bits_torch", "unpack_bits_torch"],
    "models": ["build_model", "probabilities"],
    "predict": ["Predictor"],
    "options": ["LOSSES", "MODELS"],
    "trainer": ["CheckpointError", "TrainConfig", "load_checkpoint", "train"],
})
