"""Grade a fitted box against its own mask's depth points: good, doubtful or bad.

The rule (``check_fit``): take the instance mask, eroded by ``erosion_px``, and the
sensor's own depth inside it (no inpainted pixels), back-projected to the camera frame.

- ``inside``: the fraction of those points within ``near_m`` (1 cm) of the box solid
  (distance 0 inside the box);
- ``top_error_m``: the box's highest corner above the table minus the points'
  ``top_percentile`` (99th) height above the table.

A fit is **good** when ``inside >= good_inside`` (0.9) and ``|top_error_m| <=
good_top_m`` (1.5 cm); **bad** when ``inside < bad_inside`` (0.75) or ``|top_error_m|
> bad_top_m`` (3 cm), or when the object has no box; **doubtful** otherwise. The good
thresholds are the acceptance rule of the real-frame benchmark; the bad thresholds (the
doubtful band between) are our choice. Heights are measured from the table plane of
the fit (``FrameFitInfo``), so the rule holds in any world frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

import priors.rotations as rotations
from generators.real.plane import backproject
from schemas.records import ObjectRecord, Sample

GRADES = ("good", "doubtful", "bad")


@dataclass(frozen=True)
class CheckRule:
    """Thresholds of the grade (metres, fractions); see the module docstring."""

    erosion_px: int = 2
    near_m: float = 0.01
    top_percentile: float = 99.0
    good_inside: float = 0.9
    good_top_m: float = 0.015
    bad_inside: float = 0.75
    bad_top_m: float = 0.03
    min_depth_m: float = 0.1
    max_depth_m: float = 3.0


@dataclass(frozen=True)
class FitCheck:
    """One object's grade. inside: fraction of points near the box; top_error_m: box top
    minus the points' top (m, + = box too tall); box_height_m: box top above the table;
    points_top_m: the points' top above the table; num_points: eroded-mask points."""

    object_id: int
    grade: str
    inside: float
    top_error_m: float
    box_height_m: float
    points_top_m: float
    num_points: int


def box_corners(obj: ObjectRecord) -> np.ndarray:
    """(8, 3) float64 world-frame corners of the object's box (metres)."""
    return rotations.box_corners(obj.center_world, obj.quat_world, obj.extent)[0]


def distance_to_box(points_world: np.ndarray, obj: ObjectRecord) -> np.ndarray:
    """(N,) metres from (N, 3) world points to the box solid (0 inside)."""
    rot = Rotation.from_quat(np.asarray(obj.quat_world, dtype=np.float64)).as_matrix()
    local = (points_world - np.asarray(obj.center_world, dtype=np.float64)) @ rot  # (N, 3) box axes
    excess = np.maximum(np.abs(local) - 0.5 * np.asarray(obj.extent, dtype=np.float64), 0.0)
    return np.linalg.norm(excess, axis=1)


def depth_agreement(
    points_cam: np.ndarray, obj: ObjectRecord, cam_to_world: np.ndarray, tol_m: float
) -> np.ndarray:
    """(N,) bool: the (N, 3) camera-frame points that the object's box would show the
    camera, within ``tol_m``: a point outside the box lies within ``tol_m`` of it; a point
    inside it lies within ``tol_m`` (along that face's normal) of the face through which
    its camera ray enters the box. Points deep under the box's visible faces disagree:
    the box hides them."""
    t_wc = np.asarray(cam_to_world, dtype=np.float64)
    rot_w = Rotation.from_quat(np.asarray(obj.quat_world, dtype=np.float64)).as_matrix()
    rot = t_wc[:3, :3].T @ rot_w  # box axes, camera frame
    centre = t_wc[:3, :3].T @ (np.asarray(obj.center_world, dtype=np.float64) - t_wc[:3, 3])
    half = 0.5 * np.asarray(obj.extent, dtype=np.float64)
    origin = -centre @ rot  # (3,) the camera in box coordinates
    ray = points_cam @ rot  # (N, 3) box axes; the point is origin + 1 x ray
    local = origin + ray
    gap = np.abs(local) - half  # (N, 3), all < 0 inside
    inside = np.all(gap <= 0, axis=1)
    agree = np.linalg.norm(np.maximum(gap, 0.0), axis=1) <= tol_m
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half - origin) / ray, (half - origin) / ray
    enter = np.nan_to_num(np.minimum(t1, t2), nan=-np.inf)  # (N, 3) per slab
    axis = np.argmax(enter, axis=1)  # the face the ray enters through
    near = enter[np.arange(len(ray)), axis]
    depth = (1.0 - near) * np.abs(ray[np.arange(len(ray)), axis])  # along that face's normal
    return np.where(inside, depth <= tol_m, agree)


def check_fit(
    sample: Sample,
    obj: ObjectRecord,
    table_normal_cam: np.ndarray,
    table_offset_m: float,
    cam_to_world: np.ndarray,
    rule: CheckRule | None = None,
) -> FitCheck:
    """Grade ``obj``'s box against the depth points of its mask in ``sample``.

    sample: the imported frame (raw depth, instances). table_normal_cam: (3,) unit,
    camera frame, and table_offset_m: the fit's table plane (``FrameFitInfo``).
    cam_to_world: (4, 4) T_wc the box is expressed in.
    """
    rule = rule or CheckRule()
    depth = sample.depth
    valid = (depth >= rule.min_depth_m) & (depth <= rule.max_depth_m)
    mask = (sample.instances == obj.id).astype(np.uint8)
    if rule.erosion_px:
        size = 2 * rule.erosion_px + 1
        mask = cv2.erode(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size)))
    rows, cols = np.nonzero((mask > 0) & valid)
    points = backproject(depth, np.asarray(sample.intrinsics), rows, cols)  # (N, 3) camera
    n = np.asarray(table_normal_cam, dtype=np.float64)
    heights = points @ n + table_offset_m
    top = float(np.percentile(heights, rule.top_percentile)) if len(points) else math.nan
    if len(points) == 0 or not np.all(np.isfinite(obj.center_world)):
        return FitCheck(obj.id, "bad", 0.0, math.nan, math.nan, top, len(points))
    t_wc = np.asarray(cam_to_world, dtype=np.float64)
    world = points @ t_wc[:3, :3].T + t_wc[:3, 3]
    inside = float(np.mean(distance_to_box(world, obj) <= rule.near_m))
    corners_cam = (box_corners(obj) - t_wc[:3, 3]) @ t_wc[:3, :3]  # world -> camera
    box_top = float(np.max(corners_cam @ n + table_offset_m))
    error = box_top - top
    return FitCheck(obj.id, _grade(inside, error, rule), inside, error, box_top, top, len(points))


def _grade(inside: float, top_error: float, rule: CheckRule) -> str:
    if inside >= rule.good_inside and abs(top_error) <= rule.good_top_m:
        return "good"
    if inside < rule.bad_inside or abs(top_error) > rule.bad_top_m:
        return "bad"
    return "doubtful"
