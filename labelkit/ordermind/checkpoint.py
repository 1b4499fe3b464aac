"""Checkpoints of the reference OrderMind model: the format and how one is loaded."""

from __future__ import annotations

import os

import torch

from labelkit.config import from_dict
from labelkit.ordermind.model import OrderMindConfig, build_model
from labelkit.ordermind.train_config import TrainConfig

CHECKPOINT_FORMAT = 1


def read_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu") -> dict:
    """The raw contents of a checkpoint (the trainer's resume reads it through this)."""
    return torch.load(path, map_location=device, weights_only=False)


def load_checkpoint(
    path: str | os.PathLike, device: str = "cpu"
) -> tuple[torch.nn.Module, TrainConfig]:
    """The model (eval mode) and the training config stored in a checkpoint."""
    ckpt = torch.load(path, map_location=device, weights_only=False)
    if ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(
            f"{path}: checkpoint format {ckpt.get('format')}, expected {CHECKPOINT_FORMAT}"
        )
    cfg = from_dict(TrainConfig, ckpt["train_config"], where=str(path))
    model = build_model(from_dict(OrderMindConfig, ckpt["model_config"], where=str(path)))
    model.load_state_dict(ckpt["model"])
    return model.to(device).eval(), cfg
