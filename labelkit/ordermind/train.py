"""The training loop: the paper's two stages, AdamW + cosine, exact resume.

    stage "detector"   (vision only): focal heatmap + L1 box losses
    stage "end_to_end": detection losses + order_weight * pairwise order loss, the
                        ordering head reading tokens at matched detections (Hungarian)
                        or at the ground-truth centres (``order_tokens = "gt"``)

The loop's neighbours, one job each: ``train_data`` (the train split: benchmark,
cache or samples), ``checkpoint`` (``last.pt`` written and read, the data position, so
a resumed run takes the very batch and step the uninterrupted run would have taken),
``run_log`` (``metrics.csv``, ``steps.csv``, ``summary.json`` and their readers) and
``evaluation`` (validation on the val split after the last step).

Data-parallel (``labelkit train --nproc N``, see ``distributed``): ``data.batch_size``
is the global batch and the epoch's order does not depend on the number of processes,
so N processes take the same steps as one, and a run resumes on any number of
processes at the same step. Rank 0 alone writes the run folder and validates.
"""

from __future__ import annotations

import math
import os
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from labelkit.errors import UsageError
from labelkit.ordermind.checkpoint import (
    LAST_CHECKPOINT,
    RunState,
    Saver,
    check_same_config,
    read_checkpoint,
    restore_optimizer,
    restore_rng,
    run_state,
    seed_rank,
)
from labelkit.ordermind.data import to_device
from labelkit.ordermind.distributed import GlobalLoss, current, sync_batch_norm, wrap
from labelkit.ordermind.evaluation import validate
from labelkit.ordermind.model import build_model
from labelkit.ordermind.objective import LossModule
from labelkit.ordermind.run_log import (
    METRICS_CSV,
    STEPS_CSV,
    MetricsLog,
    StepsLog,
    TrainResult,
    write_summary,
)
from labelkit.ordermind.train_config import TrainConfig
from labelkit.ordermind.train_data import (
    make_train_data,
    set_data_position,
    with_cache_scale,
    with_card_classes,
)
from schemas.progress import bars_enabled
from schemas.records import Sample

# ----------------------------------------------------------------------------- one step


def amp_dtype(cfg: TrainConfig, device: torch.device) -> torch.dtype | None:
    if cfg.amp == "off" or (cfg.amp == "auto" and device.type != "cuda"):
        return None
    if cfg.amp == "fp16" or (cfg.amp == "auto" and not torch.cuda.is_bf16_supported()):
        return torch.float16
    return torch.bfloat16


