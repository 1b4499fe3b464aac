"""Training: the paper's two stages, AdamW + cosine, exact resume, CSV metrics.

    stage "detector"   (vision only): focal heatmap + L1 box losses
    stage "end_to_end": detection losses + order_weight * pairwise order loss, the
                        ordering head reading tokens at matched detections (Hungarian)
                        or at the ground-truth centres (``order_tokens = "gt"``)

A checkpoint (``RUN_DIR/last.pt`` and ``RUN_DIR/step-XXXXXXX.pt``) holds the config,
model, optimizer, scheduler, AMP scaler, torch RNG state and the data position
(stage, epoch, rows of the epoch's order consumed), so a resumed run takes the very
batch and the very step that the uninterrupted run would have taken. It holds tensors
and plain Python values only (``torch.load(weights_only=True)`` reads it).

Data-parallel (``labelkit train --nproc N``, see ``distributed``): ``data.batch_size``
is the global batch and the epoch's order does not depend on the number of processes,
so N processes take the same steps as one, and a run resumes on any number of
processes at the same step. Rank 0 alone writes the run folder: checkpoints,
``metrics.csv`` (per epoch), ``steps.csv`` (the loss of every step) and
``summary.json`` (what ``TrainResult`` prints, written at the end).
"""

from __future__ import annotations

import csv
import dataclasses
import json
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
from labelkit.ordermind.checkpoint import (  # noqa: F401
    CHECKPOINT_FORMAT,
    load_checkpoint,
    read_checkpoint,
)
from labelkit.ordermind.data import CenterNetTargets, to_device
from labelkit.ordermind.distributed import Dist, GlobalLoss, current, sync_batch_norm, wrap
from labelkit.ordermind.loss import BatchSum, detection_sums, order_sums
from labelkit.ordermind.matching import ranks_for_detections
from labelkit.ordermind.model import build_model, decode_boxes
from labelkit.ordermind.objects import ObjectBatches, ObjectTable, require_rows
from labelkit.ordermind.train_config import TrainConfig, Validation  # noqa: F401  (re-exported)
from schemas.io import shard_files
from schemas.progress import bars_enabled
from schemas.records import Sample
from schemas.torch_dataset import GlobalBatches

LAST_CHECKPOINT = "last.pt"
METRICS_CSV = "metrics.csv"
STEPS_CSV = "steps.csv"
SUMMARY_JSON = "summary.json"
RUNTIME_FIELDS = ("progress", "data.num_workers", "cpu_threads")
"""Config fields a run may change on resume: they do not change a step's result."""


