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
5. The faces (``_faces``): round by round, the largest plane of the points not yet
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
   (``_joint_axes``: z the top's normal, x a side's, weighted by their points), and the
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
import open3d as o3d
from scipy.spatial.transform import Rotation

from generators.real.errors import RealDataError
from generators.real.fitcheck import depth_agreement
from generators.real.fitconfig import FitConfig
from generators.real.frames import mask_bbox
from generators.real.inpaint import inpaint_depth
from generators.real.plane import (
    Plane,
    backproject,
    fit_table_plane,
    optical_axis_point,
    plane_basis,
    ransac_candidates,
    ray_plane,
    settle_plane,
    table_frame,
    tilt_deg,
)
from generators.real.support import ScenePoints, Support, find_support, lowest_height
from priors.workspace import EE_START_HEIGHT
from schemas.records import (
    FIT_FLAGS,
    HELD,
    LOW_CONFIDENCE,
    NO_BOX,
    FitQuality,
    ObjectRecord,
    Sample,
)

HIGH_PERCENTILE = 98.0
"""Height of an object without a horizontal top face: this percentile of its point heights."""

MIN_FACE_PIXELS = 10
"""Fewest top-face pixels from which a footprint is taken (else the face's RANSAC inliers)."""

FACE_CANDIDATES = 24
"""RANSAC hypotheses (the best by inlier count) settled into candidate faces."""
SAME_BASIN = 0.9
"""A hypothesis whose inliers lie this much inside an already settled face is skipped."""

POINTS_ABOVE_M = 0.01
"""``points_above_box``: a mask point this far above the box's top counts as above it."""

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


