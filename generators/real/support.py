"""What holds a real object up: the table, another object, or the robot (it hangs).

A fitted box's top comes from the object's own points; its bottom from what lies under
it (``find_support``), looked up among the frame's depth points (``ScenePoints``):

1. Its lowest points (``LOW_PERCENTILE``) reach the table (within ``table_contact_m``):
   it rests on the table.
2. Points of anything else lie inside its footprint (shrunk by ``support_margin_m``)
   below its lowest point, or around it (the footprint grown by ``support_margin_m``)
   at most ``support_gap_m`` below its lowest point and in another instance's mask (an
   object on another hides what is right under it; unsegmented points around it may
   be the gripper): it rests on them, at their top (``SUPPORT_PERCENTILE``).
3. The frame's metadata names it held: its bottom is its own lowest point.
4. The table is seen under it, in ``hang_table_fraction`` of the footprint's 1 cm
   cells (an oblique view sees under a hanging object): it hangs; bottom = lowest point.
5. Otherwise nothing can be seen under it (a view from above never sees under an
   object): it is taken to rest on the table.

Heights are metres above the table plane; footprints are in the table's in-plane
coordinates (``e1``, ``e2`` of ``plane.plane_basis``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from generators.real.fitconfig import FitConfig
from generators.real.plane import Plane, backproject

LOW_PERCENTILE = 0.5
"""An object's lowest point: this percentile of its point heights (robust to stray points)."""
SUPPORT_PERCENTILE = 95.0
"""The top of what lies under an object: this percentile of those points' heights."""
SCENE_STRIDE = 2
"""Every SCENE_STRIDE-th pixel on both axes is a scene point (a quarter of them)."""
CELL_M = 0.01
"""Cell size (m) of the footprint grid that measures how much of the table is seen under it."""


@dataclass
class ScenePoints:
    """The frame's sensor depth points, strided. uv: (N, 2) metres, table coordinates,
    sorted by u; height: (N,) metres above the table; label: (N,) uint16 instance id (0 none)."""

    uv: np.ndarray
    height: np.ndarray
    label: np.ndarray

    @classmethod
    def from_frame(
        cls,
        depth: np.ndarray,
        valid: np.ndarray,
        instances: np.ndarray,
        k: np.ndarray,
        plane: Plane,
        e1: np.ndarray,
        e2: np.ndarray,
    ) -> ScenePoints:
        """depth: (H, W) float metres; valid: (H, W) bool sensor pixels; k: (3, 3)."""
        grid = np.zeros_like(valid)
        grid[::SCENE_STRIDE, ::SCENE_STRIDE] = True
        rows, cols = np.nonzero(valid & grid)
        points = backproject(depth, k, rows, cols)  # (N, 3) camera
        uv = np.stack([points @ e1, points @ e2], axis=1)
        order = np.argsort(uv[:, 0], kind="stable")  # by u: ``near`` cuts a slice
        labels = instances[rows, cols]
        return cls(uv=uv[order], height=plane.height(points)[order], label=labels[order])

    def near(self, corners_uv: np.ndarray, margin: float) -> ScenePoints:
        """The points within ``margin`` (m) of the (K, 2) corners' bounding box in u (a slice)."""
        lo, hi = np.searchsorted(
            self.uv[:, 0], [corners_uv[:, 0].min() - margin, corners_uv[:, 0].max() + margin]
        )
        return ScenePoints(self.uv[lo:hi], self.height[lo:hi], self.label[lo:hi])


@dataclass(frozen=True)
class Support:
    """bottom_m: height of the box's bottom above the table; kind: ``table``, ``object``
    (resting on another object, ``on_id`` its instance id or 0), ``held`` or ``hangs``."""

    bottom_m: float
    kind: str
    on_id: int = 0

    def note(self) -> str:
        if self.kind == "object":
            what = f"object {self.on_id}" if self.on_id else "something"
            return f"rests on {what}: bottom {self.bottom_m * 100:.1f} cm above the table"
        if self.kind == "held":
            return f"held by the robot: bottom at its lowest point, {self.bottom_m * 100:.1f} cm up"
        if self.kind == "hangs":
            return f"the table is seen under it: hangs {self.bottom_m * 100:.1f} cm above the table"
        return ""


