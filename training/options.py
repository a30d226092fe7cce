"""The names and recipes the ``factory`` subcommands offer: models, training recipes, losses,
optimizers, schedules, autocast modes and studies.

Plain data, apart from the modules that implement them (which import torch, scipy and
matplotlib), so that building the command line imports none of those: ``factory --help``,
``factory build`` and the other dataset commands do not pay for training's imports.
"""

from __future__ import annotations

from evaluation import paper

__all__ = ["MODELS", "LOSSES", "OPTIMIZERS", "SCHEDULES", "AMPS", "VARIANTS", "STUDIES"]

MODELS = ("paper", "fc", "kin", "box", "implicit", "conv")
LOSSES = ("mse", "bce", "bce_dice", "conservative")
OPTIMIZERS = ("adam", "adamw")
SCHEDULES = ("constant", "cosine")
AMPS = ("off", "bf16")
#: torch.compile of the training forward: off, inductor (compiled kernels; its arithmetic is not op by op's, so
#: a run's model key holds it), eager (traced, not compiled: op by op's arithmetic, to check the tracing)
COMPILERS = ("off", "inductor", "eager")

# The paper's network keeps the paper's recipe (MSE, Adam lr 1e-4, batch 100); fc is the paper's
# widths with logits under a large-batch recipe (BCE, batch 1024, AdamW 1e-3 with a cosine to zero
# at the budget, bfloat16 autocast); kin is fc with the motion's FK keypoints as inputs, under fc's
# recipe, and box (kin inside the links' box sweep) under it too; rule is implicit untrained (its
# geometry rule alone: what learning adds is implicit's row minus this one); the conv decoders use lr 1e-3.
_LARGE_BATCH = dict(loss="bce", batch=1024, lr=1e-3, optimizer="adamw", weight_decay=0.01, schedule="cosine",
                    warmup=100, amp="bf16")
VARIANTS = {"paper": dict(model="paper"),
            "fc": dict(model="fc", **_LARGE_BATCH),
            "kin": dict(model="kin", **_LARGE_BATCH),
            "box": dict(model="box", **_LARGE_BATCH),
            "implicit": dict(model="implicit", **_LARGE_BATCH),
            "rule": dict(model="implicit", epochs=0, **_LARGE_BATCH),
            "conv": dict(model="conv", loss="bce_dice", lr=1e-3),
            "conv-conservative": dict(model="conv", loss="conservative", lr=1e-3)}

# the robot sets of the paper's two studies (Sec. V): the resolution set, and the base set
# with kuka10 as its only Kuka
STUDIES = {"resolution": paper.RESOLUTION_SET,
           "robots": tuple(r for r in paper.TABLE_I if r not in paper.RESOLUTION_SET[1:])}
