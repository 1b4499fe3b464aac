"""Checkpoints of the reference OrderMind model: the format, how one is written and read.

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

Writing (``Saver``, ``save_checkpoint``): ``RUN_DIR/last.pt`` atomically, and
``RUN_DIR/step-XXXXXXX.pt`` every ``checkpoint_every`` steps. The data position
(``RunState``: stage, epoch, rows of the epoch's order consumed) and every process's
RNG state make a resumed run take the very batch and step the uninterrupted run would
have taken (``run_state``, ``restore_optimizer``, ``restore_rng``).
"""

from __future__ import annotations

import os
import pickle
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import torch

from labelkit.config import from_dict, to_dict
from labelkit.errors import UsageError
from labelkit.ordermind.distributed import Dist
from labelkit.ordermind.model import OrderMindConfig, build_model
from labelkit.ordermind.train_config import TrainConfig

CHECKPOINT_FORMAT = 1
REQUIRED_KEYS = {"train_config": dict, "model_config": dict, "model": dict}
"""Keys every checkpoint holds, with their type; a resumable one also has the optimizer's."""

FROM_TRAIN = "expected a checkpoint written by labelkit train"
LAST_CHECKPOINT = "last.pt"
RUNTIME_FIELDS = ("progress", "data.num_workers", "cpu_threads")
"""Config fields a run may change on resume: they do not change a step's result."""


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


@dataclass
class RunState:
    """Where a run is: ``consumed[0]`` is the rows of this epoch's order consumed
    (global batches, whatever the number of processes). ``next_stream`` and streams
    other than 0 belong to the per-worker stream order of earlier labelkit versions,
    which a resume refuses."""

    stage: int = 0
    epoch: int = 0
    step: int = 0
    stage_step: int = 0
    consumed: dict[int, int] = field(default_factory=dict)
    next_stream: int = 0


def run_state(ckpt: dict, path: Path) -> RunState:
    """The ``RunState`` stored in a checkpoint; ``UsageError`` for a data position this
    version cannot continue exactly (the per-worker streams of earlier versions)."""
    state = RunState(**ckpt["state"])
    state.consumed = {int(k): int(v) for k, v in state.consumed.items()}
    if state.next_stream != 0 or any(k != 0 for k in state.consumed):
        raise UsageError(
            f"{path}: its data position is per DataLoader worker (an earlier labelkit's stream "
            "order), which this version cannot continue exactly; train into a new --out folder"
        )
    return state


class Saver:
    """Writes checkpoints on rank 0 (the other ranks get the path and write nothing)."""

    def __init__(self, run_dir: Path, d: Dist, cfg: TrainConfig) -> None:
        self.run_dir, self.d, self.cfg = run_dir, d, cfg

    def save(self, model, opt, sched, scaler, state: RunState, keep_step: bool = False) -> Path:
        rng = rank_rng_states(self.d)  # every process takes part
        if not self.d.main:
            return self.run_dir / LAST_CHECKPOINT
        return save_checkpoint(self.run_dir, model, opt, sched, scaler, self.cfg, state,
                               keep_step, self.d.world_size, rng)  # fmt: skip


def save_checkpoint(
    run_dir: Path, model, opt, sched, scaler, cfg, state: RunState, keep_step: bool = False,
    world_size: int = 1, rank_rng: list[dict] | None = None,
) -> Path:  # fmt: skip
    """Write ``last.pt`` atomically (and ``step-XXXXXXX.pt`` when ``keep_step``).

    Tensors and plain Python values only. ``world_size`` (the processes that trained
    it) is a record: a resume on any number of processes takes the same next batch.
    ``rank_rng``: each process's RNG state (``rank_rng_states``)."""
    payload = {
        "format": CHECKPOINT_FORMAT,
        "train_config": to_dict(cfg),
        "model_config": to_dict(model.cfg),
        "model": model.state_dict(),
        "optimizer": opt.state_dict(),
        "scheduler": sched.state_dict(),
        "scaler": scaler.state_dict(),
        "torch_rng": torch.get_rng_state(),
        "cuda_rng": torch.cuda.get_rng_state() if torch.cuda.is_available() else None,
        "state": {**vars(state), "consumed": dict(state.consumed)},
        "world_size": int(world_size),
        "rank_rng": rank_rng if rank_rng is not None else rank_rng_states(Dist()),
    }
    last = run_dir / LAST_CHECKPOINT
    tmp = run_dir / f".{LAST_CHECKPOINT}.tmp"
    torch.save(payload, tmp)
    os.replace(tmp, last)
    if keep_step:
        torch.save(payload, run_dir / f"step-{state.step:07d}.pt")
    return last


