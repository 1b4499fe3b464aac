"""The surface pick: the pick point and approach normal read from the depth image.

An image policy believes in a box; the cup aims at that box's most upward face
(``approach.pick_face``). Under ``PickConfig.refine = "surface"`` the aim is instead
taken from the surface the cup will touch, as real suction systems take it from the
point cloud (``refine_face``):

1. **Point.** The believed face centre is projected into the observation's depth image
   (camera intrinsics and ``cam_to_world``); the median of the valid depths in a
   ``CENTRE_PX``-wide square about that pixel (only the target's pixels when the policy
   has its mask) is taken along the believed centre's line of sight: the sensed point.
2. **Normal.** A least-squares plane (SVD) is fitted to the sensed points within a disc
   of the sealing ring's radius (the mounted cup's ``Cup.seal_radius``, in pixels at the sensed
   depth) about the pixel; its normal, turned towards the camera, is the approach
   normal. The window stays the ring's size: a wider one straddles edges and makes the
   normal worse. The points are the target's pixels when the policy has a mask
   (``fit:*``); otherwise (the vision model predicts no mask) the depth's continuity
   decides: points whose depth differs from the sensed one by more than the ring's
   radius x tan(the reach limit) + ``DEPTH_GAP_M`` are dropped. One trimming pass drops
   the points farther than ``TRIM_M`` (or 2.5 x the median residual) from the plane and
   fits again.
3. **Fallback.** With fewer than ``MIN_POINTS`` valid points (or none at the centre, or
   the face centre outside the image) the believed face is kept and the reason logged.

The cup's pre-pick standoff, its cover rays and its travel then follow from the refined
point and normal (``approach.plan_approach``). No random draws: the same depth gives the
same aim. Privileged policies never refine (they aim at the true box at planning time).

A policy spec may carry its own setting as a suffix, ``fit:sph+surface`` or
``fit:sph+none`` (``split_refine``), so one run can hold both rows.

Frames: world z up, metres; camera OpenCV (x right, y down, z forward); depth is z-depth
along the optical axis (``generators.sim.render.Frame``), 0 where nothing was seen.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from labelkit.picking.config import REFINES

CENTRE_PX = 5
"""Side (pixels) of the square whose median depth is the sensed pick point (5 x 5)."""

MIN_CENTRE = 3
"""Fewest valid depths in that square for a sensed point."""

MIN_POINTS = 6
"""Fewest sensed points in the ring's window for a plane fit (else the believed face)."""

MIN_WINDOW_PX = 1.0
"""The window's radius (pixels) is at least this (3 x 3 at a low resolution)."""

DEPTH_GAP_M = 0.004
"""Without a mask, a point is the same surface when its depth is within the ring's
radius x tan(reach limit) + this (m) of the sensed depth (a few mm of sensor noise)."""

TRIM_M = 0.002
"""The trimming pass drops points farther (m) than max(this, 2.5 x median residual)."""

SURFACE = "surface"
BELIEVED = "believed"


@dataclass(frozen=True)
class SurfaceView:
    """What the robot sensed at planning time, for one target.

    depth: (H, W) float32 m z-depth (0 or non-finite: no return). intrinsics: (3, 3)
    float64 pixels. cam_to_world: (4, 4) float64 T_wc. mask: (H, W) bool, the target's
    pixels (the policy's detection mask), or None when the policy has none.
    """

    depth: np.ndarray
    intrinsics: np.ndarray
    cam_to_world: np.ndarray
    mask: np.ndarray | None = None


@dataclass(frozen=True)
class Refinement:
    """The aim of one attempt under the surface pick, and the believed one it replaced.

    point, normal: (3,) m / unit, world, what the cup aims at (the believed ones on a
    fallback). believed_point, believed_normal: the believed face's centre and outward
    normal. source: ``surface`` or ``believed`` (a fallback, ``reason`` says why).
    points: sensed points the plane was fitted to (after trimming; 0 on a fallback).
    """

    point: np.ndarray
    normal: np.ndarray
    believed_point: np.ndarray
    believed_normal: np.ndarray
    source: str
    reason: str = ""
    points: int = 0

    @property
    def shift_cm(self) -> float:
        """Distance (cm) from the believed point to the aimed one."""
        return 100.0 * float(np.linalg.norm(self.point - self.believed_point))

    @property
    def turn_deg(self) -> float:
        """Angle (degrees) between the believed normal and the aimed one."""
        cos = float(np.dot(self.normal, self.believed_normal))
        return math.degrees(math.acos(max(-1.0, min(1.0, cos))))

    def to_json(self) -> dict:
        """The attempt record's ``refine`` fields (plain floats, lists)."""
        return {
            "refine_source": self.source,
            "refine_reason": self.reason,
            "refine_points": self.points,
            "refine_shift_cm": self.shift_cm,
            "refine_turn_deg": self.turn_deg,
            "refined_point": [float(x) for x in self.point],
            "refined_normal": [float(x) for x in self.normal],
            "believed_point": [float(x) for x in self.believed_point],
            "believed_normal": [float(x) for x in self.believed_normal],
        }


