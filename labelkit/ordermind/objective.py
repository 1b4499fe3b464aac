"""The training objective of one batch: the loss parts a stage sums, and their weights.

Privileged: the pairwise order loss on the ground-truth boxes. Vision: the detection
losses, plus (stage ``end_to_end``) the order loss on tokens read at matched detections
(Hungarian) or at the ground-truth centres (``order_tokens = "gt"``). The loss functions
themselves are in ``loss``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from labelkit.ordermind.loss import BatchSum, detection_sums, order_sums
from labelkit.ordermind.matching import ranks_for_detections
from labelkit.ordermind.model import decode_boxes
from labelkit.ordermind.train_config import TrainConfig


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
