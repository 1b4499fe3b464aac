"""Box assembly: the top face, its rectangle, the box under it, its confidence and flags.

Steps 6, 7 and 9-10 of ``generators.real.boxfit``'s outline: ``TopFace`` (level or
tilted), ``box_top`` (the top face's rectangle from a footprint, optionally along a side
face's normal), ``box_record`` (the box from that rectangle down to its support),
``box_confidence`` (``fitcheck.depth_agreement``) and ``box_flags`` (the ``FIT_FLAGS``
that apply). Vectors are camera frame unless named world.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from generators.real.fitcheck import depth_agreement
from generators.real.fitconfig import FitConfig
from generators.real.fitframe import FitFrame, crop_points
from generators.real.plane import Plane, plane_basis, tilt_deg
from generators.real.support import Support
from schemas.records import FIT_FLAGS, HELD, LOW_CONFIDENCE, FitQuality, ObjectRecord

POINTS_ABOVE_M = 0.01
"""``points_above_box``: a mask point this far above the box's top counts as above it."""


@dataclass(frozen=True)
class TopFace:
    """The top face: normal (3,) unit, camera frame (the table's for a level face);
    offset: its plane's d (n . p + d = 0); height_m: its height above the table where
    level (the highest corner decides for a tilted face)."""

    normal: np.ndarray
    offset: float
    height_m: float
    tilted: bool

    @classmethod
    def level(cls, height: float, frame: FitFrame) -> TopFace:
        return cls(frame.plane.normal, frame.plane.offset - height, height, False)

    @classmethod
    def of_face(cls, face: Plane, on_face: np.ndarray, frame: FitFrame, cfg: FitConfig) -> TopFace:
        heights = frame.plane.height(on_face)
        if tilt_deg(face.normal, frame.plane.normal) < cfg.level_max_tilt_deg:
            return cls.level(float(np.median(heights)), frame)
        return cls(face.normal, face.offset, float(np.max(heights)), True)


@dataclass(frozen=True)
class BoxTop:
    """A box's top face: centre (3,), x axis (3,) and normal (3,), camera frame; length,
    width (m); top_corners_uv: (4, 2) its corners in table coordinates."""

    top_centre: np.ndarray
    x_axis: np.ndarray
    normal: np.ndarray
    length: float
    width: float
    top_corners_uv: np.ndarray
    top_corner_heights: np.ndarray


def box_top(
    footprint: np.ndarray,
    top: TopFace,
    pixel_m: float,
    frame: FitFrame,
    x_hint: np.ndarray | None = None,
) -> BoxTop:
    """The top face rectangle of ``footprint`` (N, 3) camera points seen along ``top.normal``.

    Its sides: along ``x_hint`` (3,), camera frame (a second face's normal), projected on
    the top plane, when given; else the footprint's minimum-area rectangle. x is the
    longer side.
    """
    b1, b2 = plane_basis(Plane(top.normal, top.offset), frame.e1)
    uv = np.stack([footprint @ b1, footprint @ b2], axis=1)
    hint = None if x_hint is None else np.array([x_hint @ b1, x_hint @ b2])
    if hint is not None and np.linalg.norm(hint) > 0.5:  # the hint lies mostly in the top plane
        axis = hint / np.linalg.norm(hint)
        if np.ptp(uv @ axis) < np.ptp(uv @ np.array([-axis[1], axis[0]])):
            axis = np.array([-axis[1], axis[0]])  # x along the longer side
    else:
        (_, _), (w, h), angle = cv2.minAreaRect(uv.astype(np.float32))
        theta = math.radians(angle) + (0.0 if w >= h else math.pi / 2)
        axis = np.array([math.cos(theta), math.sin(theta)])
    side = np.array([-axis[1], axis[0]])
    a, b = uv @ axis, uv @ side
    length = float(a.max() - a.min()) + pixel_m
    width = float(b.max() - b.min()) + pixel_m
    mid = 0.5 * (a.max() + a.min()) * axis + 0.5 * (b.max() + b.min()) * side
    centre = mid[0] * b1 + mid[1] * b2 - top.offset * top.normal  # on the top plane
    x_cam = axis[0] * b1 + axis[1] * b2
    y_cam = np.cross(top.normal, x_cam)
    corners = np.array(
        [
            centre + sx * 0.5 * length * x_cam + sy * 0.5 * width * y_cam
            for sx in (-1, 1)
            for sy in (-1, 1)
        ]
    )  # (4, 3)
    corners_uv = np.stack([corners @ frame.e1, corners @ frame.e2], axis=1)
    return BoxTop(centre, x_cam, top.normal, length, width, corners_uv, frame.plane.height(corners))


