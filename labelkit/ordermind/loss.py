"""Losses: the paper's pairwise order loss and CenterNet detection losses.

Order loss (Preferential Order Alignment, Eq. 3), for one image with ground-truth
ranks o (0 = first pick) and predicted scores s of the matched objects:

    L = sum_{j,k} w_jk * 1[o_j < o_k] * log(1 + exp(s_k - s_j)),   w_jk = log(1 + |o_j - o_k|)

``reduction="sum"`` is that sum (averaged over the images of a batch); ``"mean"``
divides each image's sum by its total pair weight, which keeps the loss on the same
scale for 24- and 60-object scenes so that the paper's weight of 5 against the
detection losses does not depend on the scene size (the paper does not say how it
normalises).
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F

from labelkit.ordermind.model import gather_cells


def order_loss(
    scores: torch.Tensor, ranks: torch.Tensor, reduction: Literal["mean", "sum"] = "mean"
) -> torch.Tensor:
    """scores (B, K) float, ranks (B, K) int64 with -1 = not ranked -> scalar loss.

    Images with fewer than two ranked objects contribute nothing (the loss is 0 when
    no image has a pair).
    """
    valid = ranks >= 0
    o = ranks.float()
    before = (o[:, :, None] < o[:, None, :]) & valid[:, :, None] & valid[:, None, :]  # (B, j, k)
    w = torch.log1p((o[:, :, None] - o[:, None, :]).abs()) * before
    s = torch.where(valid, scores, torch.zeros_like(scores))
    term = F.softplus(s[:, None, :] - s[:, :, None])  # (B, j, k) = log(1 + exp(s_k - s_j))
    per_image = (w * term).sum(dim=(1, 2))  # (B,)
    has_pairs = before.flatten(1).any(dim=1)
    if reduction == "mean":
        per_image = per_image / w.sum(dim=(1, 2)).clamp_min(1e-12)
    elif reduction != "sum":
        raise ValueError(f"reduction must be 'mean' or 'sum', got {reduction!r}")
    if not has_pairs.any():
        return scores.sum() * 0.0
    return per_image[has_pairs].mean()


def focal_heatmap_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss; logits, target (B, C, h, w), target peaks = 1."""
    pos = target.eq(1).float()
    log_p, log_1mp = F.logsigmoid(logits), F.logsigmoid(-logits)
    p = logits.sigmoid()
    pos_loss = -((1 - p) ** 2) * log_p * pos
    neg_loss = -((1 - target) ** 4) * p**2 * log_1mp * (1 - pos)
    return (pos_loss.sum() + neg_loss.sum()) / pos.sum().clamp_min(1.0)


def masked_l1(
    pred_map: torch.Tensor, ind: torch.Tensor, mask: torch.Tensor, target: torch.Tensor
) -> torch.Tensor:
    """L1 between the head map read at cells ``ind`` (B, M) and ``target`` (B, M, D), mean over masked objects."""
    pred = gather_cells(pred_map, ind)  # (B, M, D)
    m = mask[..., None].float()
    return (F.l1_loss(pred, target, reduction="none") * m).sum() / (
        m.sum() * pred.shape[-1]
    ).clamp_min(1.0)


def rot6_loss(
    pred_map: torch.Tensor,
    ind: torch.Tensor,
    mask: torch.Tensor,
    target: torch.Tensor,
    sign_free: bool = True,
) -> torch.Tensor:
    """L1 of the rot6 head read at cells ``ind`` (B, M) against ``target`` (B, M, 6), mean
    over masked objects and the 6 components.

    ``sign_free``: each 3-vector column is compared with the nearer of +target and
    -target. The four sign pairs of the two columns are the four axis-flip twins of one
    box (``model.OrderMindConfig.rot6_sign_free``), so every twin scores the same loss.
    """
    if not sign_free:
        return masked_l1(pred_map, ind, mask, target)
    pred = gather_cells(pred_map, ind).unflatten(-1, (2, 3))  # (B, M, 2 columns, 3)
    t = target.unflatten(-1, (2, 3))
    err = torch.minimum((pred - t).abs().sum(-1), (pred + t).abs().sum(-1))  # (B, M, 2)
    m = mask[..., None].float()
    return (err * m).sum() / (m.sum() * 6).clamp_min(1.0)


def detection_losses(
    dense: dict, batch: dict, rot6_sign_free: bool = True
) -> dict[str, torch.Tensor]:
    """Per-head losses from ``dense`` (model.dense) and the targets of ``data.CenterNetTargets``;
    ``rot6_sign_free`` as ``rot6_loss``."""
    ind, m = batch["det_ind"], batch["det_mask"]
    return {
        "heatmap": focal_heatmap_loss(dense["heatmap"].float(), batch["heatmap"]),
        "offset": masked_l1(dense["offset"].float(), ind, m, batch["det_offset"]),
        "depth": masked_l1(dense["depth"].float(), ind, m, batch["det_depth"]),
        "log_size": masked_l1(dense["log_size"].float(), ind, m, batch["det_log_size"]),
        "rot6": rot6_loss(dense["rot6"].float(), ind, m, batch["det_rot6"], rot6_sign_free),
    }
