"""Hungarian matching of predicted boxes to ground-truth objects (scipy).

Cost = distance between 3D centres (metres) + ``class_cost`` when the categories
differ; pairs farther apart than ``max_distance`` are never matched.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

DEFAULT_MAX_DISTANCE = 0.05
"""Metres; a detection counts as the object when its centre is within 5 cm (a YCB box is 3-20 cm)."""

CLASS_COST = 0.1
"""Metres-equivalent penalty for a category mismatch in the matching cost."""


def hungarian_match(
    pred_centers: np.ndarray,
    pred_classes: np.ndarray,
    gt_centers: np.ndarray,
    gt_classes: np.ndarray,
    max_distance: float = DEFAULT_MAX_DISTANCE,
    class_cost: float = CLASS_COST,
) -> tuple[np.ndarray, np.ndarray]:
    """Indices (pred_idx, gt_idx), each (M,) int64, of matched pairs.

    pred_centers (P, 3), gt_centers (G, 3): metres, one frame; classes (P,), (G,) int.
    """
    if len(pred_centers) == 0 or len(gt_centers) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    dist = np.linalg.norm(pred_centers[:, None, :] - gt_centers[None, :, :], axis=-1)  # (P, G)
    cost = dist + class_cost * (pred_classes[:, None] != gt_classes[None, :])
    cost = np.where(dist <= max_distance, cost, 1e6)
    pi, gi = linear_sum_assignment(cost)
    keep = dist[pi, gi] <= max_distance
    return pi[keep].astype(np.int64), gi[keep].astype(np.int64)


def ranks_for_detections(
    boxes: dict, batch: dict, max_distance: float = DEFAULT_MAX_DISTANCE
) -> tuple[torch.Tensor, torch.Tensor]:
    """Ground-truth rank and object slot for each detection slot.

    boxes: ``model.decode_boxes`` output with ``mask`` (B, K); batch: ``obj_*`` tensors.
    Returns ranks (B, K) int64 (-1 = unmatched or unranked) and gt_slot (B, K) int64 (-1).
    """
    B, K = boxes["mask"].shape
    ranks = torch.full((B, K), -1, dtype=torch.long)
    slots = torch.full((B, K), -1, dtype=torch.long)
    pc, pk = boxes["center_world"].detach().cpu().numpy(), boxes["cls"].detach().cpu().numpy()
    gc, gk = batch["obj_center_world"].cpu().numpy(), batch["obj_class"].cpu().numpy()
    gm, gr = batch["obj_mask"].cpu().numpy(), batch["obj_rank"].cpu()
    pm = boxes["mask"].detach().cpu().numpy()
    for b in range(B):
        p_idx, g_idx = np.flatnonzero(pm[b]), np.flatnonzero(gm[b])
        pi, gi = hungarian_match(
            pc[b, p_idx], pk[b, p_idx], gc[b, g_idx], gk[b, g_idx], max_distance
        )
        slots[b, p_idx[pi]] = torch.from_numpy(g_idx[gi])
        ranks[b, p_idx[pi]] = gr[b, g_idx[gi]]
    return ranks.to(boxes["mask"].device), slots.to(boxes["mask"].device)