@dataclass
class _Frame:
    """Per-frame arrays shared by the object fits."""

    depth: np.ndarray  # (H, W) float32 metres, filled, 0 outside [min, max] depth
    raw_valid: np.ndarray  # (H, W) bool, the sensor's own valid pixels
    instances: np.ndarray  # (H, W) uint16
    k: np.ndarray  # (3, 3)
    plane: Plane
    t_wc: np.ndarray  # (4, 4)
    e1: np.ndarray  # (3,) in-plane axes, camera frame
    e2: np.ndarray
    scene: ScenePoints  # the frame's sensor points, for what lies under each object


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
    frame = _Frame(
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
    objects = cv2.dilate((sample.instances > 0).astype(np.uint8), _disk(cfg.erosion_px + 1)) > 0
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


def _fit_one(obj: ObjectRecord, frame: _Frame, cfg: FitConfig, info: FrameFitInfo) -> ObjectRecord:
    crop = _crop(frame.instances == obj.id, cfg.erosion_px + 2)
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
    eroded = cv2.erode(mask.astype(np.uint8), _disk(cfg.erosion_px)) > 0
    notes = []
    if (eroded & (depth > 0)).sum() < cfg.min_points:
        eroded = mask
        notes.append("mask too thin to erode")
    points = _gated_points(eroded & (depth > 0), r0, c0, frame, cfg)
    if len(points) < cfg.min_points:
        quality = FitQuality(
            visible_fraction=visible,
            num_points=len(points),
            reason="too few points after depth gating",
        )
        return _with_fit(obj, quality, mask_px, visible)
    cloud = _clean_cloud(points, cfg)
    if len(cloud) < cfg.min_points:
        quality = FitQuality(
            visible_fraction=visible,
            num_points=len(cloud),
            reason="too few points after outlier removal",
        )
        return _with_fit(obj, quality, mask_px, visible)
    pixel_m = float(np.median(depth[eroded & (depth > 0)])) / frame.k[0, 0]
    # the cloud comes from the mask eroded by erosion_px: a face is that much wider
    faces, face, concave = _faces(cloud, frame.plane, cfg, (2 * cfg.erosion_px + 1) * pixel_m)
    if face is None:
        top = _Top.level(float(np.percentile(frame.plane.height(cloud), HIGH_PERCENTILE)), frame)
        footprint = _edge_free_footprint(eroded & (depth > 0), depth, r0, c0, frame, cfg, cloud)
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
        top = _Top.of_face(plane, on_face, frame, cfg)
        quality = FitQuality(face.inlier_ratio, plane.residual, visible, len(cloud), "")
        if not top.tilted:  # level: the face is the table-parallel plane at its height
            plane = Plane(top.normal, top.offset)  # (a narrow face's own plane may lean
            on_face = cloud[np.abs(plane.height(cloud)) <= cfg.face_distance_m]  # over an edge)
        footprint = _face_region(mask & raw, depth, r0, c0, plane, frame, cfg)
        if len(footprint) < MIN_FACE_PIXELS:
            footprint = on_face
        candidates = [("face", top, footprint, None, quality)]
        sides = [f for f in faces if f is not face]
        if sides:  # the box frame that fits all its kept faces at once
            rot = _joint_axes(face, sides)
            on_top = cloud[np.abs(face.height(cloud)) <= cfg.face_distance_m]
            joint = Plane(rot[:, 2], -float(np.median(on_top @ rot[:, 2])))
            joint_top = _Top.of_face(joint, on_top, frame, cfg)
            if not joint_top.tilted:
                joint = Plane(joint_top.normal, joint_top.offset)
            joint_print = _face_region(mask & raw, depth, r0, c0, joint, frame, cfg)
            if len(joint_print) < MIN_FACE_PIXELS:
                joint_print = on_top
            candidates.append(("faces", joint_top, joint_print, rot[:, 0], replace(quality)))
    lowest = lowest_height(frame.plane.height(cloud))
    best = None
    for name, top, footprint, x_hint, quality in candidates:
        if top.height_m <= 0:
            continue
        box = _box_geometry(footprint, top, pixel_m, frame, x_hint)
        support = find_support(obj.id, box.top_corners_uv, lowest, obj.held, frame.scene, cfg)
        record = _box_record(obj, box, support.bottom_m, frame, quality, mask_px, visible)
        quality.confidence = _confidence(cloud, record, frame, cfg)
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
    flags = _fit_flags(
        record, obj, support, concave, len(cloud), visible, eroded & raw, r0, c0, frame, cfg
    )
    quality.note = "; ".join(notes)
    if quality.note:
        info.notes[obj.id] = quality.note
    return replace(record, fit_flags=flags)


@dataclass(frozen=True)
class _Top:
    """The top face: normal (3,) unit, camera frame (the table's for a level face);
    offset: its plane's d (n . p + d = 0); height_m: its height above the table where
    level (the highest corner decides for a tilted face)."""

    normal: np.ndarray
    offset: float
    height_m: float
    tilted: bool

    @classmethod
    def level(cls, height: float, frame: _Frame) -> _Top:
        return cls(frame.plane.normal, frame.plane.offset - height, height, False)

    @classmethod
    def of_face(cls, face: Plane, on_face: np.ndarray, frame: _Frame, cfg: FitConfig) -> _Top:
        heights = frame.plane.height(on_face)
        if tilt_deg(face.normal, frame.plane.normal) < cfg.level_max_tilt_deg:
            return cls.level(float(np.median(heights)), frame)
        return cls(face.normal, face.offset, float(np.max(heights)), True)


def _joint_axes(top: Plane, sides: list[Plane]) -> np.ndarray:
    """(3, 3) rotation, camera frame, columns the box's x, y, z: the proper rotation that
    best matches (weighted by inlier share; orthogonal Procrustes) z to the top face's
    normal and x, y to the side faces' normals (the first side is x unless that makes the
    visible faces a left-handed frame)."""
    normals = [top.normal, *[f.normal for f in sides[:2]]]
    weights = [top.inlier_ratio, *[f.inlier_ratio for f in sides[:2]]]
    axes = [2, 0, 1]
    if len(normals) == 3 and np.linalg.det(np.column_stack(normals[1:] + normals[:1])) < 0:
        axes = [2, 1, 0]
    m = sum(w * np.outer(n, np.eye(3)[a]) for n, w, a in zip(normals, weights, axes, strict=False))
    u, _, vt = np.linalg.svd(m)
    fix = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(u @ vt)) or 1.0)])
    return u @ fix @ vt


