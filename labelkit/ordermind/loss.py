"""Losses: the paper's pairwise order loss and CenterNet detection losses.

Order loss (Preferential Order Alignment, Eq. 3), for one image with ground-truth
ranks o (0 = first pick) and predicted scores s of the matched objects:

    L = sum_{j,k} w_jk * 1[o_j < o_k] * log(1 + exp(s_k - s_j)),   w_jk = log(1 + |o_j - o_k|)

``reduction="sum"`` is that sum (averaged over the images of a batch); ``"mean"``
divides each image's sum by its total pair weight, which keeps the loss on the same
scale for 24- and 60-object scenes so that the paper's weight of 5 against the
detection losses does not depend on the scene size (the paper does not say how it
normalises).

First-pick term (labelkit's addition, not in the paper; ``TrainConfig.first_pick_weight``,
0 by default = the paper's loss exactly). Eq. 3 weights a pair by log(1 + rank gap), so
the first-vs-second pair gets the least weight and the first pick is learnt last. The
top-k ListMLE term

    L_fp = (1/k') sum_{i<k'} [ logsumexp_{m: r_m >= i} s_m - logsumexp_{m: r_m = i} s_m ]

scores the k first picks directly: each is a softmax cross-entropy of the object at
place i against the objects not yet picked (k = 1: the consensus first pick against all
of the image's ranked objects). r is the place among the image's ranked objects
(0 = the smallest rank present, so a vision image whose first pick was not detected
learns its first matched object); tied ranks share a place and all count as a target.
k' = the places of the first k that the image has (at most its object count - 1).

Every batch loss is a mean over the batch's items (images, positive cells, matched
objects). The ``*_sums`` functions return it as a ``BatchSum`` (the sum over the items,
their count), so that data-parallel training can divide each process's sum by the count
of the whole global batch (``labelkit.ordermind.distributed``): the result then equals
the loss of one process on the same global batch, not a mean of per-process means.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import torch
import torch.nn.functional as F

from labelkit.ordermind.model import gather_cells


class BatchSum(NamedTuple):
    """A batch loss as ``total`` (scalar, differentiable: the sum over the batch's items)
    and ``count`` (scalar float, no gradient: how many items); its value is
    ``total / max(count, floor)``."""

    total: torch.Tensor
    count: torch.Tensor
    floor: float = 1.0

    def mean(self) -> torch.Tensor:
        return self.total / self.count.clamp_min(self.floor)


def order_loss(
    scores: torch.Tensor, ranks: torch.Tensor, reduction: Literal["mean", "sum"] = "mean"
) -> torch.Tensor:
    """scores (B, K) float, ranks (B, K) int64 with -1 = not ranked -> scalar loss.

    Images with fewer than two ranked objects contribute nothing (the loss is 0 when
    no image has a pair).
    """
    return order_loss_sums(scores, ranks, reduction).mean()


def order_loss_sums(
    scores: torch.Tensor, ranks: torch.Tensor, reduction: Literal["mean", "sum"] = "mean"
) -> BatchSum:
    """``order_loss`` as the sum of its per-image losses over the images with a pair."""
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
    total = torch.where(has_pairs, per_image, torch.zeros_like(per_image)).sum()
    return BatchSum(total + scores.sum() * 0.0, has_pairs.sum().float())


def first_pick_loss(scores: torch.Tensor, ranks: torch.Tensor, k: int = 1) -> torch.Tensor:
    """Top-k ListMLE (k = 1: softmax cross-entropy of the first pick), see the module doc.

    scores (B, K) float, ranks (B, K) int64 with -1 = not ranked -> scalar loss, the mean
    over images with at least two ranked objects of the mean over their first k places
    (0 with a gradient when no image has two).
    """
    return first_pick_sums(scores, ranks, k).mean()


def first_pick_sums(scores: torch.Tensor, ranks: torch.Tensor, k: int = 1) -> BatchSum:
    """``first_pick_loss`` as the sum of its per-image losses over the images it uses."""
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    valid = ranks >= 0
    o = ranks.float()
    # place = how many ranked objects of the image come strictly before this one
    smaller = (o[:, None, :] < o[:, :, None]) & valid[:, None, :]  # (B, m, n): n before m
    place = torch.where(valid, smaller.sum(dim=2), -1)  # (B, K)
    s = scores.float()
    neg = torch.finfo(s.dtype).min
    has_pairs = valid.sum(dim=1) >= 2
    total = torch.zeros_like(s[:, 0])
    count = torch.zeros_like(s[:, 0])
    for i in range(k):
        target, pool = place == i, valid & (place >= i)
        used = has_pairs & target.any(dim=1) & (pool.sum(dim=1) >= 2)
        if not used.any():
            continue
        lse_pool = torch.logsumexp(torch.where(pool, s, neg), dim=1)
        lse_target = torch.logsumexp(torch.where(target, s, neg), dim=1)
        total = total + torch.where(used, lse_pool - lse_target, torch.zeros_like(total))
        count = count + used.float()
    used_images = count > 0
    per_image = torch.where(used_images, total / count.clamp_min(1.0), torch.zeros_like(total))
    return BatchSum(per_image.sum() + scores.sum() * 0.0, used_images.sum().float())


def order_terms(
    scores: torch.Tensor,
    ranks: torch.Tensor,
    reduction: Literal["mean", "sum"] = "mean",
    first_pick_weight: float = 0.0,
    first_pick_k: int = 1,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The order objective (before ``order_weight``) and its parts, for the trainer.

    Returns (order_loss + first_pick_weight * first_pick_loss, {"order": .., "first_pick":
    ..}); the first-pick part is computed (and reported) only when its weight is > 0, so
    weight 0 is the paper's loss exactly.
    """
    sums, weights = order_sums(scores, ranks, reduction, first_pick_weight, first_pick_k)
    parts = {k: v.mean() for k, v in sums.items()}
    return sum(weights[k] * parts[k] for k in parts), parts


def order_sums(
    scores: torch.Tensor,
    ranks: torch.Tensor,
    reduction: Literal["mean", "sum"] = "mean",
    first_pick_weight: float = 0.0,
    first_pick_k: int = 1,
) -> tuple[dict[str, BatchSum], dict[str, float]]:
    """``order_terms`` as ({part: BatchSum}, {part: its weight in the order objective})."""
    sums = {"order": order_loss_sums(scores, ranks, reduction)}
    weights = {"order": 1.0}
    if first_pick_weight > 0:
        sums["first_pick"] = first_pick_sums(scores, ranks, first_pick_k)
        weights["first_pick"] = first_pick_weight
    return sums, weights


def focal_heatmap_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss; logits, target (B, C, h, w), target peaks = 1."""
    return focal_heatmap_sums(logits, target).mean()


def focal_heatmap_sums(logits: torch.Tensor, target: torch.Tensor) -> BatchSum:
    """``focal_heatmap_loss`` as (the sum over cells, the count of peak cells)."""
    pos = target.eq(1).float()
    log_p, log_1mp = F.logsigmoid(logits), F.logsigmoid(-logits)
    p = logits.sigmoid()
    pos_loss = -((1 - p) ** 2) * log_p * pos
    neg_loss = -((1 - target) ** 4) * p**2 * log_1mp * (1 - pos)
    return BatchSum(pos_loss.sum() + neg_loss.sum(), pos.sum())


def masked_l1(
    pred_map: torch.Tensor, ind: torch.Tensor, mask: torch.Tensor, target: torch.Tensor
) -> torch.Tensor:
    """L1 between the head map read at cells ``ind`` (B, M) and ``target`` (B, M, D), mean over masked objects."""
    return masked_l1_sums(pred_map, ind, mask, target).mean()


def masked_l1_sums(
    pred_map: torch.Tensor, ind: torch.Tensor, mask: torch.Tensor, target: torch.Tensor
) -> BatchSum:
    """``masked_l1`` as (the sum of absolute errors, masked objects x D)."""
    pred = gather_cells(pred_map, ind)  # (B, M, D)
    m = mask[..., None].float()
    err = (F.l1_loss(pred, target, reduction="none") * m).sum()
    return BatchSum(err, m.sum() * pred.shape[-1])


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
    return rot6_sums(pred_map, ind, mask, target, sign_free).mean()


def rot6_sums(
    pred_map: torch.Tensor,
    ind: torch.Tensor,
    mask: torch.Tensor,
    target: torch.Tensor,
    sign_free: bool = True,
) -> BatchSum:
    """``rot6_loss`` as (the sum of absolute errors, masked objects x 6)."""
    if not sign_free:
        return masked_l1_sums(pred_map, ind, mask, target)
    pred = gather_cells(pred_map, ind).unflatten(-1, (2, 3))  # (B, M, 2 columns, 3)
    t = target.unflatten(-1, (2, 3))
    err = torch.minimum((pred - t).abs().sum(-1), (pred + t).abs().sum(-1))  # (B, M, 2)
    m = mask[..., None].float()
    return BatchSum((err * m).sum(), m.sum() * 6)


def detection_losses(
    dense: dict, batch: dict, rot6_sign_free: bool = True
) -> dict[str, torch.Tensor]:
    """Per-head losses from ``dense`` (model.dense) and the targets of ``data.CenterNetTargets``;
    ``rot6_sign_free`` as ``rot6_loss``."""
    return {k: v.mean() for k, v in detection_sums(dense, batch, rot6_sign_free).items()}


def detection_sums(dense: dict, batch: dict, rot6_sign_free: bool = True) -> dict[str, BatchSum]:
    """``detection_losses`` as a ``BatchSum`` per head."""
    ind, m = batch["det_ind"], batch["det_mask"]
    return {
        "heatmap": focal_heatmap_sums(dense["heatmap"].float(), batch["heatmap"]),
        "offset": masked_l1_sums(dense["offset"].float(), ind, m, batch["det_offset"]),
        "depth": masked_l1_sums(dense["depth"].float(), ind, m, batch["det_depth"]),
        "log_size": masked_l1_sums(dense["log_size"].float(), ind, m, batch["det_log_size"]),
        "rot6": rot6_sums(dense["rot6"].float(), ind, m, batch["det_rot6"], rot6_sign_free),
    }
