"""Training swept-volume predictors on factory stores (the paper's networks and ours)."""

from .data import DeviceSplit, StoreStream, collate, normalizer, open_for_training, pack_bits_torch, unpack_bits_torch
from .models import MODELS, build_model, probabilities
from .trainer import LOSSES, CheckpointError, TrainConfig, load_checkpoint, train

__all__ = ["DeviceSplit", "StoreStream", "collate", "normalizer", "open_for_training",
           "pack_bits_torch", "unpack_bits_torch", "MODELS", "build_model", "probabilities", "LOSSES",
           "CheckpointError", "TrainConfig", "load_checkpoint", "train"]
