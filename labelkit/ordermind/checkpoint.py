"""Checkpoints of the reference OrderMind model: the format and how one is loaded.

A checkpoint is a ``torch.save`` of a dict holding tensors and plain types only
(``dict``, ``list``, ``tuple``, ``str``, ``int``, ``float``, ``bool``, ``None``)::

    {"format": 1, "train_config": {...}, "model_config": {...}, "model": state_dict,
     "optimizer": ..., "scheduler": ..., "scaler": ..., "torch_rng": ByteTensor,
     "cuda_rng": ByteTensor | None, "state": {"stage": 0, "step": 12, ...}}

Checkpoints are shared files, like datasets, so every read goes through
``read_checkpoint``: ``torch.load(..., weights_only=True)``, whose unpickler builds
only those types and never calls a function named in the file. A file that needs
anything else (a pickle calling ``os.system``, a pickled model object) is refused
with one line (``UsageError``), as is a file of another kind (not a dict, another
``format``, a ``model_config`` or ``model`` of another shape).
"""

from __future__ import annotations

import os
import pickle
import zipfile

import torch

from labelkit.config import from_dict
from labelkit.errors import UsageError
from labelkit.ordermind.model import OrderMindConfig, build_model
from labelkit.ordermind.train_config import TrainConfig

CHECKPOINT_FORMAT = 1
REQUIRED_KEYS = {"train_config": dict, "model_config": dict, "model": dict}
"""Keys every checkpoint holds, with their type; a resumable one also has the optimizer's."""

FROM_TRAIN = "expected a checkpoint written by labelkit train"


def read_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu") -> dict:
    """The checkpoint dict at ``path``, loaded with ``weights_only=True``.

    Raises ``UsageError`` (one line naming the file) when the file is not a torch file,
    holds anything but tensors and plain types, or is not a labelkit checkpoint.
    """
    try:
        ckpt = torch.load(path, map_location=device, weights_only=True)
    except FileNotFoundError:
        raise UsageError(f"{path}: no such file ({FROM_TRAIN})") from None
    except pickle.UnpicklingError as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        if "weights_only" in str(e) or "Unsupported global" in str(e):
            what = _unsupported(str(e))
            raise UsageError(
                f"{path}: refused: the file holds objects other than tensors and plain types"
                + (f" ({what})" if what else "")
                + f"; it is never loaded with code; {FROM_TRAIN}"
            ) from None
        raise UsageError(f"{path}: not a checkpoint ({first}); {FROM_TRAIN}") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, ValueError, OSError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise UsageError(f"{path}: not a readable checkpoint ({first}); {FROM_TRAIN}") from None
    check_checkpoint_dict(ckpt, path)
    return ckpt


def _unsupported(message: str) -> str:
    """The global torch refused (``Unsupported global: GLOBAL posix.system``), if named."""
    for line in message.splitlines():
        low = line.lower()
        if "unsupported global" in low or "unsupported operand" in low:
            return " ".join(line.split())[:160].rstrip(".")
    return ""  # torch's own paragraph (and its advice to turn the check off) stays out


def check_checkpoint_dict(ckpt: object, path: str | os.PathLike) -> None:
    """Refuse (``UsageError``) a loaded object that is not a labelkit checkpoint."""
    if not isinstance(ckpt, dict):
        raise UsageError(f"{path}: holds a {type(ckpt).__name__}, not a checkpoint; {FROM_TRAIN}")
    if ckpt.get("format") != CHECKPOINT_FORMAT:
        raise UsageError(
            f"{path}: checkpoint format {ckpt.get('format')!r}, expected {CHECKPOINT_FORMAT}; "
            f"{FROM_TRAIN}"
        )
    for key, kind in REQUIRED_KEYS.items():
        if not isinstance(ckpt.get(key), kind):
            raise UsageError(f"{path}: checkpoint field '{key}' missing or not a {kind.__name__}")


def load_checkpoint(
    path: str | os.PathLike, device: str = "cpu"
) -> tuple[torch.nn.Module, TrainConfig]:
    """The model (eval mode) and the training config stored in a checkpoint.

    Raises ``UsageError`` for a file that is not a checkpoint of this model (see
    ``read_checkpoint``; a state dict of other shapes is refused too).
    """
    ckpt = read_checkpoint(path, device)
    cfg = from_dict(TrainConfig, ckpt["train_config"], where=str(path))
    model = build_model(from_dict(OrderMindConfig, ckpt["model_config"], where=str(path)))
    try:
        model.load_state_dict(ckpt["model"])
    except (RuntimeError, TypeError) as e:
        first = " ".join(str(e).split())[:200]
        raise UsageError(
            f"{path}: checkpoint field 'model' does not fit its model_config ({first})"
        ) from None
    return model.to(device).eval(), cfg
