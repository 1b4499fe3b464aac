"""Evaluation of a trained model against the label order: validation and ``labelkit eval``.

- ``evaluate(checkpoint, benchmark_dir)``: Kendall tau and top-1 agreement with the
  label order, bird's-eye mAP@50, frames per second (``labelkit predict --evaluate``).
- ``order_agreement(model, table)``: a privileged model's Kendall tau and top-1 on boxes.
- ``validate(model, source, cfg, ...)``: what ``train`` measures on the val split after
  its last step (a benchmark export's ``data/val`` or a training cache's).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from labelkit.ordermind.data import to_device
from labelkit.ordermind.geometry import quat_to_matrix_np
from labelkit.ordermind.matching import hungarian_match
from labelkit.ordermind.metrics import DetectionAccumulator, kendall_tau, top1_agreement
from labelkit.ordermind.predict import Prediction, Predictor
from labelkit.ordermind.privileged import ObjectBatches, ObjectTable
from labelkit.ordermind.train_config import TrainConfig, Validation
from labelkit.ordermind.train_data import count_rows, split_folder
from schemas.cache import CacheFile, cache_files, is_cache
from schemas.io import iter_samples
from schemas.records import ObjectRecord, Sample


@dataclass
class EvalResult:
    """Means over samples; ``map50`` is NaN for the privileged model (it detects nothing)."""

    samples: int
    kendall_tau: float
    top1: float
    map50: float
    fps: float
    tau_note: str = ""
    """Why ``kendall_tau`` is NaN ('' when it is a number; ``tau_note``)."""


def evaluate(
    checkpoint: str | os.PathLike,
    benchmark_dir: str | os.PathLike,
    device: str = "cpu",
    limit: int | None = None,
) -> EvalResult:
    """Order agreement with the label ``order``, BEV mAP@50 and FPS (median model time)."""
    predictor = Predictor(checkpoint, device)
    acc = DetectionAccumulator(len(predictor.categories))
    taus, tops, secs = [], [], []
    n = ranked = 0
    samples, stored = eval_samples(benchmark_dir)
    for sample in samples:
        if limit is not None and n >= limit:
            break
        n += 1
        pred = predictor.predict_sample(sample, stored)
        secs.append(pred.seconds)
        order = pred.order if predictor.privileged else matched_order(pred, sample)
        if sample.order:
            ranked += len(sample.order) >= 2
            taus.append(kendall_tau(order, sample.order))
            tops.append(top1_agreement(order, sample.order))
        if not predictor.privileged:
            acc.add(*detection_arrays(pred, sample, predictor.categories))
    return EvalResult(
        samples=n,
        kendall_tau=float(np.nanmean(taus)) if taus and not np.all(np.isnan(taus)) else math.nan,
        top1=float(np.nanmean(tops)) if tops and not np.all(np.isnan(tops)) else math.nan,
        map50=math.nan if predictor.privileged else acc.map(),
        fps=1.0 / float(np.median(secs)) if secs else math.nan,
        tau_note=tau_note(taus, ranked, n),
    )


def tau_note(taus: list[float], ranked: int, samples: int) -> str:
    """Why the mean of ``taus`` (per sample, NaN where undefined) is not a number, in
    words ('' when it is): ``ranked`` of the ``samples`` have a label order of 2+ ids."""
    if any(not math.isnan(t) for t in taus):
        return ""
    if samples == 0:
        return "no sample"
    if ranked == 0:
        return f"none of the {samples} samples has a label order of 2 or more objects"
    return f"none of the {ranked} predicted orders shares 2 or more objects with its label order"


def eval_samples(path: str | os.PathLike) -> tuple[Iterator[Sample], float]:
    """The samples under ``path`` and the scale of their images: a benchmark export's
    (or any folder of shards') at 1.0, a training cache's (or one of its ``data/<split>``
    folders') at the cache's own scale."""
    if is_cache(path):
        files, scale = cache_files(path)
        return (s for f in files for s in CacheFile(f)), scale
    return iter_samples(path), 1.0


@torch.no_grad()
def order_agreement(
    model, table: ObjectTable, device: torch.device | str = "cpu", limit: int | None = None
) -> Validation:
    """Mean Kendall tau and top-1 of a privileged model's orders on ``table`` (boxes only)."""
    was_training = model.training
    model.eval()
    taus, tops = [], []
    ranked = 0
    n = len(table) if limit is None else min(limit, len(table))
    for b in ObjectBatches(table, 64, model.cfg.max_objects, 0, shuffle=False):
        if len(taus) >= n:
            break
        b = to_device(b, device)
        scores = model(b["obj_center_world"], b["obj_extent"], b["obj_rot_world"],
                       b["obj_class"], b["obj_mask"], b["ee_pose"]).float().cpu().numpy()  # fmt: skip
        ids, ranks, counts = (
            b["obj_id"].cpu().numpy(),
            b["obj_rank"].cpu().numpy(),
            b["obj_mask"].sum(1),
        )
        for i in range(min(len(scores), n - len(taus))):
            k = int(counts[i])
            pred = ids[i, :k][np.argsort(-scores[i, :k], kind="stable")]
            ranked = np.flatnonzero(ranks[i, :k] >= 0)
            ref = ids[i, :k][ranked[np.argsort(ranks[i, :k][ranked])]]
            taus.append(kendall_tau(pred.tolist(), ref.tolist()))
            tops.append(top1_agreement(pred.tolist(), ref.tolist()))
            ranked += len(ref) >= 2
    model.train(was_training)
    note = tau_note(taus, ranked, len(taus))
    return Validation(len(taus), _nanmean(taus), _nanmean(tops), tau_note=note)


def _nanmean(values: list[float]) -> float:
    finite = [v for v in values if not math.isnan(v)]
    return float(np.mean(finite)) if finite else math.nan


def matched_order(pred: Prediction, sample: Sample) -> list[int]:
    """The predicted order as ground-truth ids: each box (priority order) matched by centre."""
    if not pred.boxes or not sample.objects:
        return []
    cats = sorted({o.category for o in sample.objects} | {b.category for b in pred.boxes})
    pc = np.array([b.center_world for b in pred.boxes])
    gc = np.array([o.center_world for o in sample.objects])
    pk = np.array([cats.index(b.category) for b in pred.boxes])
    gk = np.array([cats.index(o.category) for o in sample.objects])
    pi, gi = hungarian_match(pc, pk, gc, gk)
    gt_of = dict(zip(pi.tolist(), gi.tolist(), strict=True))
    return [sample.objects[gt_of[i]].id for i in range(len(pred.boxes)) if i in gt_of]


def detection_arrays(pred: Prediction, sample: Sample, categories) -> tuple[dict, dict]:
    def arrays(items: list, scores: list[float]) -> dict:
        return {
            "centers": np.array([x.center_world for x in items]).reshape(-1, 3),
            "extents": np.array([x.extent for x in items]).reshape(-1, 3),
            "rots": quat_to_matrix_np(np.array([x.quat_world for x in items]).reshape(-1, 4)),
            "classes": np.array(
                [categories.index(x.category) if x.category in categories else -1 for x in items]
            ),
            "scores": np.array(scores),
        }

    gt: list[ObjectRecord] = [o for o in sample.objects if o.visible_px > 0]
    return arrays(pred.boxes, [b.confidence for b in pred.boxes]), arrays(gt, [1.0] * len(gt))


@torch.no_grad()
def validate(model, source, cfg: TrainConfig, dev: torch.device, checkpoint: Path | None):
    """Kendall tau and top-1 on the val split (at most ``cfg.val_samples``); None if none."""
    if not isinstance(source, (str, os.PathLike)):
        return None
    if cfg.variant == "privileged":
        table = ObjectTable.from_benchmark(source, "val", cfg.data.categories)
        if len(table) == 0:
            return None
        return order_agreement(model, table, dev, cfg.val_samples)
    val_dir = split_folder(source, "val")
    if val_dir == Path(source) or checkpoint is None or count_rows(val_dir, "val") == 0:
        return None
    ev = evaluate(checkpoint, val_dir, device=str(dev), limit=cfg.val_samples)
    return Validation(ev.samples, ev.kendall_tau, ev.top1, ev.map50, ev.tau_note)
