"""Small box geometry used by the pick checks and the observation (numpy only); the
rotation math itself lives in ``priors.rotations``.

Quaternions are xyzw; boxes are given by centre (3,) m, quaternion (4,) and full edge
lengths (3,) m along the box's own axes; world frame, z up.
"""

from __future__ import annotations

import math

import numpy as np

from priors.geometry import rim_offsets
from priors.rotations import quat_to_matrix


def box_tops(centers: np.ndarray, quats: np.ndarray, extents: np.ndarray) -> np.ndarray:
    """(N,) float64: highest z (m, world) of each box; inputs (N, 3), (N, 4), (N, 3)."""
    tops = [
        float(c[2]) + 0.5 * float(np.abs(quat_to_matrix(q)[2]) @ e)
        for c, q, e in zip(centers, quats, extents, strict=True)
    ]
    return np.array(tops, dtype=np.float64).reshape(len(tops))


def pick_faces(
    centers: np.ndarray, rots: np.ndarray, extents: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Centres (N, 3) m world and outward unit normals (N, 3) of each box's most upward
    face (the pick face); inputs (N, 3), rotation matrices (N, 3, 3), full extents (N, 3)."""
    rots = np.asarray(rots, dtype=np.float64).reshape(-1, 3, 3)
    n = np.arange(len(rots))
    k = np.argmax(np.abs(rots[:, 2, :]), axis=1)
    normals = rots[n, :, k] * np.where(rots[n, 2, k] >= 0, 1.0, -1.0)[:, None]
    half = np.asarray(extents, dtype=np.float64).reshape(-1, 3)[n, k] / 2.0
    return np.asarray(centers, dtype=np.float64).reshape(-1, 3) + normals * half[:, None], normals


def quat_z_to(direction: np.ndarray) -> np.ndarray:
    """(4,) float64 xyzw: the shortest rotation taking world +z onto ``direction`` (3,)."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    axis = np.cross([0.0, 0.0, 1.0], d)
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        return np.array([0.0, 0.0, 0.0, 1.0]) if d[2] > 0 else np.array([1.0, 0.0, 0.0, 0.0])
    angle = math.atan2(s, float(d[2]))
    return np.append(axis / s * math.sin(angle / 2.0), math.cos(angle / 2.0))


def disc_offsets(normal: np.ndarray, radius: float, count: int) -> np.ndarray:
    """(1 + count, 3) float64 offsets (m): 0, then ``count`` points on a circle of
    ``radius`` in the plane perpendicular to ``normal`` (3,)."""
    rot = quat_to_matrix(quat_z_to(normal))
    flat = rim_offsets(radius, count)  # (1 + count, 2)
    return flat @ rot[:, :2].T
