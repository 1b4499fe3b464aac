"""How far a fitted box is from the truth: centre, yaw, extents and 3D IoU.

Boxes are compared as *upright* boxes: the box axis closest to world z is its height
axis, the longer of the other two its length axis, and yaw is that axis's angle in
the world xy plane. A fitted box (z = table normal) is upright by construction; a box
resting on a face of a level table is upright too, which is what the realistic-sensor
test set holds. The 3D IoU intersects the two footprints exactly (convex polygon
clipping, Sutherland-Hodgman) and multiplies by the overlap of their height ranges.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

SQUARE_TOLERANCE_M = 0.005
"""Footprints whose sides differ by less than this are treated as squares (yaw mod 90)."""


@dataclass(frozen=True)
class UprightBox:
    """center: (3,) metres, world. yaw: radians about world z of the length axis.

    extent: (3,) metres, (length >= width, width, height).
    """

    center: np.ndarray
    yaw: float
    extent: np.ndarray


@dataclass(frozen=True)
class BoxErrors:
    """center_m: centre distance (m); yaw_deg: modulo the footprint's symmetry;
    extent_m: mean |extent difference| over length, width, height (m); iou: 3D IoU."""

    center_m: float
    yaw_deg: float
    extent_m: float
    iou: float


def upright(center, quat_xyzw, extent) -> UprightBox:
    """An oriented box (centre (3,), quaternion xyzw (4,), full edges (3,)) as an ``UprightBox``."""
    rot = Rotation.from_quat(np.asarray(quat_xyzw, dtype=np.float64)).as_matrix()
    extent = np.asarray(extent, dtype=np.float64)
    up = int(np.argmax(np.abs(rot[2])))
    flat = [i for i in range(3) if i != up]
    long_i, short_i = sorted(flat, key=lambda i: -extent[i])
    axis = rot[:, long_i]
    yaw = math.atan2(axis[1], axis[0])
    return UprightBox(
        center=np.asarray(center, dtype=np.float64),
        yaw=yaw,
        extent=np.array([extent[long_i], extent[short_i], extent[up]]),
    )


def footprint(box: UprightBox) -> np.ndarray:
    """(4, 2) world xy corners of the box's footprint, counter-clockwise."""
    c, s = math.cos(box.yaw), math.sin(box.yaw)
    half = 0.5 * box.extent[:2]
    local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half
    return box.center[:2] + local @ np.array([[c, s], [-s, c]])


def polygon_area(poly: np.ndarray) -> float:
    """Area of a simple polygon (K, 2) by the shoelace formula (0 for fewer than 3 corners)."""
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def clip_convex(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Intersection of convex polygons (K, 2) and (L, 2), both counter-clockwise (Sutherland-Hodgman)."""
    out = subject
    for i in range(len(clip)):
        if len(out) == 0:
            break
        a, b = clip[i], clip[(i + 1) % len(clip)]
        edge = b - a
        side = edge[0] * (out[:, 1] - a[1]) - edge[1] * (out[:, 0] - a[0])  # >= 0: inside (left)
        kept = []
        for j in range(len(out)):
            p, q = out[j], out[(j + 1) % len(out)]
            sp, sq = side[j], side[(j + 1) % len(out)]
            if sp >= 0:
                kept.append(p)
            if (sp >= 0) != (sq >= 0):
                kept.append(p + (q - p) * (sp / (sp - sq)))
        out = np.array(kept).reshape(-1, 2)
    return out


def iou_upright(a: UprightBox, b: UprightBox) -> float:
    """3D IoU of two upright boxes: footprint intersection area x height overlap / union volume."""
    area = polygon_area(clip_convex(footprint(a), footprint(b)))
    lo = max(a.center[2] - a.extent[2] / 2, b.center[2] - b.extent[2] / 2)
    hi = min(a.center[2] + a.extent[2] / 2, b.center[2] + b.extent[2] / 2)
    inter = area * max(0.0, hi - lo)
    union = float(np.prod(a.extent) + np.prod(b.extent)) - inter
    return inter / union if union > 0 else 0.0


def yaw_error_deg(a: UprightBox, b: UprightBox) -> float:
    """|yaw difference| in degrees modulo 180 (90 when ``b``'s footprint is nearly square)."""
    period = 90.0 if b.extent[0] - b.extent[1] < SQUARE_TOLERANCE_M else 180.0
    diff = math.degrees(a.yaw - b.yaw) % period
    return min(diff, period - diff)


def box_errors(fit: UprightBox, truth: UprightBox) -> BoxErrors:
    """All four errors of ``fit`` against ``truth``."""
    return BoxErrors(
        center_m=float(np.linalg.norm(fit.center - truth.center)),
        yaw_deg=yaw_error_deg(fit, truth),
        extent_m=float(np.mean(np.abs(fit.extent - truth.extent))),
        iou=iou_upright(fit, truth),
    )
