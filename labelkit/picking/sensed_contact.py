"""``best_seal`` for an image policy: the contact point chosen on the depth image.

A policy that names its object scores its candidate contact points on the true shape
(``contact.aim_point``). An image policy knows only what it sensed, so under
``PickConfig.point = "best_seal"`` a detection's contact point is scored on the plan's
depth image instead (``sensed_aim``), by the tests the attempt's seal will run, read off
the sensed points:

1. **Candidates**: a grid on the believed pick face's plane (``contact.face_frame``) at
   ``GRID_STEP_M`` spacing (coarser along a long side: at most ``MAX_SIDE`` per side and
   ``MAX_CANDIDATES`` in all). With
   the target's mask (``fit:*``) the grid covers the face and a margin of the sealing
   line's radius past each edge: the believed box may be a few millimetres off, and the
   mask says where the target is. Without a mask (the vision model predicts none) the grid
   covers the face and ``SEGMENT_MARGIN_M`` more past its edges, and the face is the
   one sensed about the believed centre (``face_segment``): the pixels on the plane the
   surface pick reads there (``surface.refine_face``), grown from its pixel; the grid
   lies on that plane and the approach axis is its normal. Where the surface cannot be
   read, the grid stays on the believed face and the depth's continuity alone marks the
   target.
2. **A seal on the sensed surface**: the candidate and each point of the mounted cup's
   sealing line about it (``seal_rays`` of them, as in ``seal.seal_failure``) are
   projected into the depth image. Each pixel must hold a return (and, with a mask, be the
   target's); the sensed points, on those pixels' lines of sight at their depths, must lie
   within the cup's stroke of the highest of them along the approach axis (the bellows
   close on them). That highest point is the first contact; it must lie within
   ``HEIGHT_TOL_M`` of the believed face along the axis, or the cup would meet another
   surface than the one the policy believes in.
3. **Nothing under the lip meets the cup first**: no sensed point under the lip's outer
   ring (``contact.LIP_RAYS`` points) may lie more than ``LIP_TOL_M`` above the first
   contact, unless (with a mask) it is the target's own, which then is the first contact
   and must keep the sealing line within the stroke (a neighbour there is
   ``contact_other``).
4. **The choice**: among the candidates that pass and lie at least one pixel (the
   image's footprint at the face's depth; less when no candidate does, then the farthest)
   on the grid from any that fails or from the grid's border, so that a pixel's error of
   the image keeps the sealing line on the face, the one nearest the believed box's
   centre across the axis (the centre of mass's proxy for a detection: the least peeling
   moment), then nearest the face centre. The point aimed at is that candidate at its
   first contact's height along the axis, so the approach starts its travel from the
   sensed surface.

No candidate passes: None, and the attempt aims at the face centre (as the privileged
``best_seal`` does). Deterministic: the same depth gives the same point. Frames: world z
up, metres; camera OpenCV, depth z-depth along the optical axis (``surface.SurfaceView``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import distance_transform_edt, label

from labelkit.picking.catalogue import Cup
from labelkit.picking.config import PickConfig
from labelkit.picking.contact import LIP_RAYS, face_frame
from labelkit.picking.geometry import disc_offsets
from labelkit.picking.surface import SURFACE, SurfaceView, refine_face
from labelkit.picking.targets import Target

GRID_STEP_M = 0.001
"""Candidate spacing (m) on the face: under half a pixel on the table at 352 x 256
(2.6 mm a pixel), so the grid resolves where the image puts the face's edges."""

MAX_SIDE = 81
"""Most candidates along each side of the grid; a longer side gets a coarser step."""

MAX_CANDIDATES = 2500
"""Most candidates in all: the step of the side with more points grows first (a narrow
side, where a millimetre decides whether the sealing line fits, keeps its fine step)."""

HEIGHT_TOL_M = 0.03
"""The first contact lies within this (m) of the believed face along the axis (the
approach travels 3 cm past the believed face before it is ``missed``)."""

SEGMENT_PLANE_M = 0.003
"""Without a mask: a pixel is the face's when its sensed point lies within this (m) of
the plane sensed at the believed centre (a few millimetres of sensor noise)."""

SEGMENT_WINDOW_M = 0.12
"""...and within this (m, a square's half side) of that centre in the image."""

SEGMENT_MARGIN_M = 0.03
"""Without a mask the grid reaches this far (m) past the believed face's edges beyond
the sealing line's radius: a vision model's believed box may be centimetres off, and the
sensed face says where the face is."""

LIP_TOL_M = 0.002
"""A sensed point under the lip higher than this (m) above the first contact meets the
cup first (a few millimetres of sensor noise)."""


