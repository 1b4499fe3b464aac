"""Validation metrics: order agreement (Kendall tau, top-1) and bird's-eye detection mAP@50.

numpy and cv2 only. Boxes are world-frame (metres): centres (N, 3), full extents
(N, 3), rotations (N, 3, 3); the bird's-eye footprint of a box is the convex hull of
its 8 corners projected on the table plane (x, y), so tilted boxes are handled.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from labelkit.ordermind.geometry import box_corners_np
from priors.ranking import kendall_tau  # noqa: F401  (the one Kendall tau; re-exported)

IOU_THRESHOLD = 0.5


def top1_agreement(predicted: Sequence[int], reference: Sequence[int]) -> float:
    """1.0 when both orders start with the same id, else 0.0 (NaN if either is empty)."""
    if len(predicted) == 0 or len(reference) == 0:
        return float("nan")
    return float(int(predicted[0]) == int(reference[0]))


def bev_footprints(centers: np.ndarray, extents: np.ndarray, rots: np.ndarray) -> list[np.ndarray]:
    """Convex footprints on the table: a list of (V, 2) float32 polygons (metres, world x y)."""
    corners = box_corners_np(centers, extents, rots)[..., :2].astype(np.float32)  # (N, 8, 2)
    return [cv2.convexHull(c).reshape(-1, 2) for c in corners]


def polygon_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two convex polygons (V, 2) float32."""
    inter, _ = cv2.intersectConvexConvex(a, b)
    union = cv2.contourArea(a) + cv2.contourArea(b) - inter
    return float(inter / union) if union > 0 else 0.0


def average_precision(scores: np.ndarray, is_tp: np.ndarray, num_gt: int) -> float:
    """All-point interpolated AP from detection confidences (D,) and true-positive flags (D,)."""
    if num_gt == 0:
        return float("nan")
    order = np.argsort(-scores, kind="stable")
    tp = np.cumsum(is_tp[order])
    fp = np.cumsum(~is_tp[order])
    recall = tp / num_gt
    precision = tp / np.maximum(tp + fp, 1e-12)
    r = np.concatenate([[0.0], recall, [1.0]])
    p = np.concatenate([[0.0], precision, [0.0]])
    p = np.maximum.accumulate(p[::-1])[::-1]
    idx = np.flatnonzero(r[1:] != r[:-1])
    return float(np.sum((r[idx + 1] - r[idx]) * p[idx + 1]))


class DetectionAccumulator:
    """Collects detections over images; ``map()`` = mean over classes of AP at BEV IoU >= 0.5."""

    def __init__(self, num_classes: int, iou_threshold: float = IOU_THRESHOLD) -> None:
        self.num_classes, self.iou_threshold = num_classes, iou_threshold
        self.scores: list[list[float]] = [[] for _ in range(num_classes)]
        self.tps: list[list[bool]] = [[] for _ in range(num_classes)]
        self.num_gt = np.zeros(num_classes, np.int64)

    def add(self, pred: dict, gt: dict) -> None:
        """pred / gt: centers, extents, rots, classes (N,) int; pred also scores (N,)."""
        for c in range(self.num_classes):
            g = np.flatnonzero(gt["classes"] == c)
            p = np.flatnonzero(pred["classes"] == c)
            self.num_gt[c] += len(g)
            if len(p) == 0:
                continue
            p = p[np.argsort(-pred["scores"][p], kind="stable")]
            gp = bev_footprints(gt["centers"][g], gt["extents"][g], gt["rots"][g]) if len(g) else []
            pp = bev_footprints(pred["centers"][p], pred["extents"][p], pred["rots"][p])
            taken = np.zeros(len(g), bool)
            for j, poly in enumerate(pp):
                ious = np.array([polygon_iou(poly, q) for q in gp]) if gp else np.zeros(0)
                ious[taken] = -1.0
                best = int(np.argmax(ious)) if len(ious) else -1
                hit = best >= 0 and ious[best] >= self.iou_threshold
                if hit:
                    taken[best] = True
                self.scores[c].append(float(pred["scores"][p[j]]))
                self.tps[c].append(bool(hit))

    def map(self) -> float:
        aps = [
            average_precision(
                np.array(self.scores[c]), np.array(self.tps[c], bool), int(self.num_gt[c])
            )
            for c in range(self.num_classes)
            if self.num_gt[c] > 0
        ]
        return float(np.mean(aps)) if aps else float("nan")
