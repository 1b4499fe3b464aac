"""Evaluation of a trained model against the label order: validation and ``labelkit eval``.

- ``evaluate(checkpoint, benchmark_dir)``: Kendall tau and top-1 agreement with the
  label order, bird's-eye mAP@50, the pick-face errors, frames per second (the figures
  ``labelkit predict`` prints for inputs that hold their objects).
- ``choose_score_threshold(checkpoint, val_dir)``: the score threshold of best val F1
  (``[train] choose_score_threshold``).
- ``order_agreement(model, table)``: a privileged model's Kendall tau and top-1 on boxes.
- ``validate(model, source, cfg, ...)``: what ``train`` measures on the val split after
  its last step (a benchmark export's ``data/val`` or a training cache's), the pick-face
  errors (``scoring.PickErrors``) included.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch

from labelkit.ordermind.checkpoint import set_score_threshold
from labelkit.ordermind.data import to_device
from labelkit.ordermind.metrics import DetectionAccumulator, kendall_tau, top1_agreement
from labelkit.ordermind.predict import Predictor
from labelkit.ordermind.privileged import ObjectBatches, ObjectTable
from labelkit.ordermind.scoring import (  # noqa: F401  (EvalResult, matched_order: re-exported)
    EvalResult,
    Scores,
    detection_arrays,
    matched_order,
    nanmean,
    pick_fields,
    tau_note,
)
from labelkit.ordermind.train_config import SCORE_THRESHOLDS, TrainConfig, Validation
from labelkit.ordermind.train_data import count_rows, split_folder
from schemas.cache import CacheFile, cache_files, is_cache
from schemas.io import iter_samples
from schemas.records import Sample


def evaluate(
    checkpoint: str | os.PathLike,
    benchmark_dir: str | os.PathLike,
    device: str = "cpu",
    limit: int | None = None,
) -> EvalResult:
    """Order agreement with the label ``order``, BEV mAP@50, the pick-face errors
    (``scoring``) and FPS (median model time)."""
    predictor = Predictor(checkpoint, device)
    scores = Scores(predictor.categories, predictor.privileged)
    secs = []
    samples, stored = eval_samples(benchmark_dir)
    for sample in samples:
        if limit is not None and scores.samples >= limit:
            break
        pred = predictor.predict_sample(sample, stored)
        secs.append(pred.seconds)
        scores.add(pred, sample)
    return scores.result(fps=1.0 / float(np.median(secs)) if secs else math.nan)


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
            kept = np.flatnonzero(ranks[i, :k] >= 0)
            ref = ids[i, :k][kept[np.argsort(ranks[i, :k][kept])]]
            taus.append(kendall_tau(pred.tolist(), ref.tolist()))
            tops.append(top1_agreement(pred.tolist(), ref.tolist()))
            ranked += len(ref) >= 2
    model.train(was_training)
    note = tau_note(taus, ranked, len(taus))
    return Validation(len(taus), nanmean(taus), nanmean(tops), tau_note=note)


def choose_score_threshold(
    checkpoint: str | os.PathLike,
    benchmark_dir: str | os.PathLike,
    device: str = "cpu",
    limit: int | None = None,
    candidates: tuple[float, ...] = SCORE_THRESHOLDS,
) -> tuple[float, float]:
    """(threshold, F1): the candidate score threshold whose detections on the samples
    under ``benchmark_dir`` (at most ``limit``) have the highest F1, pooled over classes.

    A detection is a true positive as for mAP (``metrics.DetectionAccumulator``: same
    class, BEV IoU >= 0.5, greedy by score), so the matches of the detections above a
    threshold are the same at every lower one and one pass at the lowest candidate scores
    them all. Ties go to the higher threshold; where no candidate finds a true positive
    (F1 0 at all), the checkpoint's own threshold is kept."""
    predictor = Predictor(checkpoint, device)
    configured = predictor.model.cfg.score_threshold
    predictor.model.cfg.score_threshold = min(candidates)
    acc = DetectionAccumulator(len(predictor.categories))
    samples, stored = eval_samples(benchmark_dir)
    for n, sample in enumerate(samples):
        if limit is not None and n >= limit:
            break
        acc.add(*detection_arrays(predictor.predict_sample(sample, stored), sample,
                                  predictor.categories))  # fmt: skip
    scores = np.array([x for c in acc.scores for x in c], np.float64)
    hits = np.array([x for c in acc.tps for x in c], bool)
    return best_f1_threshold(scores, hits, int(acc.num_gt.sum()), candidates, configured)


def best_f1_threshold(
    scores: np.ndarray,
    hits: np.ndarray,
    num_gt: int,
    candidates: tuple[float, ...],
    fallback: float,
) -> tuple[float, float]:
    """(threshold, F1) of the candidate with the highest F1 = 2 TP / (2 TP + FP + FN) of
    the detections scoring at least it; scores (D,), hits (D,) bool (true positives),
    ``num_gt`` true objects. Ties go to the higher threshold; ``(fallback, 0.0)`` when
    no candidate has a true positive."""
    best = (fallback, 0.0)
    for t in sorted(candidates, reverse=True):
        tp = int(hits[scores >= t].sum())
        fp = int((scores >= t).sum()) - tp
        f1 = 2 * tp / max(2 * tp + fp + (num_gt - tp), 1)
        if f1 > best[1]:
            best = (float(t), float(f1))
    return best


@torch.no_grad()
def validate(
    model,
    source,
    cfg: TrainConfig,
    dev: torch.device,
    checkpoint: Path | None,
    choose: bool = False,
):
    """Kendall tau, top-1 (and for the vision variant mAP and the pick-face errors) on
    the val split (at most ``cfg.val_samples``); None if none. ``choose``: first pick
    the score threshold on it (``choose_score_threshold``) and write it into
    ``checkpoint`` (``checkpoint.set_score_threshold``); the figures are at it."""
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
    threshold, f1 = model.cfg.score_threshold, math.nan
    if choose:
        threshold, f1 = choose_score_threshold(checkpoint, val_dir, str(dev), cfg.val_samples)
        set_score_threshold(checkpoint, threshold)
    ev = evaluate(checkpoint, val_dir, device=str(dev), limit=cfg.val_samples)
    return Validation(ev.samples, ev.kendall_tau, ev.top1, ev.map50, ev.tau_note,
                      score_threshold=threshold, threshold_f1=f1,
                      **pick_fields(ev.pick))  # fmt: skip