@dataclass(frozen=True)
class SensedContact:
    """The contact point chosen on the depth image.

    point: (3,) m world, aimed at. clearance: m, its distance on the grid to the nearest
    candidate that fails (or to the grid's border). candidates, passing: how many were
    scored and how many passed.
    """

    point: np.ndarray
    clearance: float
    candidates: int
    passing: int


def sensed_aim(
    view: SurfaceView, target: Target, cup: Cup, cfg: PickConfig
) -> SensedContact | None:
    """The contact point on ``target``'s believed face that seals with ``cup`` on the
    sensed surface (module docs, 1-4), or None when no candidate does."""
    centre, normal, u, v = face_frame(target)
    margin = cup.seal_radius if view.mask is not None else 0.0
    if view.mask is None:
        segment = face_segment(view, centre, normal, cup.seal_radius, cfg.max_approach_tilt_deg)
        if segment is not None:
            mask, centre, normal = segment
            view = dataclasses.replace(view, mask=mask)
            u, v = (a - np.dot(a, normal) * normal for a in (u, v))  # onto the sensed plane
            margin = cup.seal_radius + SEGMENT_MARGIN_M
    axis = normal if cfg.approach == "normal" else np.array([0.0, 0.0, 1.0])
    grid, step = _grid(centre, u, v, margin)  # (A, B, 3)
    shape = grid.shape[:2]
    points = grid.reshape(-1, 3)
    ring = disc_offsets(axis, cup.seal_radius, cfg.seal_rays)  # centre first, then the line
    lip = disc_offsets(axis, cup.lip_radius, LIP_RAYS)[1:]
    probes = points[:, None, :] + np.concatenate([ring, lip])[None]  # (N, 1 + R + L, 3)
    sensed, valid, on_target = _sense(view, probes.reshape(-1, 3))
    n, width = len(points), probes.shape[1]
    height = (sensed.reshape(n, width, 3) - points[:, None, :]) @ axis  # (N, P) m
    valid, on_target = valid.reshape(n, width), on_target.reshape(n, width)
    seal = slice(0, 1 + cfg.seal_rays)
    under_lip = slice(1 + cfg.seal_rays, None)
    ok = np.all(valid[:, seal] & on_target[:, seal], axis=1)
    ring_h = np.where(valid[:, seal], height[:, seal], np.nan)
    top = np.nanmax(np.where(ok[:, None], ring_h, 0.0), axis=1)
    lip_h = np.where(valid[:, under_lip], height[:, under_lip], -np.inf)
    high = lip_h > top[:, None] + LIP_TOL_M
    if view.mask is None:
        ok &= ~np.any(high, axis=1)
    else:
        ok &= ~np.any(high & ~on_target[:, under_lip], axis=1)
        own = np.where(on_target[:, under_lip], lip_h, -np.inf).max(axis=1)
        top = np.maximum(top, own)
    low = np.nanmin(np.where(ok[:, None], ring_h, 0.0), axis=1)
    ok &= (top - low <= cup.stroke) & (np.abs(top) <= HEIGHT_TOL_M)
    passing = ok.reshape(shape)
    if not passing.any():
        return None
    clearance = distance_transform_edt(np.pad(passing, 1), sampling=step)[1:-1, 1:-1].ravel()
    goal = min(float(clearance.max()), _pixel_m(view, centre))
    com = np.asarray(target.center, dtype=np.float64)
    across = (points - com) - np.outer((points - com) @ axis, axis)
    off_com = np.linalg.norm(across, axis=1)
    off_centre = np.linalg.norm(points - centre, axis=1)
    key = np.where(clearance >= goal - 1e-9, off_com, np.inf)
    best = int(np.lexsort((off_centre, key))[0])
    point = points[best] + axis * top[best]
    return SensedContact(point, float(clearance[best]), n, int(passing.sum()))