@dataclass
class TrainResult:
    """What a run did; ``str()`` is the summary a person reads (``labelkit train`` prints it).

    losses: the total loss of every step of this call (of the global batch); final: the
    mean loss parts of the last epoch logged (``loss``, ``order``, detection heads);
    seconds: wall time of this call's steps; samples_per_s: global batch rows per second;
    world_size: the processes that trained; validation: None when the benchmark has no
    val rows (or on a rank other than 0, which does not validate).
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
    world_size: int = 1

    def __str__(self) -> str:
        rate = f", {self.samples_per_s:.0f} samples/s" if self.samples_per_s else ""
        procs = f" on {self.world_size} processes" if self.world_size > 1 else ""
        lines = [
            f"trained OrderMind {self.size} ({self.variant}): {self.steps} steps in all, "
            f"{len(self.losses)} in this run{procs} ({self.seconds:.0f} s{rate})"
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

    def to_json(self) -> dict:
        """The summary as plain data (``summary.json``; the per-step losses are in steps.csv)."""
        v = self.validation
        return {
            "run_dir": str(self.run_dir),
            "steps": self.steps,
            "steps_this_run": len(self.losses),
            "last_checkpoint": str(self.last_checkpoint) if self.last_checkpoint else None,
            "metrics_csv": str(self.metrics_csv),
            "variant": self.variant,
            "size": self.size,
            "final": self.final,
            "seconds": self.seconds,
            "samples_per_s": self.samples_per_s,
            "world_size": self.world_size,
            "validation": None if v is None else {k: _json_float(x) for k, x in vars(v).items()},
        }


def _json_float(x):
    return None if isinstance(x, float) and not math.isfinite(x) else x


def read_summary(run_dir: str | os.PathLike) -> TrainResult:
    """The ``TrainResult`` rank 0 wrote to ``RUN_DIR/summary.json`` (its losses from
    steps.csv: the steps of the run that wrote the summary)."""
    path = Path(run_dir) / SUMMARY_JSON
    data = json.loads(path.read_text())
    v = data.get("validation")
    val = None
    if v is not None:
        val = Validation(**{k: math.nan if x is None else x for k, x in v.items()})
    losses = [loss for _, loss in read_steps(run_dir)][-data["steps_this_run"] :]
    last = data["last_checkpoint"]
    return TrainResult(
        Path(data["run_dir"]), data["steps"], Path(last) if last else None,
        losses if data["steps_this_run"] else [], Path(data["metrics_csv"]),
        variant=data["variant"], size=data["size"], final=data["final"],
        seconds=data["seconds"], samples_per_s=data["samples_per_s"], validation=val,
        world_size=data["world_size"],
    )  # fmt: skip


def read_steps(run_dir: str | os.PathLike) -> list[tuple[int, float]]:
    """(step, loss) of every step in ``RUN_DIR/steps.csv``, in order."""
    return [(int(r["step"]), float(r["loss"])) for r in read_step_rows(run_dir)]


def read_step_rows(run_dir: str | os.PathLike) -> list[dict]:
    """The rows of ``RUN_DIR/steps.csv`` as dicts of strings (none when it is missing)."""
    path = Path(run_dir) / STEPS_CSV
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def steady_rate(run_dir: str | os.PathLike, skip: int = 5) -> float:
    """Global rows per second over the last call's steps after its first ``skip``
    (warm-up: allocation, cuDNN autotuning, compilation), from ``steps.csv``; NaN when
    there are too few."""
    rows = read_step_rows(run_dir)
    starts = [i for i in range(1, len(rows))
              if float(rows[i]["seconds"]) < float(rows[i - 1]["seconds"])]  # fmt: skip
    rows = rows[starts[-1] if starts else 0 :]  # a resumed call's clock starts again
    if len(rows) <= skip + 1:
        return math.nan
    t = float(rows[-1]["seconds"]) - float(rows[skip]["seconds"])
    n = sum(int(r["rows"]) for r in rows[skip + 1 :])
    return n / t if t > 0 else math.nan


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
    sums, weights = loss_sums(model, batch, cfg, stage)
    parts = {k: v.mean() for k, v in sums.items()}
    total = sum(weights[k] * parts[k] for k in parts)
    return total, {k: v.detach().item() for k, v in parts.items()}


def loss_sums(
    model, batch: dict, cfg: TrainConfig, stage: str
) -> tuple[dict[str, BatchSum], dict[str, float]]:
    """The loss parts of one batch as ``BatchSum`` and each part's weight in the total."""
    mcfg = model.cfg
    order_args = (cfg.order_loss_reduction, cfg.first_pick_weight, cfg.first_pick_k)
    if cfg.label_order == "distance":
        batch = {**batch, "obj_rank": distance_ranks(batch)}
    if mcfg.variant == "privileged":
        scores = model(
            batch["obj_center_world"], batch["obj_extent"], batch["obj_rot_world"],
            batch["obj_class"], batch["obj_mask"], batch["ee_pose"],
        )  # fmt: skip
        sums, w = order_sums(scores.float(), batch["obj_rank"], *order_args)
        return sums, {k: cfg.order_weight * v for k, v in w.items()}
    dense = model.dense(batch["image"])
    sums = detection_sums(dense, batch, mcfg.rot6_sign_free)
    weights = {k: cfg.detection_weights.get(k, 1.0) for k in sums}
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
        osums, w = order_sums(scores.float(), ranks, *order_args)
        sums.update(osums)
        weights.update({k: cfg.order_weight * v for k, v in w.items()})
    return sums, weights


