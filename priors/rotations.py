"""Quaternions, rotation matrices, Euler angles and box corners: the one home of this math.

Pure numpy, vectorised over a leading batch axis, so ``priors``, ``generators``,
``closed_loop`` and the model code can all import it from below.

Conventions (named once, here): quaternions are **xyzw** (scalar last, as stored in
records); a rotation matrix ``R`` maps box (or body) coordinates to world, so its
columns are the box axes in world; Euler angles are pybullet's (extrinsic x, then y,
then z: ``R = Rz(yaw) Ry(pitch) Rx(roll)``). Boxes are given by centre (metres), a
rotation and full edge lengths (metres) along the box's own axes.
"""

from __future__ import annotations

import numpy as np

CORNER_SIGNS = np.array(
    [[sx, sy, sz] for sx in (-1.0, 1.0) for sy in (-1.0, 1.0) for sz in (-1.0, 1.0)]
)
"""(8, 3) float64: corner k of a box is ``centre + R @ (CORNER_SIGNS[k] * extent / 2)``."""


def quat_to_matrix(quats: np.ndarray) -> np.ndarray:
    """(..., 4) xyzw quaternions (normalised here) -> (..., 3, 3) float64 rotation matrices."""
    q = np.asarray(quats, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm < 1e-12):
        raise ValueError("quats: zero-norm quaternion")
    x, y, z, w = np.moveaxis(q / norm, -1, 0)
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    r[..., 0, 1] = 2.0 * (x * y - z * w)
    r[..., 0, 2] = 2.0 * (x * z + y * w)
    r[..., 1, 0] = 2.0 * (x * y + z * w)
    r[..., 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    r[..., 1, 2] = 2.0 * (y * z - x * w)
    r[..., 2, 0] = 2.0 * (x * z - y * w)
    r[..., 2, 1] = 2.0 * (y * z + x * w)
    r[..., 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return r


def matrix_to_quat(mats: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) float64 unit xyzw quaternions with w >= 0.

    Shepperd's method: the largest of (trace, R00, R11, R22) picks the stable branch.
    """
    m = np.asarray(mats, dtype=np.float64)
    flat = m.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for n, r in enumerate(flat):
        t = np.trace(r)
        k = int(np.argmax([t, r[0, 0], r[1, 1], r[2, 2]]))
        if k == 0:
            s = 2.0 * np.sqrt(max(1.0 + t, 1e-300))
            q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4]
        elif k == 1:
            s = 2.0 * np.sqrt(max(1.0 + r[0, 0] - r[1, 1] - r[2, 2], 1e-300))
            q = [s / 4, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
        elif k == 2:
            s = 2.0 * np.sqrt(max(1.0 + r[1, 1] - r[0, 0] - r[2, 2], 1e-300))
            q = [(r[0, 1] + r[1, 0]) / s, s / 4, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s]
        else:
            s = 2.0 * np.sqrt(max(1.0 + r[2, 2] - r[0, 0] - r[1, 1], 1e-300))
            q = [(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, s / 4, (r[1, 0] - r[0, 1]) / s]
        q = np.asarray(q) / np.linalg.norm(q)
        out[n] = -q if q[3] < 0 else q
    return out.reshape(m.shape[:-2] + (4,))


def roll_pitch_yaw(quats: np.ndarray) -> np.ndarray:
    """(..., 4) xyzw -> (..., 3) float64 radians (roll, pitch, yaw), pybullet's convention.

    At gimbal lock (pitch = +-90 degrees) yaw is set to 0 and roll carries the rotation.
    """
    r = quat_to_matrix(quats)
    pitch = np.arcsin(np.clip(-r[..., 2, 0], -1.0, 1.0))
    regular = np.hypot(r[..., 0, 0], r[..., 1, 0]) > 1e-9
    roll = np.where(
        regular,
        np.arctan2(r[..., 2, 1], r[..., 2, 2]),
        np.arctan2(-r[..., 1, 2], r[..., 1, 1]),
    )
    yaw = np.where(regular, np.arctan2(r[..., 1, 0], r[..., 0, 0]), 0.0)
    return np.stack([roll, pitch, yaw], axis=-1)


def quat_from_roll_pitch_yaw(rpy: np.ndarray) -> np.ndarray:
    """(..., 3) radians (roll, pitch, yaw), pybullet's convention -> (..., 4) xyzw."""
    a = np.asarray(rpy, dtype=np.float64) / 2.0
    cr, sr = np.cos(a[..., 0]), np.sin(a[..., 0])
    cp, sp = np.cos(a[..., 1]), np.sin(a[..., 1])
    cy, sy = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack(
        [
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy,
        ],
        axis=-1,
    )


def box_corners(centers: np.ndarray, rotations: np.ndarray, extents: np.ndarray) -> np.ndarray:
    """(N, 8, 3) float64 corners, metres, in the frame of ``centers``.

    centers: (N, 3) metres. rotations: (N, 3, 3) (columns = box axes) or (N, 4) xyzw.
    extents: (N, 3) full edge lengths, metres. Corner order follows ``CORNER_SIGNS``.
    """
    c = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    rot = np.asarray(rotations, dtype=np.float64)
    rot = quat_to_matrix(rot.reshape(-1, 4)) if rot.shape[-1] == 4 else rot.reshape(-1, 3, 3)
    half = 0.5 * np.asarray(extents, dtype=np.float64).reshape(-1, 1, 3) * CORNER_SIGNS  # (N, 8, 3)
    return c[:, None, :] + np.einsum("nij,nkj->nki", rot, half)