def train(
    benchmark_dir: str | os.PathLike | list[Sample],
    out_dir: str | os.PathLike,
    cfg: TrainConfig,
    max_steps: int | None = None,
    device: str = "cpu",
    resume: bool = True,
) -> TrainResult:
    """Train on the train split of a benchmark export or a training cache (or on
    in-memory samples) into ``out_dir``.

    Resumes from ``out_dir/last.pt`` when it exists (and ``resume``); stops after
    ``max_steps`` optimizer steps in total (checkpointing there) or at the end of the
    last stage, then measures Kendall tau and top-1 on the val split (``evaluation``).
    Raises ``UsageError`` (before writing anything) when there is no train row, or for
    a cache whose scale is not ``data.scale`` (``train_data.with_cache_scale``).

    Under an initialised process group (``labelkit train --nproc N``) every process
    calls this: each trains on its share of every global batch of ``data.batch_size``
    rows, rank 0 alone writes ``out_dir`` and validates.
    """
    cfg = with_cache_scale(benchmark_dir, with_card_classes(benchmark_dir, cfg))
    d = current(device)
    dev = d.device
    set_determinism(cfg.seed, dev)
    if dev.type == "cpu" and cfg.cpu_threads > 0:
        torch.set_num_threads(cfg.cpu_threads)
    if cfg.data.batch_size < d.world_size:
        raise UsageError(
            f"data.batch_size {cfg.data.batch_size}: the global batch must hold at least one "
            f"row per process ({d.world_size})"
        )
    loader, dataset, n_rows = make_train_data(benchmark_dir, cfg, d)
    run_dir = Path(out_dir)
    if d.main:
        run_dir.mkdir(parents=True, exist_ok=True)
    model = build_model(cfg.model_config()).to(dev)  # the same initial weights everywhere
    if d.rank > 0:
        seed_rank(cfg.seed, d.rank, 0)
    steps_per_epoch = math.ceil(n_rows / cfg.data.batch_size)
    state, ckpt = RunState(), None
    if resume and (run_dir / LAST_CHECKPOINT).is_file():
        ckpt = read_checkpoint(run_dir / LAST_CHECKPOINT, dev)
        check_same_config(ckpt, cfg)
        model.load_state_dict(ckpt["model"])
        state = run_state(ckpt, run_dir / LAST_CHECKPOINT)
    model = sync_batch_norm(model, d)
    maybe_compile(model, cfg, dev)
    wrapped = wrap(LossModule(model, cfg), d, find_unused=cfg.variant == "vision")
    step = Step(wrapped, GlobalLoss(d))
    losses: list[float] = []
    logger = MetricsLog(run_dir / METRICS_CSV, enabled=d.main)
    steps_log = StepsLog(run_dir / STEPS_CSV, state.step, enabled=d.main)
    stages = cfg.stage_epochs()
    total = sum(e for _, e in stages) * steps_per_epoch
    total = min(total, max_steps) if max_steps is not None else total
    bar = tqdm(total=total, initial=min(state.step, total), disable=not bars_enabled(cfg.progress and d.main),
               desc="train", unit="step", dynamic_ncols=True)  # fmt: skip
    last = run_dir / LAST_CHECKPOINT if ckpt is not None else None
    saver = Saver(run_dir, d, cfg)
    t0 = time.perf_counter()
    while state.stage < len(stages):
        stage, epochs = stages[state.stage]
        freeze_detector(model, cfg, stage)
        opt, sched, scaler = make_optimizer(model, cfg, epochs * steps_per_epoch, dev,
                                            cfg.stage_lr(stage))  # fmt: skip
        if ckpt is not None:  # mid-stage: continue its optimizer; at a stage start: a fresh one
            restore_optimizer(ckpt, opt, sched, scaler, dev, state.stage_step > 0)
            restore_rng(ckpt, d, cfg.seed, state.step)
            ckpt = None
        run = EpochRun(model, step, loader, dataset, cfg, stage, opt, sched, scaler, dev,
                       losses, logger, steps_log, saver, bar)  # fmt: skip
        while state.epoch < epochs:
            done = run_epoch(run, state, max_steps)
            if not done:
                last = saver.save(model, opt, sched, scaler, state)
                break
            state.epoch, state.consumed, state.next_stream = state.epoch + 1, {}, 0
            last = saver.save(model, opt, sched, scaler, state)
        else:
            state.stage, state.epoch, state.stage_step = state.stage + 1, 0, 0
            last = saver.save(model, opt, sched, scaler, state)
            continue
        break
    seconds = time.perf_counter() - t0
    bar.close()
    rows = sum(steps_log.rows_this_run)
    result = TrainResult(
        run_dir, state.step, last, losses, logger.path, variant=cfg.variant, size=cfg.size,
        final=logger.last_parts, seconds=seconds,
        samples_per_s=rows / seconds if losses else 0.0, world_size=d.world_size,
    )  # fmt: skip
    if d.main:
        if cfg.validate:
            result.validation = validate(model, benchmark_dir, cfg, dev, last,
                                         choose=cfg.choose_score_threshold)  # fmt: skip
        write_summary(run_dir, result)
    return result


@dataclass
class Step:
    """One optimizer step's loss: ``module`` (``LossModule``, in DDP when distributed)
    gives the batch's ``BatchSum`` parts, ``reduce`` (``GlobalLoss``) the global loss."""

    module: torch.nn.Module
    reduce: GlobalLoss

    def __call__(self, batch: dict, stage: str, empty: bool):
        sums, weights = self.module(batch, stage)
        return self.reduce(sums, weights, empty)


@dataclass
class EpochRun:
    """What ``run_epoch`` needs for the epochs of one stage."""

    model: torch.nn.Module
    step: Step
    loader: object
    dataset: object
    cfg: TrainConfig
    stage: str
    opt: torch.optim.Optimizer
    sched: object
    scaler: object
    dev: torch.device
    losses: list
    logger: MetricsLog
    steps_log: StepsLog
    saver: Saver
    bar: object


