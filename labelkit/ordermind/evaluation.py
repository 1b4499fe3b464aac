"""Evaluation of a trained model against the label order: validation and ``labelkit eval``.

- ``evaluate(checkpoint, benchmark_dir)``: Kendall tau and top-1 agreement with the
  label order, bird's-eye mAP@50, the pick-face errors, frames per second (the figures
  ``labelkit predict`` prints for inputs that hold their objects).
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

from labelkit.ordermind.data import to_device
from labelkit.ordermind.metrics import kendall_tau, top1_agreement
from labelkit.ordermind.predict import Predictor
from labelkit.ordermind.privileged import ObjectBatches, ObjectTable
from labelkit.ordermind.scoring import (  # noqa: F401  (EvalResult, matched_order: re-exported)
    EvalResult,
    Scores,
    matched_order,
    nanmean,
    pick_fields,
    tau_note,
)
from labelkit.ordermind.train_config import TrainConfig, Validation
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
    return Validation(ev.samples, ev.kendall_tau, ev.top1, ev.map50, ev.tau_note,
                      **pick_fields(ev.pick))  # fmt: skip
