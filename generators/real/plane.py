"""Back-projection, the table plane by RANSAC, and the table frame.

Planes are ``n . p + d = 0`` in the camera frame (OpenCV axes, metres) with the unit
normal ``n`` pointing to the side the camera is on (up, for a table seen from above),
so ``n . p + d`` is a point's height above the plane.

RANSAC is our own, vectorised in numpy and driven by a ``np.random.Generator`` from
the config's seed. open3d's ``segment_plane`` was the first choice, but its result
varies from call to call on the same points even after ``open3d.utility.random.seed``
(measured with open3d 0.20: 2 different planes in 30 identical calls), and annotate
shards must be byte-identical for identical inputs. Hypotheses are scored on a fixed
random subset of at most ``SCORE_POINTS`` points (the best one is then re-scored and
refined by least squares on every point), which keeps a 1408 x 1024 table fit cheap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

RANSAC_SAMPLE = 3
"""Points per RANSAC hypothesis of a plane."""

SETTLE_STEPS = 5
"""Least-squares refits of a RANSAC plane to its own inliers (``settle_plane``)."""

SCORE_POINTS = 20_000
"""Points a hypothesis is scored on (a fixed random subset when there are more)."""


@dataclass
class Plane:
    """normal: (3,) unit, camera frame, towards the camera. offset: d of n . p + d = 0 (metres).

    inlier_ratio: inliers / points it was fitted to; residual: RMS inlier distance (m).
    """

    normal: np.ndarray
    offset: float
    inlier_ratio: float = 0.0
    residual: float = 0.0
    num_points: int = 0

    def height(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points -> (N,) signed heights above the plane, metres."""
        return points @ self.normal + self.offset


