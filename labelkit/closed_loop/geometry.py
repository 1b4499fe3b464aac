"""Small box geometry used by the pick checks and the observation (numpy only).

Quaternions are xyzw; boxes are given by centre (3,) m, quaternion (4,) and full edge
lengths (3,) m along the box's own axes; world frame, z up.
"""

from __future__ import annotations

import math

import numpy as np


def rotation_matrix(quat: np.ndarray) -> np.ndarray:
    """(3, 3) float64 rotation of an xyzw quaternion; its columns are the box axes in world."""
    x, y, z, w = (float(v) for v in quat)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def euler_xyz(quat: np.ndarray) -> tuple[float, float, float]:
    """Roll, pitch, yaw (rad; extrinsic x-y-z, pybullet's convention) of an xyzw quaternion."""
    x, y, z, w = (float(v) for v in quat)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def box_corners(center: np.ndarray, quat: np.ndarray, extent: np.ndarray) -> np.ndarray:
    """(8, 3) float64 corners (m, world) of a box."""
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    return center + (signs * np.asarray(extent) / 2.0) @ rotation_matrix(quat).T


def box_tops(centers: np.ndarray, quats: np.ndarray, extents: np.ndarray) -> np.ndarray:
    """(N,) float64: highest z (m, world) of each box; inputs (N, 3), (N, 4), (N, 3)."""
    tops = [
        float(c[2]) + 0.5 * float(np.abs(rotation_matrix(q)[2]) @ e)
        for c, q, e in zip(centers, quats, extents, strict=True)
    ]
    return np.array(tops, dtype=np.float64).reshape(len(tops))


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
    rot = rotation_matrix(quat_z_to(normal))
    flat = rim_offsets(radius, count)  # (1 + count, 2)
    return flat @ rot[:, :2].T


def top_face(center: np.ndarray, quat: np.ndarray, extent: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre (3,) m world of the box face whose normal points most upward, and that
    normal's angle from vertical in degrees."""
    rot = rotation_matrix(quat)
    k = int(np.argmax(np.abs(rot[2])))
    sign = 1.0 if rot[2, k] >= 0 else -1.0
    tilt = math.degrees(math.acos(min(1.0, abs(float(rot[2, k])))))
    return np.asarray(center) + sign * rot[:, k] * float(extent[k]) / 2.0, tilt


def rim_offsets(radius: float, count: int) -> np.ndarray:
    """(1 + count, 2) float64 xy offsets (m): the centre, then ``count`` points on the rim."""
    angles = 2.0 * math.pi * np.arange(count) / count
    rim = radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    return np.vstack([np.zeros((1, 2)), rim])