def lowest_height(heights: np.ndarray) -> float:
    """An object's lowest point above the table (m) from its (N,) point heights."""
    return float(np.percentile(heights, LOW_PERCENTILE))


def find_support(
    obj_id: int,
    corners_uv: np.ndarray,
    lowest_m: float,
    held: bool,
    scene: ScenePoints,
    cfg: FitConfig,
) -> Support:
    """What holds object ``obj_id`` up; see the module docstring.

    corners_uv: (K, 2) metres, table coordinates of the box's top face corners.
    lowest_m: the object's lowest point above the table (``lowest_height``).
    """
    if lowest_m <= cfg.table_contact_m:
        return Support(0.0, "table")
    scene = scene.near(corners_uv, 2 * cfg.support_margin_m)  # all that the footprint can hold
    inside = _in_footprint(scene.uv, corners_uv, cfg.support_margin_m)
    near = _in_footprint(scene.uv, corners_uv, -cfg.support_margin_m)
    other = (scene.label != obj_id) & (scene.height > cfg.table_contact_m)
    below = inside & (scene.label != obj_id) & (scene.height < lowest_m - cfg.face_distance_m)
    just_below = (scene.height < lowest_m - cfg.face_distance_m) & (
        scene.height >= lowest_m - cfg.support_gap_m
    )
    things = other & ((inside & below) | (near & just_below & (scene.label > 0)))
    if things.sum() >= cfg.support_min_points:
        top = float(np.percentile(scene.height[things], SUPPORT_PERCENTILE))
        labels = scene.label[things]
        labels = labels[labels > 0]
        on_id = int(np.bincount(labels).argmax()) if labels.size else 0
        return Support(min(top, lowest_m), "object", on_id)
    if held:
        return Support(lowest_m, "held")
    table = below & (scene.height < cfg.min_height_m)
    if _seen_fraction(scene.uv[table], corners_uv, cfg) >= cfg.hang_table_fraction:
        return Support(lowest_m, "hangs")
    return Support(0.0, "table")


def _rect(corners_uv: np.ndarray, margin: float):
    """(centre (2,), axes (2, 2) rows, half sizes (2,)) of the corners' minimum-area
    rectangle, shrunk by ``margin`` on every side (never below 0)."""
    (cx, cy), (w, h), angle = cv2.minAreaRect(corners_uv.astype(np.float32))
    theta = np.radians(angle)
    axes = np.array([[np.cos(theta), np.sin(theta)], [-np.sin(theta), np.cos(theta)]])
    half = np.maximum(np.array([w, h]) / 2.0 - margin, 0.0)  # margin < 0 grows it
    return np.array([cx, cy]), axes, half


def _in_footprint(uv: np.ndarray, corners_uv: np.ndarray, margin: float) -> np.ndarray:
    """(N,) bool: the (N, 2) table points inside the shrunk footprint rectangle."""
    centre, axes, half = _rect(corners_uv, margin)
    local = (uv - centre) @ axes.T  # (N, 2) rectangle coordinates
    return np.all(np.abs(local) <= half, axis=1)


def _seen_fraction(table_uv: np.ndarray, corners_uv: np.ndarray, cfg: FitConfig) -> float:
    """Fraction of the shrunk footprint's ``CELL_M`` cells in which a table point is seen."""
    centre, axes, half = _rect(corners_uv, cfg.support_margin_m)
    cells = np.maximum(np.ceil(2 * half / CELL_M).astype(int), 1)
    if len(table_uv) == 0:
        return 0.0
    local = (table_uv - centre) @ axes.T + half  # (M, 2) in [0, 2 half]
    idx = np.clip((local / CELL_M).astype(int), 0, cells - 1)
    seen = np.zeros(cells, dtype=bool)
    seen[idx[:, 0], idx[:, 1]] = True
    return float(seen.mean())