def set_score_threshold(path: str | os.PathLike, threshold: float) -> None:
    """Rewrite the checkpoint at ``path`` (atomically) with ``threshold`` as its model
    config's ``score_threshold`` (``[train] choose_score_threshold``); the weights, the
    optimizer and the data position are kept, so a resume continues as before."""
    ckpt = read_checkpoint(path)
    ckpt["model_config"]["score_threshold"] = float(threshold)
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(ckpt, tmp)
    os.replace(tmp, path)


def check_same_config(ckpt: dict, cfg: TrainConfig) -> None:
    """Refuse to resume a run whose config differs (but for ``RUNTIME_FIELDS``); the
    saved config is read with today's defaults, so fields added since it was written
    compare at their defaults."""
    saved = to_dict(from_dict(TrainConfig, ckpt["train_config"], where="checkpoint"))
    saved, now = _flat(saved), _flat(to_dict(cfg))
    for key in RUNTIME_FIELDS:
        saved.pop(key, None), now.pop(key, None)
    if saved != now:
        diff = sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k))
        raise UsageError(
            f"the checkpoint in this run folder was trained with another config (differs in: "
            f"{', '.join(diff)}); use a new --out folder or the same config"
        )


def _flat(cfg: dict, prefix: str = "") -> dict:
    """{"data.batch_size": 4, ...}: nested config tables as dotted keys (model_overrides
    and detection_weights stay whole values)."""
    out = {}
    for k, v in cfg.items():
        if isinstance(v, dict) and k == "data":
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def restore_optimizer(
    ckpt: dict, opt, sched, scaler, device: torch.device, optimizer: bool
) -> None:
    if optimizer:
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        scaler.load_state_dict(ckpt["scaler"])


def restore_rng(ckpt: dict, d: Dist, seed: int, step: int) -> None:
    """This process's torch RNG (dropout masks) as it was at the checkpoint.

    Every process's state is in ``rank_rng``; on another number of processes than
    saved it, rank 0 takes the saved rank 0's state and the other ranks a stream seeded
    by (seed, rank, step) (``seed_rank``)."""
    ranks = ckpt.get("rank_rng") or []
    if len(ranks) == d.world_size:
        cpu, cuda = ranks[d.rank]["torch"], ranks[d.rank]["cuda"]
    elif d.rank == 0:
        cpu, cuda = ckpt["torch_rng"], ckpt.get("cuda_rng")
    else:
        seed_rank(seed, d.rank, step)
        return
    torch.set_rng_state(cpu)
    if d.device.type == "cuda" and cuda is not None:
        torch.cuda.set_rng_state(cuda, d.device)


def seed_rank(seed: int, rank: int, step: int) -> None:
    """Seed rank > 0's torch RNG from (seed, rank, step): processes draw different
    dropout masks (rank 0 keeps the stream of a one-process run)."""
    import numpy as np

    value = int(np.random.SeedSequence([seed, rank, step]).generate_state(1)[0])
    torch.manual_seed(value)
    if torch.cuda.is_available():
        torch.cuda.manual_seed(value)


def rank_rng_states(d: Dist) -> list[dict]:
    """Every process's torch (and CUDA) RNG state, gathered on every process."""
    mine = {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state(d.device) if d.device.type == "cuda" else None,
    }
    if not d.active:
        return [mine]
    out: list = [None] * d.world_size
    torch.distributed.all_gather_object(out, mine)
    return out