def run_epoch(run: EpochRun, state: RunState, max_steps: int | None) -> bool:
    """Train until the epoch ends (True) or ``max_steps`` is reached (False)."""
    cfg, dev = run.cfg, run.dev
    set_data_position(run.loader, run.dataset, state)
    run.model.train()
    freeze_detector(run.model, cfg, run.stage)
    sums: dict[str, float] = {}
    n_batches, n_samples, t0 = 0, 0, time.perf_counter()
    dtype = amp_dtype(cfg, dev)
    if max_steps is not None and state.step >= max_steps:
        return False
    for batch in run.loader:
        rows, empty = int(batch.pop("batch_rows")), bool(batch.pop("empty_share"))
        batch = to_device(batch, dev)
        ctx = torch.autocast(dev.type, dtype=dtype) if dtype is not None else nullcontext()
        with ctx:
            loss, value, parts = run.step(batch, run.stage, empty)
        run.opt.zero_grad(set_to_none=True)
        run.scaler.scale(loss).backward()
        run.scaler.unscale_(run.opt)
        torch.nn.utils.clip_grad_norm_(run.model.parameters(), cfg.grad_clip)
        run.scaler.step(run.opt)
        run.scaler.update()
        run.sched.step()
        advance_position(state, rows)
        run.losses.append(value)
        run.steps_log.write(state, run.stage, value, run.sched.get_last_lr()[0], rows)
        for k, v in {"loss": value, **parts}.items():
            sums[k] = sums.get(k, 0.0) + v
        n_batches, n_samples = n_batches + 1, n_samples + rows
        run.bar.update(1)
        run.bar.set_postfix(stage=run.stage, epoch=state.epoch, loss=f"{value:.4f}")
        if state.step % cfg.checkpoint_every == 0:
            run.saver.save(run.model, run.opt, run.sched, run.scaler, state, keep_step=True)
        if max_steps is not None and state.step >= max_steps:
            return False
    if n_batches == 0:  # resumed exactly at the end of an epoch
        return True
    elapsed = time.perf_counter() - t0
    row = {k: v / max(n_batches, 1) for k, v in sums.items()}
    run.logger.last_parts = {k: row[k] for k in sums}
    row.update(stage=run.stage, epoch=state.epoch, step=state.step,
               lr=run.sched.get_last_lr()[0],
               samples_per_s=n_samples / max(elapsed, 1e-9))  # fmt: skip
    run.logger.write(row)
    return True


def advance_position(state: RunState, rows: int) -> None:
    """One step of a global batch of ``rows`` rows."""
    state.consumed[0] = state.consumed.get(0, 0) + rows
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


def freeze_detector(model, cfg: TrainConfig, stage: str) -> None:
    """``end_to_end_freeze = "detector"`` in the end-to-end stage: the backbone and the
    dense heads get no gradient and keep their batch-norm statistics (eval mode); in any
    other stage (or setting) everything trains. Call after ``model.train()``."""
    frozen = cfg.end_to_end_freeze == "detector" and stage == "end_to_end"
    for name in ("backbone", "heads"):
        part = getattr(model, name, None)
        if part is None:
            continue
        part.requires_grad_(not frozen)
        if frozen:
            part.eval()


def make_optimizer(
    model, cfg: TrainConfig, total_steps: int, device: torch.device, lr: float | None = None
):
    """AdamW (peak ``lr``, default ``cfg.lr``) and a per-stage cosine schedule over
    ``total_steps`` (the paper's settings), after a linear warm-up over
    ``warmup_fraction`` of them (0 = none, the paper). Parameters that need no gradient
    (``freeze_detector``) are left out."""
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr if lr is None else lr, weight_decay=cfg.weight_decay)
    horizon = max(total_steps, 1)
    warm = cfg.warmup_fraction * horizon

    def factor(s: int) -> float:
        ramp = min(1.0, (s + 1) / warm) if warm > 0 else 1.0
        return ramp * 0.5 * (1.0 + math.cos(math.pi * min(s, horizon) / horizon))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
    fp16 = amp_dtype(cfg, device) == torch.float16
    scaler = torch.amp.GradScaler(device.type, enabled=fp16)
    return opt, sched, scaler