class LossModule(torch.nn.Module):
    """``loss_sums`` of ``model`` as a module's forward, for DistributedDataParallel
    (whose gradient hooks need the step to run through a wrapped forward)."""

    def __init__(self, model: torch.nn.Module, cfg: TrainConfig) -> None:
        super().__init__()
        self.model, self.cfg = model, cfg

    def forward(self, batch: dict, stage: str):
        return loss_sums(self.model, batch, self.cfg, stage)


# ----------------------------------------------------------------------------- run


def card_categories(benchmark_dir: str | os.PathLike) -> tuple[str, ...]:
    """The categories a benchmark's dataset card (``README.md``, its ``| category |
    objects | share |`` table, ``labelkit.card``) lists, sorted by name; () without a card."""
    card = Path(benchmark_dir) / "README.md"
    if not card.is_file():
        return ()
    lines = card.read_text().splitlines()
    try:
        start = lines.index("| category | objects | share |") + 2
    except ValueError:
        return ()
    names = []
    for line in lines[start:]:
        if not line.startswith("| "):
            break
        names.append(line.split("|")[1].strip())
    return tuple(sorted(names))


def with_card_classes(source, cfg: TrainConfig) -> TrainConfig:
    """``cfg`` with its class list taken from the benchmark's card when the card names a
    category that ``data.categories`` lacks (a set of the user's own objects): the card's
    categories become the classes and the model's ``num_classes``. A benchmark of known
    categories keeps ``cfg`` as it is."""
    if not isinstance(source, (str, os.PathLike)):
        return cfg
    cats = card_categories(source)
    if not cats or set(cats) <= set(cfg.data.categories):
        return cfg
    return dataclasses.replace(
        cfg,
        data=dataclasses.replace(cfg.data, categories=cats),
        model_overrides={**cfg.model_overrides, "num_classes": len(cats)},
    )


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

    Under an initialised process group (``labelkit train --nproc N``) every process
    calls this: each trains on its share of every global batch of ``data.batch_size``
    rows, rank 0 alone writes ``out_dir`` and validates.
    """
    cfg = with_card_classes(benchmark_dir, cfg)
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
        opt, sched, scaler = make_optimizer(model, cfg, epochs * steps_per_epoch, dev)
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
            result.validation = validate(model, benchmark_dir, cfg, dev, last)
        write_summary(run_dir, result)
    return result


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


def write_summary(run_dir: Path, result: TrainResult) -> Path:
    """``RUN_DIR/summary.json`` (temp file, then rename)."""
    path = run_dir / SUMMARY_JSON
    tmp = run_dir / f".{SUMMARY_JSON}.tmp"
    tmp.write_text(json.dumps(result.to_json(), indent=2) + "\n")
    os.replace(tmp, path)
    return path


def make_train_data(source, cfg: TrainConfig, d: Dist | None = None):
    """(loader, dataset, rows) of the train split; ``UsageError`` when it has no row.

    Privileged: an ``ObjectBatches`` over the boxes alone (no image is read). Vision: a
    ``GlobalBatches`` over the benchmark's (or cache's) ``data/train`` folder, images
    decoded in the DataLoader's workers (a folder without split sub-folders is read
    whole). Both yield this process's share (``d``) of every global batch.
    """
    d = d or Dist()
    if cfg.variant == "privileged":
        from schemas.cache import is_cache

        if isinstance(source, (str, os.PathLike)) and is_cache(source):
            raise UsageError(
                f"{source}: a training cache holds the vision model's images; train the "
                "privileged model on the benchmark folder (it reads no image)"
            )
        if isinstance(source, (str, os.PathLike)):
            table = ObjectTable.from_benchmark(source, "train", cfg.data.categories)
        else:
            table = ObjectTable.from_samples(source, cfg.data.categories)
        require_rows(table, source if isinstance(source, (str, os.PathLike)) else "samples",
                     "train")  # fmt: skip
        loader = ObjectBatches(table, cfg.data.batch_size, cfg.data.max_objects, cfg.seed, True,
                               rank=d.rank, world_size=d.world_size)  # fmt: skip
        return loader, None, len(table)
    if isinstance(source, (str, os.PathLike)):
        source = split_folder(source, "train")
        if count_rows(source, "train") == 0:
            raise UsageError(f"{source}: the benchmark has no 'train' rows; nothing to train on")
    elif not source:
        raise UsageError("train: no samples given; nothing to train on")
    dataset = GlobalBatches(
        source, cfg.data.batch_size, CenterNetTargets(cfg.data), cfg.data.augment,
        cfg.data.scale, cfg.seed, shuffle=True, rank=d.rank, world_size=d.world_size,
    )  # fmt: skip
    g = torch.Generator().manual_seed(cfg.seed)  # worker seeds: never the global torch RNG
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=None, num_workers=cfg.data.num_workers, generator=g
    )
    return loader, dataset, dataset.rows


def split_folder(path: str | os.PathLike, split: str) -> Path:
    """``PATH/data/SPLIT`` of a benchmark export when it exists, else ``PATH`` itself."""
    p = Path(path)
    sub = p / "data" / split
    return sub if sub.is_dir() else p


def count_rows(path: str | os.PathLike, split: str) -> int:
    """Rows of ``split`` under ``path`` (reads the ``split`` column only); 0 if no shard.

    A training cache folder (``labelkit cache``) counts the rows of its files under
    ``path`` (its ``data/<split>`` folder holds that split alone)."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from schemas.cache import is_cache
    from schemas.torch_dataset import list_row_groups

    if is_cache(path):
        return sum(g.rows for g in list_row_groups(path))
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