def _face_width(points: np.ndarray) -> float:
    """Width (m) of a face's (N, 3) points across their minor in-plane axis (2nd-98th percentile)."""
    centred = points - points.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    across = centred @ vt[1]
    return float(np.percentile(across, 98) - np.percentile(across, 2))


def _confidence(cloud: np.ndarray, record: ObjectRecord, frame: _Frame, cfg: FitConfig) -> float:
    """The share of the object's (N, 3) camera-frame ``cloud`` points that the box would
    show the camera: each point's ray enters the box within 2 x ``face_distance_m`` of it
    (``fitcheck.depth_agreement``). A box fitted level over a leaning object hides the
    points under its top; one fitted on a side face misses the rest."""
    if not len(cloud):
        return 0.0
    return float(np.mean(depth_agreement(cloud, record, frame.t_wc, 2 * cfg.face_distance_m)))


@dataclass(frozen=True)
class _BoxGeometry:
    """A box's top face: centre (3,), x axis (3,) and normal (3,), camera frame; length,
    width (m); top_corners_uv: (4, 2) its corners in table coordinates."""

    top_centre: np.ndarray
    x_axis: np.ndarray
    normal: np.ndarray
    length: float
    width: float
    top_corners_uv: np.ndarray
    top_corner_heights: np.ndarray


def _box_geometry(
    footprint: np.ndarray,
    top: _Top,
    pixel_m: float,
    frame: _Frame,
    x_hint: np.ndarray | None = None,
) -> _BoxGeometry:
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
    return _BoxGeometry(
        centre, x_cam, top.normal, length, width, corners_uv, frame.plane.height(corners)
    )


def _edge_free_footprint(
    sel: np.ndarray,
    depth: np.ndarray,
    r0: int,
    c0: int,
    frame: _Frame,
    cfg: FitConfig,
    cloud: np.ndarray,
) -> np.ndarray:
    """(N, 3) footprint points of an object without a top face: the gated ``sel`` pixels
    whose 3 x 3 neighbourhood spans at most ``edge_jump_m`` of depth (mixed-depth pixels
    along silhouette edges stretch a footprint along the view rays); ``cloud`` when too
    few remain."""
    kernel = np.ones((3, 3), np.uint8)
    high = cv2.dilate(depth, kernel)
    low = cv2.erode(np.where(depth > 0, depth, np.float32(1e6)).astype(np.float32), kernel)
    steady = (high - low) <= cfg.edge_jump_m
    points = _gated_points(sel & steady, r0, c0, frame, cfg)
    if len(points) < cfg.min_points:
        return cloud
    kept = _clean_cloud(points, cfg)
    return kept if len(kept) >= cfg.min_points else cloud


def _crop(mask: np.ndarray, pad: int) -> tuple[tuple[int, int], np.ndarray] | None:
    x0, y0, x1, y1 = (int(v) for v in mask_bbox(mask))
    if x1 == 0:
        return None
    h, w = mask.shape
    r0, c0 = max(0, y0 - pad), max(0, x0 - pad)
    r1, c1 = min(h, y1 + pad), min(w, x1 + pad)
    return (r0, c0), mask[r0:r1, c0:c1]


def _gated_points(sel: np.ndarray, r0: int, c0: int, frame: _Frame, cfg: FitConfig) -> np.ndarray:
    """(N, 3) camera points of the selected crop pixels that pass the height and depth gates."""
    points = _crop_points(sel, r0, c0, frame)
    z = points[:, 2]
    keep = (frame.plane.height(points) >= cfg.min_height_m) & (
        np.abs(z - np.median(z)) <= cfg.depth_gate_m
    )
    return points[keep]


def _crop_points(sel: np.ndarray, r0: int, c0: int, frame: _Frame) -> np.ndarray:
    """(N, 3) camera points of the ``sel`` pixels of the crop whose top-left pixel is (r0, c0)."""
    rows, cols = np.nonzero(sel)
    return backproject(frame.depth, frame.k, rows + r0, cols + c0)


