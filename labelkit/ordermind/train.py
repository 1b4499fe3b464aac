"""Training: the paper's two stages, AdamW + cosine, exact resume, CSV metrics.

    stage "detector"   (vision only): focal heatmap + L1 box losses
    stage "end_to_end": detection losses + order_weight * pairwise order loss, the
                        ordering head reading tokens at matched detections (Hungarian)
                        or at the ground-truth centres (``order_tokens = "gt"``)

A checkpoint (``RUN_DIR/last.pt`` and ``RUN_DIR/step-XXXXXXX.pt``) holds the config,
model, optimizer, scheduler, AMP scaler, torch RNG state and the data position
(stage, epoch, rows consumed per stream), so a resumed run takes the very batch and
the very step that the uninterrupted run would have taken.
"""

from __future__ import annotations

import csv
import math
import os
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F
from tqdm import tqdm

from labelkit.config import to_dict
from labelkit.errors import UsageError
from labelkit.ordermind.checkpoint import (  # noqa: F401  (load_checkpoint re-exported)
    CHECKPOINT_FORMAT,
    load_checkpoint,
    read_checkpoint,
)
from labelkit.ordermind.data import make_dataset, make_loader, to_device
from labelkit.ordermind.loss import detection_losses, order_terms
from labelkit.ordermind.matching import ranks_for_detections
from labelkit.ordermind.model import build_model, decode_boxes
from labelkit.ordermind.objects import ObjectBatches, ObjectTable, require_rows
from labelkit.ordermind.train_config import TrainConfig, Validation  # noqa: F401  (re-exported)
from schemas.io import shard_files
from schemas.records import Sample
from schemas.torch_dataset import StreamingBenchmark

LAST_CHECKPOINT = "last.pt"
METRICS_CSV = "metrics.csv"


@dataclass
class TrainResult:
    """What a run did; ``str()`` is the summary a person reads (``labelkit train`` prints it).

    losses: the total loss of every step of this call; final: the mean loss parts of the
    last epoch logged (``loss``, ``order``, detection heads); seconds: wall time of this
    call's steps; validation: None when the benchmark has no val rows.
    """

    run_dir: Path
    steps: int
    last_checkpoint: Path | None
    losses: list[float]
    metrics_csv: Path
    variant: str = "privileged"
    size: str = "mini"
    final: dict[str, float] = field(default_factory=dict)
    seconds: float = 0.0
    samples_per_s: float = 0.0
    validation: Validation | None = None

    def __str__(self) -> str:
        rate = f", {self.samples_per_s:.0f} samples/s" if self.samples_per_s else ""
        lines = [
            f"trained OrderMind {self.size} ({self.variant}): {self.steps} steps in all, "
            f"{len(self.losses)} in this run ({self.seconds:.0f} s{rate})"
        ]
        if self.final:
            parts = ", ".join(f"{k} {v:.4f}" for k, v in self.final.items())
            lines.append(f"  final losses  {parts}")
        lines.append(f"  checkpoint    {self.last_checkpoint or '(none written)'}")
        lines.append(f"  metrics       {self.metrics_csv}")
        v = self.validation
        if v is None:
            lines.append("  validation    no val rows in this benchmark")
        else:
            bev = "" if math.isnan(v.map50) else f", BEV mAP@50 {v.map50:.3f}"
            lines.append(
                f"  validation    {v.samples} val samples: Kendall tau {v.kendall_tau:.3f}, "
                f"top-1 {v.top1:.3f}{bev}"
            )
        return "\n".join(lines)


@dataclass
class RunState:
    """Where a run is: the data position is rows consumed per stream in this epoch."""

    stage: int = 0
    epoch: int = 0
    step: int = 0
    stage_step: int = 0
    consumed: dict[int, int] = field(default_factory=dict)
    next_stream: int = 0


# ----------------------------------------------------------------------------- one step


def amp_dtype(cfg: TrainConfig, device: torch.device) -> torch.dtype | None:
    if cfg.amp == "off" or (cfg.amp == "auto" and device.type != "cuda"):
        return None
    if cfg.amp == "fp16" or (cfg.amp == "auto" and not torch.cuda.is_bf16_supported()):
        return torch.float16
    return torch.bfloat16


