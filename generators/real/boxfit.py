"""Oriented 3D boxes for the instances of a real RGB-D frame (the paper's annotation pipeline).

Outline of ``fit_boxes(sample, cfg)``:

1. Depth holes are filled (``generators.real.inpaint``, ``cfg.inpaint_method``); the
   fill fraction is recorded. Visibility always counts the sensor's own pixels.
2. The table plane: RANSAC (``plane.ransac_plane``, seeded numpy) over the valid pixels outside
   the instance masks, refined by least squares. With a recorded camera pose, planes
   tilted more than ``table_max_tilt_deg`` from world up are skipped.
3. The world frame: the recorded ``cam_to_world`` when there is one (and
   ``world_frame = "auto"``); otherwise the table frame (z = table normal, table top
   at z = 0, origin where the optical axis meets the table, x along the camera's x
   projected on the table), which ``FrameFitInfo.cam_to_world`` returns.
4. Per instance (in its bounding-box crop): erode the mask by ``erosion_px`` against
   bleeding edges; back-project; gate points lower than ``min_height_m`` above the
   table (table pixels) or farther than ``depth_gate_m`` from the median depth
   (background, neighbours); voxel-downsample and remove statistical outliers.
5. The faces (``faces.find_faces``): round by round, the largest plane of the points not yet
   explained, each the largest of the best RANSAC hypotheses once refitted to its own
   inliers (so the seed hardly matters; hypotheses are scored on at most
   ``face_ransac_points`` points), kept when supported (``min_points``; a tilted face at
   least ``face_min_width_m`` wide, its normal sure within ``face_max_normal_error_deg``)
   and within ``face_square_deg`` of perpendicular to
   the faces kept before it. The top is the most upward face tilted at most
   ``face_max_tilt_deg`` (the arm's reach) on which almost all points lie at or below
   it (``face_max_above_fraction``); without one the fit falls back to the highest
   points (98th percentile) and flags ``concave`` when a near-level face
   (``concave_max_tilt_deg``) was refused: rims and top walls win over a bowl's inside.
6. Level or tilted: a face within ``level_max_tilt_deg`` of the table is level: box z =
   table normal, height = the face's median height. A more tilted face (a leaning box)
   gives the box its roll and pitch: box z = the face normal, and its lowest bottom
   corner touches the support.
7. The footprint: the top face's pixels (grown back inside the un-eroded mask,
   largest connected part) seen along the box's z; yaw and the two extents from its
   minimum-area rectangle, plus one pixel (points are pixel centres). With other faces
   kept, a second box is built on the frame that fits all of them at once
   (``faces.joint_axes``: z the top's normal, x a side's, weighted by their points), and the
   box that explains more of the points (the confidence, step 9) is kept. Without a top
   face: the gated points whose 3 x 3 depth neighbourhood spans at most
   ``edge_jump_m`` (mixed-depth pixels at silhouette edges would stretch it along the
   view rays).
8. The bottom (``generators.real.support``): the table when the object's lowest points
   reach it; else the top of what lies under it (another object); else, for an object
   the frame's metadata names ``held``, or one under which the table is seen, its own
   lowest point; else the table (a view from above cannot see under an object).
9. The confidence (``fit_quality.confidence``): the share of the object's points that
   the box would show the camera within 2 x ``face_distance_m``
   (``fitcheck.depth_agreement``: a box fitted level over a leaning object hides the
   points under its top, one fitted to a merged mask the lower object's).
10. ``fit_flags`` (``schemas.records.FIT_FLAGS``): held, off_table, concave, few_points,
   mostly_inpainted, points_above_box, implausible_height, low_confidence (confidence
   under ``confidence_floor``); the notes go to ``fit_quality.note`` and
   ``FrameFitInfo.notes``.
11. Every object comes back, with ``fit_quality``; an object that cannot be fitted has
   NaN box fields and ``fit_quality.reason`` says why.

Box axes: x along the longer side of the top face (the footprint's rectangle or the
joint frame of the faces decides its direction), z = the top face's normal for a
tilted face, else the table normal; so extent = (length, width, height) and yaw is in
(-90, 90] degrees. A held object is left out of the pick order by annotate and
aggregate, with a warning.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from generators.real.boxes import TopFace, box_confidence, box_flags, box_record, box_top
from generators.real.errors import RealDataError
from generators.real.faces import find_faces, joint_axes
from generators.real.fitconfig import FitConfig
from generators.real.fitframe import (
    FitFrame,
    clean_cloud,
    crop_mask,
    disk,
    edge_free_footprint,
    face_region,
    gated_points,
)
from generators.real.inpaint import inpaint_depth
from generators.real.plane import (
    Plane,
    backproject,
    fit_table_plane,
    optical_axis_point,
    plane_basis,
    ray_plane,
    table_frame,
    tilt_deg,
)
from generators.real.support import ScenePoints, find_support, lowest_height
from priors.workspace import EE_START_HEIGHT
from schemas.records import NO_BOX, FitQuality, ObjectRecord, Sample

HIGH_PERCENTILE = 98.0
"""Height of an object without a horizontal top face: this percentile of its point heights."""

MIN_FACE_PIXELS = 10
"""Fewest top-face pixels from which a footprint is taken (else the face's RANSAC inliers)."""

log = logging.getLogger("generators.real.boxfit")

_NAN3 = (math.nan,) * 3


@dataclass
class FrameFitInfo:
    """What ``fit_boxes`` found for the frame as a whole.

    table_normal_cam: (3,) unit, camera frame; table_offset_m: d of n . p + d = 0.
    up_angle_deg: angle between the table normal and the recorded pose's world up (NaN
    without a recorded pose). world_frame: ``recorded`` or ``table``. cam_to_world:
    (4, 4) T_wc the boxes are expressed in. ee_pose: (7,) xyz + xyzw, world.
    notes: object id -> remark on a fit that succeeded in a degraded way.
    reason: empty, or why no object could be fitted (e.g. no table plane).
    """

    sample_id: str
    table_normal_cam: tuple[float, float, float] = _NAN3
    table_offset_m: float = math.nan
    table_inlier_ratio: float = 0.0
    table_residual_m: float = math.nan
    up_angle_deg: float = math.nan
    world_frame: str = "recorded"
    cam_to_world: np.ndarray = field(default_factory=lambda: np.full((4, 4), np.nan))
    ee_pose: np.ndarray = field(default_factory=lambda: np.full(7, np.nan))
    inpaint_method: str = "none"
    filled_fraction: float = 0.0
    num_fitted: int = 0
    num_failed: int = 0
    seconds: float = 0.0
    notes: dict[int, str] = field(default_factory=dict)
    reason: str = ""


def fit_boxes(sample: Sample, cfg: FitConfig) -> tuple[list[ObjectRecord], FrameFitInfo]:
    """Fit an oriented box to every object of a real ``sample``; see the module docstring."""
    start = time.perf_counter()
    _check_sample(sample)
    info = FrameFitInfo(sample_id=sample.sample_id, inpaint_method=cfg.inpaint_method)
    raw_valid = _in_range(sample.depth, cfg)
    filled = inpaint_depth(
        np.where(raw_valid, sample.depth, 0.0), sample.rgb, cfg.inpaint_method, cfg.inpaint_band_px,
        cfg.inpaint_max_unknowns,
    )  # fmt: skip
    info.filled_fraction = filled.filled_fraction
    depth = np.where(_in_range(filled.depth, cfg), filled.depth, 0.0).astype(np.float32)
    plane = _table(sample, raw_valid, cfg, info)
    if plane is None:
        objects = [_failed(o, sample, raw_valid, info.reason) for o in sample.objects]
        return objects, _finish(info, objects, start)
    t_wc = _world_frame(sample, plane, cfg, info)
    e1, e2 = plane_basis(plane, np.linalg.inv(t_wc)[:3, 0])
    scene = ScenePoints.from_frame(
        depth, raw_valid, sample.instances, sample.intrinsics, plane, e1, e2
    )
    frame = FitFrame(
        depth, raw_valid, sample.instances, sample.intrinsics, plane, t_wc, e1, e2, scene
    )
    objects = [_fit_one(obj, frame, cfg, info) for obj in sample.objects]
    return objects, _finish(info, objects, start)


def annotate_sample(sample: Sample, cfg: FitConfig) -> tuple[Sample, FrameFitInfo]:
    """``fit_boxes``, then a copy of ``sample`` with the fitted objects, cam_to_world and ee_pose."""
    objects, info = fit_boxes(sample, cfg)
    if info.reason:
        return replace(sample, objects=objects), info
    return replace(
        sample, objects=objects, cam_to_world=info.cam_to_world, ee_pose=info.ee_pose
    ), info


def _check_sample(sample: Sample) -> None:
    name = sample.sample_id
    k = np.asarray(sample.intrinsics, dtype=np.float64)
    if k.shape != (3, 3) or not np.isfinite(k).all() or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise RealDataError(
            name, f"intrinsics must be a finite 3x3 K with fx, fy > 0, got {k.tolist()}"
        )
    shape = sample.depth.shape
    if sample.instances.shape != shape or sample.rgb.shape[:2] != shape:
        raise RealDataError(
            name,
            f"depth {shape}, instances {sample.instances.shape} and rgb {sample.rgb.shape[:2]} differ in size",
        )
    finite = np.isfinite(sample.depth)
    if (finite & (sample.depth < 0)).any() or not finite.all():
        raise RealDataError(name, "depth has NaN, inf or negative values (use 0 for missing)")


def _in_range(depth: np.ndarray, cfg: FitConfig) -> np.ndarray:
    return (depth >= cfg.min_depth_m) & (depth <= cfg.max_depth_m)


def _table(
    sample: Sample, raw_valid: np.ndarray, cfg: FitConfig, info: FrameFitInfo
) -> Plane | None:
    """The table plane from valid pixels outside the (dilated) masks; fills the table fields of info."""
    objects = cv2.dilate((sample.instances > 0).astype(np.uint8), disk(cfg.erosion_px + 1)) > 0
    rows, cols = np.nonzero(raw_valid & ~objects)
    stride = max(1, math.ceil(rows.size / cfg.table_max_points))
    rows, cols = rows[::stride], cols[::stride]
    if rows.size < cfg.min_points:
        info.reason = f"no table plane: only {rows.size} valid pixels outside the masks"
        return None
    points = backproject(sample.depth, sample.intrinsics, rows, cols)
    up_cam = _recorded_up(sample)
    plane = fit_table_plane(
        points, cfg.table_distance_m, cfg.table_ransac_iters, cfg.table_max_planes, up_cam,
        cfg.table_max_tilt_deg, cfg.seed,
    )  # fmt: skip
    if plane is None:
        info.reason = "no table plane: no RANSAC plane within table_max_tilt_deg of world up"
        return None
    info.table_normal_cam = tuple(float(x) for x in plane.normal)
    info.table_offset_m = plane.offset
    info.table_inlier_ratio = plane.inlier_ratio
    info.table_residual_m = plane.residual
    info.up_angle_deg = math.nan if up_cam is None else tilt_deg(plane.normal, up_cam)
    return plane


def _recorded_up(sample: Sample) -> np.ndarray | None:
    """World +z in the camera frame, (3,), from a recorded (finite) cam_to_world; else None."""
    t_wc = np.asarray(sample.cam_to_world, dtype=np.float64)
    if not np.isfinite(t_wc).all():
        return None
    return t_wc[:3, :3].T @ np.array([0.0, 0.0, 1.0])


def _world_frame(sample: Sample, plane: Plane, cfg: FitConfig, info: FrameFitInfo) -> np.ndarray:
    """T_wc (4, 4) of the boxes' world; sets info.world_frame, info.cam_to_world, info.ee_pose."""
    recorded = np.asarray(sample.cam_to_world, dtype=np.float64)
    has_pose = bool(np.isfinite(recorded).all())
    if has_pose and cfg.world_frame == "auto":
        t_wc, info.world_frame = recorded, "recorded"
    elif has_pose:  # the table frame, keeping the recorded world's origin and x direction
        t_cw = np.linalg.inv(recorded)
        t_wc, info.world_frame = table_frame(plane, t_cw[:3, 3], t_cw[:3, 0]), "table"
    else:
        t_wc = table_frame(plane, optical_axis_point(plane), np.array([1.0, 0.0, 0.0]))
        info.world_frame = "table"
    info.cam_to_world = t_wc
    ee = np.asarray(sample.ee_pose, dtype=np.float64)
    keep_ee = info.world_frame == "recorded" and np.isfinite(ee).all()
    info.ee_pose = ee.copy() if keep_ee else _default_ee(sample, plane, t_wc)
    return t_wc


def _default_ee(sample: Sample, plane: Plane, t_wc: np.ndarray) -> np.ndarray:
    """The sim convention: above the table point seen at the image's bottom-right corner."""
    hit = ray_plane(plane, sample.intrinsics, float(sample.width), float(sample.height))
    if hit is None:
        return np.full(7, np.nan)
    up_world = t_wc[:3, :3] @ plane.normal
    p = t_wc[:3, :3] @ hit + t_wc[:3, 3] + EE_START_HEIGHT * up_world
    return np.array([p[0], p[1], p[2], 0.0, 0.0, 0.0, 1.0])


def _fit_one(
    obj: ObjectRecord, frame: FitFrame, cfg: FitConfig, info: FrameFitInfo
) -> ObjectRecord:
    crop = crop_mask(frame.instances == obj.id, cfg.erosion_px + 2)
    if crop is None:
        return _with_fit(obj, FitQuality(reason="empty mask"), 0, 0.0)
    (r0, c0), mask = crop
    window = (slice(r0, r0 + mask.shape[0]), slice(c0, c0 + mask.shape[1]))
    raw = frame.raw_valid[window] & mask
    visible = float(raw.sum() / mask.sum())
    mask_px = int(mask.sum())
    if raw.sum() < cfg.min_points:
        reason = (
            "no valid depth in mask"
            if not raw.any()
            else f"only {int(raw.sum())} mask pixels with depth"
        )
        return _with_fit(obj, FitQuality(visible_fraction=visible, reason=reason), mask_px, visible)
    depth = frame.depth[window]
    eroded = cv2.erode(mask.astype(np.uint8), disk(cfg.erosion_px)) > 0
    notes = []
    if (eroded & (depth > 0)).sum() < cfg.min_points:
        eroded = mask
        notes.append("mask too thin to erode")
    points = gated_points(eroded & (depth > 0), r0, c0, frame, cfg)
    if len(points) < cfg.min_points:
        quality = FitQuality(
            visible_fraction=visible,
            num_points=len(points),
            reason="too few points after depth gating",
        )
        return _with_fit(obj, quality, mask_px, visible)
    cloud = clean_cloud(points, cfg)
    if len(cloud) < cfg.min_points:
        quality = FitQuality(
            visible_fraction=visible,
            num_points=len(cloud),
            reason="too few points after outlier removal",
        )
        return _with_fit(obj, quality, mask_px, visible)
    pixel_m = float(np.median(depth[eroded & (depth > 0)])) / frame.k[0, 0]
    # the cloud comes from the mask eroded by erosion_px: a face is that much wider
    faces, face, concave = find_faces(cloud, frame.plane, cfg, (2 * cfg.erosion_px + 1) * pixel_m)
    if face is None:
        top = TopFace.level(float(np.percentile(frame.plane.height(cloud), HIGH_PERCENTILE)), frame)
        footprint = edge_free_footprint(eroded & (depth > 0), depth, r0, c0, frame, cfg, cloud)
        quality = FitQuality(0.0, math.nan, visible, len(cloud), "")
        candidates = [("highest points", top, footprint, None, quality)]
        notes.append(
            "top face refused: points above it (concave); height from the highest points"
            if concave
            else "no top face within face_max_tilt_deg; height from the highest points"
        )
    else:
        plane = face
        on_face = cloud[np.abs(plane.height(cloud)) <= cfg.face_distance_m]
        top = TopFace.of_face(plane, on_face, frame, cfg)
        quality = FitQuality(face.inlier_ratio, plane.residual, visible, len(cloud), "")
        if not top.tilted:  # level: the face is the table-parallel plane at its height
            plane = Plane(top.normal, top.offset)  # (a narrow face's own plane may lean
            on_face = cloud[np.abs(plane.height(cloud)) <= cfg.face_distance_m]  # over an edge)
        footprint = face_region(mask & raw, depth, r0, c0, plane, frame, cfg)
        if len(footprint) < MIN_FACE_PIXELS:
            footprint = on_face
        candidates = [("face", top, footprint, None, quality)]
        sides = [f for f in faces if f is not face]
        if sides:  # the box frame that fits all its kept faces at once
            rot = joint_axes(face, sides)
            on_top = cloud[np.abs(face.height(cloud)) <= cfg.face_distance_m]
            joint = Plane(rot[:, 2], -float(np.median(on_top @ rot[:, 2])))
            joint_top = TopFace.of_face(joint, on_top, frame, cfg)
            if not joint_top.tilted:
                joint = Plane(joint_top.normal, joint_top.offset)
            joint_print = face_region(mask & raw, depth, r0, c0, joint, frame, cfg)
            if len(joint_print) < MIN_FACE_PIXELS:
                joint_print = on_top
            candidates.append(("faces", joint_top, joint_print, rot[:, 0], replace(quality)))
    lowest = lowest_height(frame.plane.height(cloud))
    best = None
    for name, top, footprint, x_hint, quality in candidates:
        if top.height_m <= 0:
            continue
        box = box_top(footprint, top, pixel_m, frame, x_hint)
        support = find_support(obj.id, box.top_corners_uv, lowest, obj.held, frame.scene, cfg)
        record = box_record(obj, box, support.bottom_m, frame, quality, mask_px, visible)
        quality.confidence = box_confidence(cloud, record, frame, cfg)
        # the joint frame ("faces", listed last) uses more of the evidence: it wins ties
        if best is None or quality.confidence >= best[0].fit_quality.confidence:
            best = (record, support, name)
    if best is None:
        quality = candidates[0][-1]
        quality.reason = "object not above the table plane"
        return _with_fit(obj, quality, mask_px, visible)
    record, support, chosen = best
    quality = record.fit_quality
    if chosen == "faces":
        notes.append(f"box axes fitted to {len(faces)} faces")
    if support.note():
        notes.append(support.note())
    if obj.held:
        log.warning(
            "%s: object %d is held by the robot; it is left out of the pick order",
            info.sample_id, obj.id,
        )  # fmt: skip
    flags = box_flags(
        record, obj, support, concave, len(cloud), visible, eroded & raw, r0, c0, frame, cfg
    )
    quality.note = "; ".join(notes)
    if quality.note:
        info.notes[obj.id] = quality.note
    return replace(record, fit_flags=flags)


def _with_fit(obj: ObjectRecord, quality: FitQuality, mask_px: int, visible: float) -> ObjectRecord:
    return replace(
        obj,
        **NO_BOX,
        visible_px=mask_px,
        visibility=visible,
        fit_quality=quality,
    )


def _failed(obj: ObjectRecord, sample: Sample, raw_valid: np.ndarray, reason: str) -> ObjectRecord:
    mask = sample.instances == obj.id
    count = int(mask.sum())
    visible = float((mask & raw_valid).sum() / count) if count else 0.0
    return _with_fit(obj, FitQuality(visible_fraction=visible, reason=reason), count, visible)


def _finish(info: FrameFitInfo, objects: list[ObjectRecord], start: float) -> FrameFitInfo:
    failed = sum(1 for o in objects if o.fit_quality is not None and o.fit_quality.reason)
    info.num_failed = failed
    info.num_fitted = len(objects) - failed
    info.seconds = time.perf_counter() - start
    return info