def set_data_position(loader, dataset, state: RunState) -> None:
    start = state.consumed.get(0, 0)
    if isinstance(loader, ObjectBatches):
        loader.set_epoch(state.epoch, start=start)
    else:
        dataset.set_epoch(state.epoch, start=start)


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


def check_same_config(ckpt: dict, cfg: TrainConfig) -> None:
    saved, now = _flat(ckpt["train_config"]), _flat(to_dict(cfg))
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


class StepsLog:
    """``steps.csv``: step, stage, epoch, loss (of the global batch), lr, rows per step,
    and seconds (wall time from the start of the call that ran the step to its end).

    Opened at ``resume_step``: rows after it (steps redone after a crash) are dropped
    first, so the file holds each step once."""

    FIELDS = ("step", "stage", "epoch", "loss", "lr", "rows", "seconds")

    def __init__(self, path: Path, resume_step: int, enabled: bool = True) -> None:
        self.path, self.enabled = path, enabled
        self.rows_this_run: list[int] = []
        self.t0 = time.perf_counter()
        if not enabled:
            return
        kept = []
        if path.is_file():
            with open(path, newline="") as f:
                kept = [r for r in csv.DictReader(f) if int(r["step"]) <= resume_step]
        tmp = path.with_name(f".{path.name}.tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.FIELDS)
            w.writeheader()
            w.writerows(kept)
        os.replace(tmp, path)

    def write(self, state: RunState, stage: str, loss: float, lr: float, rows: int) -> None:
        self.rows_this_run.append(rows)
        if not self.enabled:
            return
        row = dict(step=state.step, stage=stage, epoch=state.epoch, loss=repr(loss), lr=repr(lr),
                   rows=rows, seconds=f"{time.perf_counter() - self.t0:.4f}")  # fmt: skip
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.FIELDS).writerow(row)


class MetricsLog:
    """Per-epoch metrics appended to a CSV (and TensorBoard when it is installed);
    ``enabled=False`` (ranks other than 0) keeps ``last_parts`` and writes nothing."""

    def __init__(self, path: Path, enabled: bool = True) -> None:
        self.path, self.enabled = path, enabled
        self.last_parts: dict[str, float] = {}
        self.tb = None
        if not enabled:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(path.parent / "tb"))
        except ImportError:
            self.tb = None

    def write(self, row: dict) -> None:
        if not self.enabled:
            return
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