def gt_boxes(batch: dict, num_classes: int) -> dict:
    """Ground-truth boxes in the layout of ``decode_boxes``: at det_ind cells, det_mask objects."""
    return {
        "ind": batch["det_ind"],
        "mask": batch["det_mask"],
        "center_world": batch["obj_center_world"],
        "extent": batch["obj_extent"],
        "rot_world": batch["obj_rot_world"],
        "class_probs": F.one_hot(batch["obj_class"].clamp_min(0), num_classes).float(),
    }


def distance_ranks(batch: dict) -> torch.Tensor:
    """(B, M) int64 ranks by planar distance of each centre to the end effector (-1 kept)."""
    d = (batch["obj_center_world"][..., :2] - batch["ee_pose"][:, None, :2]).norm(dim=-1)
    valid = batch["obj_rank"] >= 0
    d = torch.where(valid, d, torch.full_like(d, float("inf")))
    ranks = d.argsort(dim=1, stable=True).argsort(dim=1)
    return torch.where(valid, ranks, -1)


def compute_loss(model, batch: dict, cfg: TrainConfig, stage: str) -> tuple[torch.Tensor, dict]:
    """Total loss and its parts (floats) for one batch; ``stage`` in ``STAGES``."""
    mcfg = model.cfg
    order_args = (cfg.order_loss_reduction, cfg.first_pick_weight, cfg.first_pick_k)
    if cfg.label_order == "distance":
        batch = {**batch, "obj_rank": distance_ranks(batch)}
    if mcfg.variant == "privileged":
        scores = model(
            batch["obj_center_world"], batch["obj_extent"], batch["obj_rot_world"],
            batch["obj_class"], batch["obj_mask"], batch["ee_pose"],
        )  # fmt: skip
        lo, parts = order_terms(scores.float(), batch["obj_rank"], *order_args)
        return cfg.order_weight * lo, {k: v.detach().item() for k, v in parts.items()}
    dense = model.dense(batch["image"])
    parts = detection_losses(dense, batch, mcfg.rot6_sign_free)
    total = sum(cfg.detection_weights.get(k, 1.0) * v for k, v in parts.items())
    if stage == "end_to_end":
        if cfg.order_tokens == "gt":
            boxes = gt_boxes(batch, mcfg.num_classes)
            ranks = torch.where(batch["det_mask"], batch["obj_rank"], -1)
        else:
            boxes = decode_boxes(
                dense, mcfg.max_objects, batch["intrinsics"], batch["cam_to_world"]
            )
            boxes["mask"] = boxes["score"] >= mcfg.score_threshold
            ranks, _ = ranks_for_detections(boxes, batch, cfg.match_distance)
        scores = model.order(dense, boxes, batch["ee_pose"])
        lo, order_parts = order_terms(scores.float(), ranks, *order_args)
        parts.update(order_parts)
        total = total + cfg.order_weight * lo
    return total, {k: v.detach().item() for k, v in parts.items()}


# ----------------------------------------------------------------------------- run


