"""Frames of an episode with the current plan drawn on them (PNG files).

Each decision's render gets the plan's first ``MAX_LABELS`` objects numbered 1, 2, ...
at the centroid of their visible pixels, joined by a polyline in plan order, and the
object the robot attempts next circled.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from labelkit.closed_loop.observation import Frame

MAX_LABELS = 10
TARGET_BGR = (0, 0, 255)
LABEL_BGR = (255, 255, 255)
PATH_BGR = (0, 200, 255)


def draw_plan(frame: Frame, plan: list[int], target: int | None) -> np.ndarray:
    """(H, W, 3) uint8 BGR image: the frame's RGB with the plan drawn on it."""
    image = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR)
    scale = max(frame.rgb.shape[0] / 512.0, 0.3)
    points = []
    for rank, oid in enumerate(plan[:MAX_LABELS], start=1):
        rows, cols = np.nonzero(frame.instances == oid)
        if rows.size == 0:
            continue
        centre = (int(cols.mean()), int(rows.mean()))
        points.append(centre)
        if oid == target:
            cv2.circle(image, centre, int(14 * scale) + 2, TARGET_BGR, max(1, int(2 * scale)))
        cv2.putText(
            image, str(rank), centre, cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale, LABEL_BGR,
            max(1, int(scale)), cv2.LINE_AA,
        )  # fmt: skip
    if len(points) > 1:
        cv2.polylines(image, [np.array(points, dtype=np.int32)], False, PATH_BGR, 1, cv2.LINE_AA)
    return image


class FrameWriter:
    """A ``FrameSink`` that writes ``<folder>/d<decision>.png``."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder

    def __call__(self, decision: int, frame: Frame, plan: list[int], target: int | None) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(self.folder / f"d{decision:03d}.png"), draw_plan(frame, plan, target))