def face_segment(
    view: SurfaceView, centre: np.ndarray, normal: np.ndarray, seal_radius: float,
    max_tilt_deg: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:  # fmt: skip
    """A detection without a mask: (the sensed face's pixels (H, W) bool, a point (3,) m
    and unit normal (3,) of its plane, world) about the believed face centre ``centre``
    (outward ``normal``), or None when the surface there cannot be read.

    The plane is the surface pick's at that centre (``surface.refine_face``); the face
    is the 4-connected set of pixels, within ``SEGMENT_WINDOW_M`` of the centre, whose
    sensed points lie within ``SEGMENT_PLANE_M`` of that plane, grown from the centre's
    pixel. A neighbour coplanar with the face and touching it is not told apart."""
    refined = refine_face(view, centre, normal, seal_radius, max_tilt_deg)
    if refined.source != SURFACE:
        return None
    k = np.asarray(view.intrinsics, dtype=np.float64)
    rot, origin = view.cam_to_world[:3, :3], view.cam_to_world[:3, 3]
    cam = rot.T @ (refined.point - origin)
    col, row = (int(np.floor(x)) for x in (k @ (cam / cam[2]))[:2])
    depth = np.asarray(view.depth, dtype=np.float64)
    h, w = depth.shape
    half = int(np.ceil(SEGMENT_WINDOW_M * k[0, 0] / cam[2]))
    r0, r1 = max(0, row - half), min(h, row + half + 1)
    c0, c1 = max(0, col - half), min(w, col + half + 1)
    rows, cols = np.mgrid[r0:r1, c0:c1]
    d = depth[r0:r1, c0:c1]
    valid = np.isfinite(d) & (d > 0)
    uv1 = np.stack([cols + 0.5, rows + 0.5, np.ones_like(d)], axis=-1)
    pts = (uv1 @ np.linalg.inv(k).T) * np.where(valid, d, 0.0)[..., None] @ rot.T + origin
    on = valid & (np.abs((pts - refined.point) @ refined.normal) <= SEGMENT_PLANE_M)
    labels, _ = label(on)
    seed = labels[row - r0, col - c0] if (r0 <= row < r1 and c0 <= col < c1) else 0
    if seed == 0:
        return None
    mask = np.zeros((h, w), dtype=bool)
    mask[r0:r1, c0:c1] = labels == seed
    return mask, refined.point, refined.normal


def _grid(centre: np.ndarray, u: np.ndarray, v: np.ndarray, margin: float):
    """((A, B, 3) candidate points on the face's plane, (step along u, step along v) m):
    the face of half sides ``u``, ``v`` (3,) m plus ``margin`` past each edge, at most
    ``MAX_SIDE`` points a side and ``MAX_CANDIDATES`` in all (the side with more points
    coarsened first)."""
    halves = [float(np.linalg.norm(a)) + margin for a in (u, v)]
    steps = [max(GRID_STEP_M, 2.0 * h / (MAX_SIDE - 1)) for h in halves]

    def counts() -> list[int]:
        return [int(np.floor(h / s + 1e-9)) for h, s in zip(halves, steps, strict=True)]

    while (2 * counts()[0] + 1) * (2 * counts()[1] + 1) > MAX_CANDIDATES:
        side = int(np.argmax(counts()))
        steps[side] *= 1.1
    axes = [np.arange(-c, c + 1) * s for c, s in zip(counts(), steps, strict=True)]
    units = [a / max(float(np.linalg.norm(a)), 1e-12) for a in (u, v)]
    a, b = np.meshgrid(axes[0], axes[1], indexing="ij")
    return centre + a[..., None] * units[0] + b[..., None] * units[1], tuple(steps)


def _pixel_m(view: SurfaceView, point: np.ndarray) -> float:
    """m: one pixel's footprint at ``point``'s depth (3,) m world."""
    rot, origin = view.cam_to_world[:3, :3], view.cam_to_world[:3, 3]
    depth = float((rot.T @ (point - origin))[2])
    return abs(depth) / float(view.intrinsics[0, 0])


def _sense(view: SurfaceView, world_points: np.ndarray):
    """For (M, 3) world points: (the sensed points on their lines of sight at their
    pixels' depths (M, 3) m world, whether the pixel holds a return, whether it is the
    target's: the mask's, or every return without a mask)."""
    k = np.asarray(view.intrinsics, dtype=np.float64)
    rot, origin = view.cam_to_world[:3, :3], view.cam_to_world[:3, 3]
    cam = (world_points - origin) @ rot  # (M, 3) camera
    depth = np.asarray(view.depth, dtype=np.float64)
    h, w = depth.shape
    z = cam[:, 2]
    ahead = z > 1e-6
    uv = (cam[:, :2] / np.where(ahead, z, 1.0)[:, None]) * np.diag(k)[:2] + k[:2, 2]
    col, row = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
    inside = ahead & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    col, row = np.where(inside, col, 0), np.where(inside, row, 0)
    d = depth[row, col]
    valid = inside & np.isfinite(d) & (d > 0)
    d = np.where(valid, d, 1.0)
    sensed_cam = cam / np.where(ahead, z, 1.0)[:, None] * d[:, None]
    on_target = valid if view.mask is None else valid & np.asarray(view.mask, bool)[row, col]
    return sensed_cam @ rot.T + origin, valid, on_target