def train(
    benchmark_dir: str | os.PathLike | list[Sample],
    out_dir: str | os.PathLike,
    cfg: TrainConfig,
    max_steps: int | None = None,
    device: str = "cpu",
    resume: bool = True,
) -> TrainResult:
    """Train on a benchmark export's train split (or in-memory samples) into ``out_dir``.

    Resumes from ``out_dir/last.pt`` when it exists (and ``resume``); stops after
    ``max_steps`` optimizer steps in total (checkpointing there) or at the end of the
    last stage, then measures Kendall tau and top-1 on the val split. Raises
    ``UsageError`` (before writing anything) when there is no train row.
    """
    dev = torch.device(device)
    set_determinism(cfg.seed, dev)
    if dev.type == "cpu" and cfg.cpu_threads > 0:
        torch.set_num_threads(cfg.cpu_threads)
    loader, dataset, n_rows = make_train_data(benchmark_dir, cfg)
    run_dir = Path(out_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    model = build_model(cfg.model_config()).to(dev)
    steps_per_epoch = math.ceil(n_rows / cfg.data.batch_size)
    state, ckpt = RunState(), None
    if resume and (run_dir / LAST_CHECKPOINT).is_file():
        ckpt = read_checkpoint(run_dir / LAST_CHECKPOINT, dev)
        check_same_config(ckpt, cfg)
        model.load_state_dict(ckpt["model"])
        state = RunState(**ckpt["state"])
        state.consumed = {int(k): v for k, v in state.consumed.items()}
    maybe_compile(model, cfg, dev)
    losses: list[float] = []
    logger = MetricsLog(run_dir / METRICS_CSV)
    stages = cfg.stage_epochs()
    total = sum(e for _, e in stages) * steps_per_epoch
    total = min(total, max_steps) if max_steps is not None else total
    bar = tqdm(total=total, initial=min(state.step, total), disable=not cfg.progress,
               desc="train", unit="step", dynamic_ncols=True)  # fmt: skip
    last = run_dir / LAST_CHECKPOINT if ckpt is not None else None
    t0 = time.perf_counter()
    while state.stage < len(stages):
        stage, epochs = stages[state.stage]
        opt, sched, scaler = make_optimizer(model, cfg, epochs * steps_per_epoch, dev)
        if ckpt is not None:  # mid-stage: continue its optimizer; at a stage start: a fresh one
            restore_optimizer(ckpt, opt, sched, scaler, dev, state.stage_step > 0)
            ckpt = None
        while state.epoch < epochs:
            done = run_epoch(model, loader, dataset, cfg, stage, state, opt, sched, scaler, dev,
                             max_steps, losses, logger, run_dir, bar)  # fmt: skip
            if not done:
                last = save_checkpoint(run_dir, model, opt, sched, scaler, cfg, state)
                break
            state.epoch, state.consumed, state.next_stream = state.epoch + 1, {}, 0
            last = save_checkpoint(run_dir, model, opt, sched, scaler, cfg, state)
        else:
            state.stage, state.epoch, state.stage_step = state.stage + 1, 0, 0
            last = save_checkpoint(run_dir, model, opt, sched, scaler, cfg, state)
            continue
        break
    seconds = time.perf_counter() - t0
    bar.close()
    result = TrainResult(
        run_dir, state.step, last, losses, logger.path, variant=cfg.variant, size=cfg.size,
        final=logger.last_parts, seconds=seconds,
        samples_per_s=len(losses) * cfg.data.batch_size / seconds if losses else 0.0,
    )  # fmt: skip
    if cfg.validate:
        result.validation = validate(model, benchmark_dir, cfg, dev, last)
    return result


def make_train_data(source, cfg: TrainConfig):
    """(loader, dataset, rows) of the train split; ``UsageError`` when it has no row.

    Privileged: an ``ObjectBatches`` over the boxes alone (no image is read). Vision: the
    benchmark's ``data/train`` folder streamed with decoded images (a folder without
    split sub-folders is read whole).
    """
    if cfg.variant == "privileged":
        if isinstance(source, (str, os.PathLike)):
            table = ObjectTable.from_benchmark(source, "train", cfg.data.categories)
        else:
            table = ObjectTable.from_samples(source, cfg.data.categories)
        require_rows(table, source if isinstance(source, (str, os.PathLike)) else "samples",
                     "train")  # fmt: skip
        loader = ObjectBatches(table, cfg.data.batch_size, cfg.data.max_objects, cfg.seed, True)
        return loader, None, len(table)
    if isinstance(source, (str, os.PathLike)):
        source = split_folder(source, "train")
        if count_rows(source, "train") == 0:
            raise UsageError(f"{source}: the benchmark has no 'train' rows; nothing to train on")
    elif not source:
        raise UsageError("train: no samples given; nothing to train on")
    dataset = make_dataset(source, cfg.data, cfg.seed, train=True)
    return make_loader(dataset, cfg.data, cfg.seed, shuffle=True), dataset, len(dataset)


def split_folder(path: str | os.PathLike, split: str) -> Path:
    """``PATH/data/SPLIT`` of a benchmark export when it exists, else ``PATH`` itself."""
    p = Path(path)
    sub = p / "data" / split
    return sub if sub.is_dir() else p


def count_rows(path: str | os.PathLike, split: str) -> int:
    """Rows of ``split`` under ``path`` (reads the ``split`` column only); 0 if no shard."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    try:
        files = shard_files(path)
    except FileNotFoundError:
        return 0
    col = [pq.read_table(f, columns=["split"]).column("split") for f in files]
    return sum(int(pc.sum(pc.equal(c, split)).as_py() or 0) for c in col)


@torch.no_grad()
def validate(model, source, cfg: TrainConfig, dev: torch.device, checkpoint: Path | None):
    """Kendall tau and top-1 on the val split (at most ``cfg.val_samples``); None if none."""
    if not isinstance(source, (str, os.PathLike)):
        return None
    if cfg.variant == "privileged":
        table = ObjectTable.from_benchmark(source, "val", cfg.data.categories)
        if len(table) == 0:
            return None
        from labelkit.ordermind.predict import order_agreement

        return order_agreement(model, table, dev, cfg.val_samples)
    val_dir = split_folder(source, "val")
    if val_dir == Path(source) or checkpoint is None or count_rows(val_dir, "val") == 0:
        return None
    from labelkit.ordermind.predict import evaluate

    ev = evaluate(checkpoint, val_dir, device=str(dev), limit=cfg.val_samples)
    return Validation(ev.samples, ev.kendall_tau, ev.top1, ev.map50)


def run_epoch(model, loader, dataset, cfg, stage, state, opt, sched, scaler, dev, max_steps,
              losses, logger, run_dir, bar) -> bool:  # fmt: skip
    """Train until the epoch ends (True) or ``max_steps`` is reached (False)."""
    set_data_position(loader, dataset, state, cfg.data.num_workers)
    model.train()
    sums: dict[str, float] = {}
    n_batches, n_samples, t0 = 0, 0, time.perf_counter()
    dtype = amp_dtype(cfg, dev)
    if max_steps is not None and state.step >= max_steps:
        return False
    for batch in loader:
        batch = to_device(batch, dev)
        ctx = torch.autocast(dev.type, dtype=dtype) if dtype is not None else nullcontext()
        with ctx:
            loss, parts = compute_loss(model, batch, cfg, stage)
        opt.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.unscale_(opt)
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        scaler.step(opt)
        scaler.update()
        sched.step()
        advance_position(state, batch, cfg.data.num_workers)
        losses.append(loss.item())
        for k, v in {"loss": loss.item(), **parts}.items():
            sums[k] = sums.get(k, 0.0) + v
        n_batches, n_samples = n_batches + 1, n_samples + len(batch["ee_pose"])
        bar.update(1)
        bar.set_postfix(stage=stage, epoch=state.epoch, loss=f"{loss.item():.4f}")
        if state.step % cfg.checkpoint_every == 0:
            save_checkpoint(run_dir, model, opt, sched, scaler, cfg, state, keep_step=True)
        if max_steps is not None and state.step >= max_steps:
            return False
    if n_batches == 0:  # resumed exactly at the end of an epoch
        return True
    elapsed = time.perf_counter() - t0
    row = {k: v / max(n_batches, 1) for k, v in sums.items()}
    logger.last_parts = {k: row[k] for k in sums}
    row.update(stage=stage, epoch=state.epoch, step=state.step, lr=sched.get_last_lr()[0],
               samples_per_s=n_samples / max(elapsed, 1e-9))  # fmt: skip
    logger.write(row)
    return True


def set_data_position(loader, dataset, state: RunState, num_workers: int) -> None:
    if isinstance(loader, ObjectBatches):
        loader.set_epoch(state.epoch, start=state.consumed.get(0, 0))
    elif isinstance(dataset, StreamingBenchmark):
        dataset.set_epoch(state.epoch, skip=state.consumed, phase=state.next_stream)
    else:
        dataset.set_epoch(state.epoch)
        loader.sampler.set_epoch(state.epoch, start=state.consumed.get(0, 0))


def advance_position(state: RunState, batch: dict, num_workers: int) -> None:
    n = len(batch["ee_pose"])
    stream = int(batch["stream"][0]) if "stream" in batch else 0
    state.consumed[stream] = state.consumed.get(stream, 0) + n
    state.next_stream = (stream + 1) % max(num_workers, 1)
    state.step += 1
    state.stage_step += 1


# ----------------------------------------------------------------------------- plumbing


def set_determinism(seed: int, device: torch.device) -> None:
    torch.manual_seed(seed)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = False
        torch.backends.cudnn.deterministic = True


def maybe_compile(model, cfg: TrainConfig, device: torch.device) -> None:
    """Compile in place (state-dict keys unchanged): the backbone, the costly part."""
    on = cfg.compile == "on" or (cfg.compile == "auto" and device.type == "cuda")
    if on and hasattr(model, "backbone"):
        model.backbone.compile()


def make_optimizer(model, cfg: TrainConfig, total_steps: int, device: torch.device):
    """AdamW and a per-stage cosine schedule over ``total_steps`` (the paper's settings),
    after a linear warm-up over ``warmup_fraction`` of them (0 = none, the paper)."""
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    horizon = max(total_steps, 1)
    warm = cfg.warmup_fraction * horizon

    def factor(s: int) -> float:
        ramp = min(1.0, (s + 1) / warm) if warm > 0 else 1.0
        return ramp * 0.5 * (1.0 + math.cos(math.pi * min(s, horizon) / horizon))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
    fp16 = amp_dtype(cfg, device) == torch.float16
    scaler = torch.amp.GradScaler(device.type, enabled=fp16)
    return opt, sched, scaler


def restore_optimizer(
    ckpt: dict, opt, sched, scaler, device: torch.device, optimizer: bool
) -> None:
    if optimizer:
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        scaler.load_state_dict(ckpt["scaler"])
    torch.set_rng_state(ckpt["torch_rng"])
    if device.type == "cuda" and ckpt.get("cuda_rng") is not None:
        torch.cuda.set_rng_state(ckpt["cuda_rng"], device)


def save_checkpoint(
    run_dir: Path, model, opt, sched, scaler, cfg, state: RunState, keep_step: bool = False
) -> Path:
    """Write ``last.pt`` atomically (and ``step-XXXXXXX.pt`` when ``keep_step``)."""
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
        "state": vars(state).copy(),
    }
    last = run_dir / LAST_CHECKPOINT
    tmp = run_dir / f".{LAST_CHECKPOINT}.tmp"
    torch.save(payload, tmp)
    os.replace(tmp, last)
    if keep_step:
        torch.save(payload, run_dir / f"step-{state.step:07d}.pt")
    return last


def check_same_config(ckpt: dict, cfg: TrainConfig) -> None:
    saved = dict(ckpt["train_config"])
    now = to_dict(cfg)
    saved.pop("progress", None), now.pop("progress", None)
    if saved != now:
        diff = sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k))
        raise UsageError(
            f"the checkpoint in this run folder was trained with another config (differs in: "
            f"{', '.join(diff)}); use a new --out folder or the same config"
        )


class MetricsLog:
    """Per-epoch metrics appended to a CSV (and TensorBoard when it is installed)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.last_parts: dict[str, float] = {}
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(path.parent / "tb"))
        except ImportError:
            self.tb = None

    def write(self, row: dict) -> None:
        keys = ["stage", "epoch", "step", "lr", "samples_per_s", "loss", "heatmap", "offset",
                "depth", "log_size", "rot6", "order"]  # fmt: skip
        new = not self.path.exists()
        with open(self.path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(row)
        if self.tb is not None:
            for k, v in row.items():
                if isinstance(v, float):
                    self.tb.add_scalar(f"{row['stage']}/{k}", v, row["step"])
