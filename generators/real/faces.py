"""The visible faces of one object's point cloud: planes found round by round.

``find_faces`` is step 5 of ``generators.real.boxfit``'s outline: the largest plane of
the points not yet explained (``largest_plane``: the largest of the best RANSAC
hypotheses once each is settled on its own inliers), kept when supported and square to
the faces before it; the top is the most upward face on which almost all points lie at
or below it. ``joint_axes`` is the box frame that fits the top and its side faces at
once. Points are (N, 3) float64, metres, camera frame.
"""

from __future__ import annotations

import math

import numpy as np

from generators.real.fitconfig import FitConfig
from generators.real.plane import Plane, ransac_candidates, settle_plane, tilt_deg

FACE_CANDIDATES = 24
"""RANSAC hypotheses (the best by inlier count) settled into candidate faces."""
SAME_BASIN = 0.9
"""A hypothesis whose inliers lie this much inside an already settled face is skipped."""


def joint_axes(top: Plane, sides: list[Plane]) -> np.ndarray:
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


def face_width(points: np.ndarray) -> float:
    """Width (m) of a face's (N, 3) points across their minor in-plane axis (2nd-98th percentile)."""
    centred = points - points.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    across = centred @ vt[1]
    return float(np.percentile(across, 98) - np.percentile(across, 2))


def find_faces(
    cloud: np.ndarray, table: Plane, cfg: FitConfig, width_pad_m: float = 0.0
) -> tuple[list[Plane], Plane | None, bool]:
    """The object's visible faces, its top face (or None), and whether a flat face was refused.

    Up to ``face_max_planes`` rounds: the largest plane of the points not yet explained
    (``largest_plane``), kept as a face when it is supported (at least ``min_points``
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
        plane, inliers = largest_plane(remaining, cfg, cfg.seed + attempt)
        count = int(inliers.sum())
        on_plane, remaining = remaining[inliers], remaining[~inliers]
        if count < cfg.min_points:
            break
        if any(abs(float(plane.normal @ f.normal)) > square for f in faces):
            continue
        if tilt_deg(plane.normal, table.normal) >= cfg.level_max_tilt_deg:
            width = face_width(on_plane) + width_pad_m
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


def largest_plane(points: np.ndarray, cfg: FitConfig, seed: int) -> tuple[Plane, np.ndarray]:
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