def _clean_cloud(points: np.ndarray, cfg: FitConfig) -> np.ndarray:
    """Voxel-downsample and drop statistical outliers: (N, 3) -> (M, 3) camera frame."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud = cloud.voxel_down_sample(cfg.voxel_m)
    if len(cloud.points) > cfg.outlier_neighbors:
        cloud, _ = cloud.remove_statistical_outlier(cfg.outlier_neighbors, cfg.outlier_std_ratio)
    return np.asarray(cloud.points)


def _faces(
    cloud: np.ndarray, table: Plane, cfg: FitConfig, width_pad_m: float = 0.0
) -> tuple[list[Plane], Plane | None, bool]:
    """The object's visible faces, its top face (or None), and whether a flat face was refused.

    Up to ``face_max_planes`` rounds: the largest plane of the points not yet explained
    (``_largest_plane``), kept as a face when it is supported (at least ``min_points``
    inliers; unless it is level, ``face_min_width_m`` wide, holding ``tilt_min_share`` of
    the points, and its normal sure within
    ``face_max_normal_error_deg``, else the search stops; ``width_pad_m`` is added to
    the width measured on the points, the margin lost to the mask's erosion) and within
    ``face_square_deg`` of perpendicular to every face kept before it. Each face's
    ``inlier_ratio`` is its share of the whole cloud. The top is the most upward face
    (faces within ``level_max_tilt_deg`` all count as level: the largest of them)
    tilted at most ``face_max_tilt_deg`` on which almost all points lie at or below it (at
    most ``face_max_above_fraction`` more than 2 x ``face_distance_m`` above): a bowl's
    inside or a slice of a cup's wall fails. A refused face within ``concave_max_tilt_deg``
    of level is a concave inside and the fit falls back to the highest points; after a
    steeper one (a side wall with points above it) the next most upward face is tried.
    """
    faces: list[Plane] = []
    square = math.sin(math.radians(cfg.face_square_deg))
    remaining = cloud
    for attempt in range(cfg.face_max_planes):
        if len(remaining) < cfg.min_points:
            break
        plane, inliers = _largest_plane(remaining, cfg, cfg.seed + attempt)
        count = int(inliers.sum())
        on_plane, remaining = remaining[inliers], remaining[~inliers]
        if count < cfg.min_points:
            break
        if any(abs(float(plane.normal @ f.normal)) > square for f in faces):
            continue
        if tilt_deg(plane.normal, table.normal) >= cfg.level_max_tilt_deg:
            width = _face_width(on_plane) + width_pad_m
            unsure = math.degrees(math.atan(2 * math.sqrt(3) * plane.residual / width))
            if unsure > cfg.face_max_normal_error_deg:
                break  # the largest plane left is this noisy: the smaller ones are no surer
            if width < cfg.face_min_width_m or count < cfg.tilt_min_share * len(cloud):
                continue
        plane.inlier_ratio = count / len(cloud)
        faces.append(plane)
    tilts = [tilt_deg(f.normal, table.normal) for f in faces]
    # most upward first; level faces all count as level, the largest (found first) first
    upward = sorted(
        (t if t >= cfg.level_max_tilt_deg else 0.0, k)
        for k, t in enumerate(tilts)
        if t <= cfg.face_max_tilt_deg
    )
    for tilt, k in upward:
        above = float(np.mean(faces[k].height(cloud) > 2 * cfg.face_distance_m))
        if above <= cfg.face_max_above_fraction:
            return faces, faces[k], False
        if tilt <= cfg.concave_max_tilt_deg:  # a bowl's inside: its walls are no top either
            return faces, None, True
    return faces, None, False


def _largest_plane(points: np.ndarray, cfg: FitConfig, seed: int) -> tuple[Plane, np.ndarray]:
    """The plane of (N, 3) ``points`` with the most inliers after settling, and its inliers.

    Candidates are found and compared on at most ``face_ransac_points`` of the points
    (every k-th, so the subset does not depend on ``seed``); the winner is settled again
    on all of them. The
    ``FACE_CANDIDATES`` best RANSAC hypotheses are each refitted to their own inliers
    until those stop changing (``plane.settle_plane``); the largest settled plane wins
    (ties: the higher plane, then the normal's components). Taking the largest settled
    plane, not the best raw hypothesis, makes the choice depend on the points, not on
    the seed.
    """
    distance = cfg.face_distance_m
    sub = points
    if len(points) > cfg.face_ransac_points:  # every k-th point: the same for every seed
        sub = points[:: math.ceil(len(points) / cfg.face_ransac_points)]
    best: tuple[tuple, Plane, np.ndarray] | None = None
    settled: list[np.ndarray] = []
    for guess in ransac_candidates(sub, distance, cfg.face_ransac_iters, seed, FACE_CANDIDATES):
        inliers = np.abs(guess.height(sub)) <= distance
        need = SAME_BASIN * inliers.sum()
        if any((inliers & done).sum() >= need for done in settled):
            continue  # it would settle where an earlier hypothesis did
        plane, inliers = settle_plane(sub, guess, inliers, distance)
        settled.append(inliers)
        key = (-int(inliers.sum()), round(plane.offset, 4), *np.round(-plane.normal, 3).tolist())
        if best is None or key < best[0]:
            best = (key, plane, inliers)
    if best is None:  # fewer than 3 points
        return Plane(np.array([0.0, 0.0, -1.0]), 0.0), np.zeros(len(points), dtype=bool)
    if sub is points:
        return best[1], best[2]
    plane = best[1]
    return settle_plane(points, plane, np.abs(plane.height(points)) <= distance, distance)


def _face_region(
    mask: np.ndarray,
    depth: np.ndarray,
    r0: int,
    c0: int,
    face: Plane,
    frame: _Frame,
    cfg: FitConfig,
) -> np.ndarray:
    """(N, 3) camera points of the top face: on its plane, inside the mask, largest connected part."""
    sel = mask & (depth > 0)
    rows, cols = np.nonzero(sel)
    points = _crop_points(sel, r0, c0, frame)
    on = np.abs(face.height(points)) <= cfg.face_distance_m
    image = np.zeros(mask.shape, np.uint8)
    image[rows[on], cols[on]] = 1
    count, comps, stats, _ = cv2.connectedComponentsWithStats(image, connectivity=8)
    if count <= 1:
        return points[:0]
    largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return points[on & (comps[rows, cols] == largest)]


def _box_record(
    obj: ObjectRecord,
    box: _BoxGeometry,
    bottom_m: float,
    frame: _Frame,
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


def _fit_flags(
    record: ObjectRecord,
    obj: ObjectRecord,
    support: Support,
    concave: bool,
    num_points: int,
    visible: float,
    sensor: np.ndarray,
    r0: int,
    c0: int,
    frame: _Frame,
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
    heights = frame.plane.height(_crop_points(sensor, r0, c0, frame))
    top = _top_height(record, frame)
    if heights.size and float(np.mean(heights > top + POINTS_ABOVE_M)) > cfg.points_above_fraction:
        flags.add("points_above_box")
    if not cfg.min_plausible_height_m <= record.extent[2] <= cfg.max_plausible_height_m:
        flags.add("implausible_height")
    if record.fit_quality.confidence < cfg.confidence_floor:
        flags.add(LOW_CONFIDENCE)
    return tuple(f for f in FIT_FLAGS if f in flags)


def _top_height(record: ObjectRecord, frame: _Frame) -> float:
    """Height (m) above the table of the box's highest corner."""
    rot = Rotation.from_quat(record.quat_world).as_matrix()
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    corners = np.asarray(record.center_world) + (signs * 0.5 * np.asarray(record.extent)) @ rot.T
    t_cw = np.linalg.inv(frame.t_wc)
    return float(frame.plane.height(corners @ t_cw[:3, :3].T + t_cw[:3, 3]).max())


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


def _disk(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