def split_refine(spec: str) -> tuple[str, str | None]:
    """A policy spec -> (the spec without its refine suffix, the suffix's setting or None).

    ``fit:sph+surface`` -> (``fit:sph``, ``surface``); ``fit:sph`` -> (``fit:sph``, None).
    Only a trailing ``+`` followed by one of ``REFINES`` is a suffix."""
    base, sep, tail = spec.rpartition("+")
    if sep and base and tail in REFINES:
        return base, tail
    return spec, None


def refine_face(
    view: SurfaceView,
    point: np.ndarray,
    normal: np.ndarray,
    seal_radius: float,
    max_tilt_deg: float,
) -> Refinement:
    """The sensed pick point and normal about the believed face centre ``point`` (3,) m
    world (its outward normal ``normal``); steps 1-3 of the module docs. ``seal_radius``
    (m) sizes the plane's window; ``max_tilt_deg`` (the reach limit) bounds the depth
    continuity test without a mask."""
    point = np.asarray(point, dtype=np.float64)
    normal = np.asarray(normal, dtype=np.float64)

    def fallback(reason: str) -> Refinement:
        return Refinement(point, normal, point, normal, BELIEVED, reason)

    depth = np.asarray(view.depth, dtype=np.float64)
    k = np.asarray(view.intrinsics, dtype=np.float64)
    rot, origin = view.cam_to_world[:3, :3], view.cam_to_world[:3, 3]
    cam = rot.T @ (point - origin)  # (3,) m, camera
    if not cam[2] > 0:
        return fallback("behind the camera")
    u, v = (k @ (cam / cam[2]))[:2]
    h, w = depth.shape
    col, row = int(math.floor(u)), int(math.floor(v))  # pixel (u, v) covers [u, u + 1)
    if not (0 <= col < w and 0 <= row < h):
        return fallback("outside the image")
    valid = np.isfinite(depth) & (depth > 0)
    if view.mask is not None:
        valid &= np.asarray(view.mask, dtype=bool)
    half = CENTRE_PX // 2
    rows, cols = _window(row, col, half, math.hypot(half, half), h, w)  # the full square
    centre = depth[rows, cols][valid[rows, cols]]
    if centre.size < MIN_CENTRE:
        return fallback(f"{centre.size} depths at the face centre")
    d0 = float(np.median(centre))
    ray = np.linalg.solve(k, np.array([u, v, 1.0]))  # the believed centre's ray, z = 1
    sensed_cam = ray * d0
    radius_px = max(MIN_WINDOW_PX, seal_radius * k[1, 1] / d0)
    rows, cols = _window(row, col, math.ceil(radius_px), radius_px, h, w)
    keep = valid[rows, cols]
    if view.mask is None:
        gap = seal_radius * math.tan(math.radians(max_tilt_deg)) + DEPTH_GAP_M
        keep &= np.abs(depth[rows, cols] - d0) <= gap
    rows, cols = rows[keep], cols[keep]
    if rows.size < MIN_POINTS:
        return fallback(f"{rows.size} points in the ring's window")
    pts = _backproject(depth, k, rows, cols)  # (N, 3) m, camera
    fitted = _plane(pts)
    if fitted is None:
        return fallback("degenerate window")
    n_cam, c = fitted
    res = np.abs((pts - c) @ n_cam)
    inliers = res <= max(TRIM_M, 2.5 * float(np.median(res)))
    if MIN_POINTS <= inliers.sum() < len(pts):
        again = _plane(pts[inliers])
        if again is not None:
            (n_cam, c), pts = again, pts[inliers]
    if float(np.dot(n_cam, -sensed_cam)) < 0:  # towards the camera
        n_cam = -n_cam
    return Refinement(
        rot @ sensed_cam + origin, rot @ n_cam, point, normal, SURFACE, points=len(pts)
    )


def _window(
    row: int, col: int, half: int, radius: float, h: int, w: int
) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) int arrays of the pixels within ``radius`` px of (row, col) in a
    square of half-side ``half``, clipped to the (h, w) image."""
    dr, dc = np.mgrid[-half : half + 1, -half : half + 1]
    inside = dr**2 + dc**2 <= radius**2
    rows, cols = (dr[inside] + row), (dc[inside] + col)
    ok = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    return rows[ok], cols[ok]


def _backproject(depth: np.ndarray, k: np.ndarray, rows: np.ndarray, cols: np.ndarray):
    """Pixels (rows, cols) -> (N, 3) camera-frame points (m), through pixel centres."""
    uv1 = np.stack([cols + 0.5, rows + 0.5, np.ones(len(rows))], axis=0)
    rays = np.linalg.solve(k, uv1).T  # (N, 3), z = 1
    return rays * depth[rows, cols][:, None]


def _plane(points: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Least-squares plane of (N, 3) points: (unit normal (3,), centroid (3,)); None
    when the points span no plane (collinear or coincident)."""
    c = points.mean(axis=0)
    _, s, vt = np.linalg.svd(points - c, full_matrices=False)
    if len(s) < 3 or s[1] <= 1e-6:
        return None
    return vt[2], c