def backproject(depth: np.ndarray, k: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Pixels (rows, cols) of (H, W) float metres ``depth`` -> (N, 3) float64 camera-frame points.

    Pixel (u, v) = (col, row) with centres at integer coordinates; x = (u - cx) z / fx.
    """
    z = depth[rows, cols].astype(np.float64)
    x = (cols - k[0, 2] - k[0, 1] * (rows - k[1, 2]) / k[1, 1]) * z / k[0, 0]
    y = (rows - k[1, 2]) * z / k[1, 1]
    return np.stack([x, y, z], axis=1)


def ransac_plane(
    points: np.ndarray, distance: float, iterations: int, seed: int
) -> tuple[Plane, np.ndarray]:
    """RANSAC plane of (N, 3) points, refined by least squares; deterministic in ``seed``.

    Returns the plane (normal towards the camera at the origin) and the (N,) bool inliers.
    """
    normal, offset = _best_hypothesis(points, distance, iterations, np.random.default_rng(seed))
    plane = _oriented(normal, offset)
    plane, inliers = settle_plane(points, plane, np.abs(plane.height(points)) <= distance, distance)
    plane.inlier_ratio = float(inliers.mean()) if len(points) else 0.0
    return plane, inliers


def settle_plane(
    points: np.ndarray, plane: Plane, inliers: np.ndarray, distance: float
) -> tuple[Plane, np.ndarray]:
    """Refit ``plane`` to its (N,) ``inliers`` among (N, 3) ``points`` by least squares
    until the inlier set stops changing (at most ``SETTLE_STEPS`` refits): the plane then
    depends on the points, hardly on which RANSAC hypothesis found it. Sets
    ``residual`` and ``num_points``; returns the plane and its inliers."""
    for _ in range(SETTLE_STEPS):
        if inliers.sum() < RANSAC_SAMPLE:
            break
        plane = refine_plane(points[inliers], plane)
        again = np.abs(plane.height(points)) <= distance
        if np.array_equal(again, inliers):
            break
        inliers = again
    heights = plane.height(points[inliers])
    plane.residual = float(np.sqrt(np.mean(heights**2))) if inliers.any() else math.nan
    plane.num_points = int(inliers.sum())
    return plane, inliers


def _best_hypothesis(
    points: np.ndarray, distance: float, iterations: int, rng: np.random.Generator
) -> tuple[np.ndarray, float]:
    """The (unit normal, offset) of the sampled 3-point plane with the most inliers."""
    n = len(points)
    if n < RANSAC_SAMPLE:
        raise ValueError(f"RANSAC needs at least {RANSAC_SAMPLE} points, got {n}")
    score = points if n <= SCORE_POINTS else points[rng.choice(n, SCORE_POINTS, replace=False)]
    idx = rng.integers(0, n, size=(max(1, iterations), RANSAC_SAMPLE))
    p0, p1, p2 = points[idx[:, 0]], points[idx[:, 1]], points[idx[:, 2]]
    normals = np.cross(p1 - p0, p2 - p0)  # (I, 3)
    norms = np.linalg.norm(normals, axis=1)
    ok = norms > 1e-12
    if not ok.any():
        return np.array([0.0, 0.0, -1.0]), float(points[:, 2].mean())
    normals = normals[ok] / norms[ok, None]
    offsets = -np.einsum("ij,ij->i", normals, p0[ok])
    counts = np.zeros(len(normals), dtype=np.int64)
    for start in range(0, len(normals), 256):  # (S, 256) blocks bound the memory
        block = slice(start, start + 256)
        heights = score @ normals[block].T + offsets[block]
        counts[block] = (np.abs(heights) <= distance).sum(axis=0)
    best = int(np.argmax(counts))  # first maximum: ties resolve the same way every time
    return normals[best], float(offsets[best])


def ransac_candidates(
    points: np.ndarray, distance: float, iterations: int, seed: int, top: int
) -> list[Plane]:
    """The ``top`` sampled 3-point planes of (N, 3) points with the most inliers, best
    first, oriented towards the camera (unrefined; deterministic in ``seed``)."""
    n = len(points)
    if n < RANSAC_SAMPLE:
        return []
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(max(1, iterations), RANSAC_SAMPLE))
    p0, p1, p2 = points[idx[:, 0]], points[idx[:, 1]], points[idx[:, 2]]
    normals = np.cross(p1 - p0, p2 - p0)  # (I, 3)
    norms = np.linalg.norm(normals, axis=1)
    ok = norms > 1e-12
    normals = normals[ok] / norms[ok, None]
    offsets = -np.einsum("ij,ij->i", normals, p0[ok])
    counts = np.zeros(len(normals), dtype=np.int64)
    for start in range(0, len(normals), 256):  # (N, 256) blocks bound the memory
        block = slice(start, start + 256)
        counts[block] = (np.abs(points @ normals[block].T + offsets[block]) <= distance).sum(0)
    best = np.argsort(-counts, kind="stable")[:top]
    return [_oriented(normals[i], float(offsets[i])) for i in best]


def refine_plane(points: np.ndarray, guess: Plane) -> Plane:
    """Least-squares plane (SVD) of (N, 3) inlier points, oriented like ``guess``."""
    centre = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - centre, full_matrices=False)
    normal = vt[2] if vt[2] @ guess.normal >= 0 else -vt[2]
    return Plane(normal=normal, offset=float(-normal @ centre))


def fit_table_plane(
    points: np.ndarray,
    distance: float,
    iterations: int,
    max_planes: int,
    up_cam: np.ndarray | None,
    max_tilt_deg: float,
    seed: int,
) -> Plane | None:
    """The table: the largest RANSAC plane of (N, 3) camera-frame points.

    With ``up_cam`` (world +z in the camera frame, from a recorded pose), planes tilted
    more than ``max_tilt_deg`` from it (walls, object faces) are set aside and the next
    largest plane is tried, up to ``max_planes``. Returns None when none qualifies.
    """
    remaining = points
    total = len(points)
    for attempt in range(max_planes):
        if len(remaining) < max(RANSAC_SAMPLE, total // 100):
            return None
        plane, inliers = ransac_plane(remaining, distance, iterations, seed + attempt)
        if up_cam is None or tilt_deg(plane.normal, up_cam) <= max_tilt_deg:
            plane.inlier_ratio = plane.num_points / total
            return plane
        remaining = remaining[~inliers]
    return None


def tilt_deg(normal: np.ndarray, up: np.ndarray) -> float:
    """Angle in degrees between unit vectors ``normal`` and ``up``."""
    return float(np.degrees(np.arccos(np.clip(normal @ up / np.linalg.norm(up), -1.0, 1.0))))


def plane_basis(plane: Plane, x_hint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit (e1, e2) spanning the plane, e1 along ``x_hint`` (3,) projected, e2 = n x e1."""
    e1 = x_hint - (x_hint @ plane.normal) * plane.normal
    if np.linalg.norm(e1) < 1e-6:  # the hint is along the normal: any in-plane direction
        e1 = np.cross(
            plane.normal, [0.0, 1.0, 0.0] if abs(plane.normal[1]) < 0.9 else [1.0, 0.0, 0.0]
        )
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(plane.normal, e1)


def table_frame(plane: Plane, origin_hint: np.ndarray, x_hint: np.ndarray) -> np.ndarray:
    """T_wc (4, 4) float64 whose world is the table frame: z = table normal, table at z = 0.

    The origin is ``origin_hint`` (3,) camera frame, dropped onto the plane; world x is
    ``x_hint`` (3,) camera frame projected onto the plane; y = z x x.
    """
    e1, e2 = plane_basis(plane, x_hint)
    origin = origin_hint - plane.height(origin_hint[None])[0] * plane.normal
    t_ct = np.eye(4)
    t_ct[:3, :3] = np.column_stack([e1, e2, plane.normal])
    t_ct[:3, 3] = origin
    return np.linalg.inv(t_ct)


def optical_axis_point(plane: Plane) -> np.ndarray:
    """(3,) camera frame: where the optical axis meets the plane, or the camera's foot on it."""
    along = plane.normal[2]
    if abs(along) > 1e-3:
        t = -plane.offset / along
        if t > 0:
            return np.array([0.0, 0.0, t])
    return -plane.offset * plane.normal


def ray_plane(plane: Plane, k: np.ndarray, u: float, v: float) -> np.ndarray | None:
    """(3,) camera-frame point where pixel (u, v)'s ray meets the plane, or None (parallel / behind)."""
    ray = np.linalg.solve(k, np.array([u, v, 1.0]))
    denom = plane.normal @ ray
    if abs(denom) < 1e-9:
        return None
    t = -plane.offset / denom
    return t * ray if t > 0 else None


def _oriented(normal: np.ndarray, offset: float) -> Plane:
    norm = float(np.linalg.norm(normal))
    normal, offset = normal / norm, offset / norm
    if offset < 0:  # the camera (origin) must be on the positive side
        normal, offset = -normal, -offset
    return Plane(normal=normal, offset=offset)
