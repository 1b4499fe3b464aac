"""Rotation and box helpers shared by the model, its targets and its metrics.

Conventions: quaternions xyzw (records), rotation matrices act on column vectors,
``rot6`` is the first two columns of a rotation matrix stacked, (..., 6) = [r0, r1]
(Zhou et al.'s continuous 6D representation). A box's axes are the columns of its
rotation; a box is unchanged by flipping two of its axes, so targets are put in one
canonical form (``canonical_box_rotation``) before regression.
"""

from __future__ import annotations

import numpy as np
import torch

from priors import rotations

BOX_CORNER_SIGNS = rotations.CORNER_SIGNS
"""(8, 3): the corners of a unit box as signs of its half extents."""


def quat_to_matrix_np(quats: np.ndarray) -> np.ndarray:
    """(N, 4) xyzw -> (N, 3, 3) float64 rotation matrices (``priors.rotations``)."""
    return rotations.quat_to_matrix(np.asarray(quats, dtype=np.float64).reshape(-1, 4))


def matrix_to_quat_np(mats: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices -> (N, 4) float64 xyzw, w >= 0 (``priors.rotations``)."""
    return rotations.matrix_to_quat(np.asarray(mats, dtype=np.float64).reshape(-1, 3, 3))


def canonical_box_rotation(rot_cam: np.ndarray) -> np.ndarray:
    """Pick, among a box's four axis-sign-flip twins, the one regressed by the heads.

    rot_cam: (N, 3, 3) box rotations in the camera frame (OpenCV). Returns (N, 3, 3)
    with the box z axis pointing towards the camera (negative camera z) and then the
    box x axis pointing to the image right (non-negative camera x). Extents keep their
    meaning: a sign flip does not swap axes.
    """
    r = np.array(rot_cam, dtype=np.float64).reshape(-1, 3, 3)
    flip_zy = r[:, 2, 2] > 0  # box z looks away from the camera: flip z and y
    r[flip_zy, :, 2] *= -1
    r[flip_zy, :, 1] *= -1
    flip_xy = r[:, 0, 0] < 0  # box x looks left: flip x and y
    r[flip_xy, :, 0] *= -1
    r[flip_xy, :, 1] *= -1
    return r


def rot6_np(mats: np.ndarray) -> np.ndarray:
    """(N, 3, 3) -> (N, 6): the first two columns, [r00 r10 r20 r01 r11 r21]."""
    m = np.asarray(mats).reshape(-1, 3, 3)
    return np.concatenate([m[:, :, 0], m[:, :, 1]], axis=1)


def rot6_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3) proper rotations by Gram-Schmidt on the two columns."""
    a, b = x[..., :3], x[..., 3:]
    c0 = torch.nn.functional.normalize(a, dim=-1)
    c1 = torch.nn.functional.normalize(b - (c0 * b).sum(-1, keepdim=True) * c0, dim=-1)
    c2 = torch.cross(c0, c1, dim=-1)
    return torch.stack([c0, c1, c2], dim=-1)  # (..., 3, 3), columns c0 c1 c2


def matrix_to_rot6(m: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 6), the inverse of ``rot6_to_matrix`` on rotations."""
    return torch.cat([m[..., :, 0], m[..., :, 1]], dim=-1)


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) xyzw (normalised here) -> (..., 3, 3)."""
    x, y, z, w = torch.nn.functional.normalize(q, dim=-1).unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def box_corners_np(centers: np.ndarray, extents: np.ndarray, rots: np.ndarray) -> np.ndarray:
    """Corners (N, 8, 3) of boxes: centers (N, 3), full extents (N, 3), rots (N, 3, 3), one frame."""
    return rotations.box_corners(centers, np.asarray(rots).reshape(-1, 3, 3), extents)