def box_record(
    obj: ObjectRecord,
    box: BoxTop,
    bottom_m: float,
    frame: FitFrame,
    quality: FitQuality,
    mask_px: int,
    visible: float,
) -> ObjectRecord:
    """The box under the top face ``box`` whose lowest corner is ``bottom_m`` above the table.

    Its height along its own z (the top face's normal) is (lowest top corner height -
    bottom) / cos(tilt): a level box spans bottom .. top; a leaning one touches the
    bottom with its lowest edge.
    """
    cos_tilt = float(box.normal @ frame.plane.normal)
    height = max(float(box.top_corner_heights.min()) - bottom_m, 0.0) / max(cos_tilt, 1e-6)
    center_cam = box.top_centre - 0.5 * height * box.normal
    rot_cam = np.column_stack([box.x_axis, np.cross(box.normal, box.x_axis), box.normal])
    rot_world = frame.t_wc[:3, :3] @ rot_cam
    if rot_world[0, 0] < 0:  # yaw in (-90, 90]: turn the box half a turn about its z
        rot_world[:, :2] *= -1.0
    center_world = frame.t_wc[:3, :3] @ center_cam + frame.t_wc[:3, 3]
    rotation = Rotation.from_matrix(rot_world)
    return replace(
        obj,
        center_world=tuple(float(x) for x in center_world),
        quat_world=tuple(float(x) for x in rotation.as_quat()),  # scipy's order is xyzw
        euler_world=tuple(float(x) for x in rotation.as_euler("xyz")),  # extrinsic, like pybullet
        extent=(box.length, box.width, float(height)),
        center_cam=tuple(float(x) for x in center_cam),
        visible_px=mask_px,
        visibility=visible,
        fit_quality=quality,
    )


def box_confidence(
    cloud: np.ndarray, record: ObjectRecord, frame: FitFrame, cfg: FitConfig
) -> float:
    """The share of the object's (N, 3) camera-frame ``cloud`` points that the box would
    show the camera: each point's ray enters the box within 2 x ``face_distance_m`` of it
    (``fitcheck.depth_agreement``). A box fitted level over a leaning object hides the
    points under its top; one fitted on a side face misses the rest."""
    if not len(cloud):
        return 0.0
    return float(np.mean(depth_agreement(cloud, record, frame.t_wc, 2 * cfg.face_distance_m)))


def box_flags(
    record: ObjectRecord,
    obj: ObjectRecord,
    support: Support,
    concave: bool,
    num_points: int,
    visible: float,
    sensor: np.ndarray,
    r0: int,
    c0: int,
    frame: FitFrame,
    cfg: FitConfig,
) -> tuple[str, ...]:
    """The ``FIT_FLAGS`` that apply to a fitted ``record``; ``sensor``: (h, w) bool crop of
    the eroded mask's sensor-depth pixels."""
    flags = set(obj.fit_flags) & {HELD}
    if support.bottom_m > cfg.table_contact_m:
        flags.add("off_table")
    if concave:
        flags.add("concave")
    if num_points < cfg.few_points:
        flags.add("few_points")
    if visible < cfg.min_sensor_fraction:
        flags.add("mostly_inpainted")
    heights = frame.plane.height(crop_points(sensor, r0, c0, frame))
    top = top_height(record, frame)
    if heights.size and float(np.mean(heights > top + POINTS_ABOVE_M)) > cfg.points_above_fraction:
        flags.add("points_above_box")
    if not cfg.min_plausible_height_m <= record.extent[2] <= cfg.max_plausible_height_m:
        flags.add("implausible_height")
    if record.fit_quality.confidence < cfg.confidence_floor:
        flags.add(LOW_CONFIDENCE)
    return tuple(f for f in FIT_FLAGS if f in flags)


def top_height(record: ObjectRecord, frame: FitFrame) -> float:
    """Height (m) above the table of the box's highest corner."""
    rot = Rotation.from_quat(record.quat_world).as_matrix()
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    corners = np.asarray(record.center_world) + (signs * 0.5 * np.asarray(record.extent)) @ rot.T
    t_cw = np.linalg.inv(frame.t_wc)
    return float(frame.plane.height(corners @ t_cw[:3, :3].T + t_cw[:3, 3]).max())
