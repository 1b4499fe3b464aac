"""The per-object attributes of the prompt's object template (thresholds in ``PriorsConfig``).

- ``size``: "large" when the box volume ``e_x * e_y * e_z`` (m^3) is at least
  ``size_large_min_volume``, else "small". Pose-independent.
- ``box_area``: "large" when the top-face area (m^2; the face whose normal is closest to
  world z, where the suction cup seals) is at least ``box_area_large_min``, else "small".
- ``rotation_degree``: the tilt in degrees, the angle between world z and the box axis
  closest to it (0 for a box lying on any face, whatever its yaw; at most 54.7). Its class
  is "small" when the tilt is at most ``rotation_small_max_deg``, else "large".
- ``relative_position_to_robot``: metres, Euclidean distance *in the table plane* from the
  box centre (x, y) to the end effector's start position (x, y). The height is left out:
  the arm returns to the same start height after each pick, so the planar distance is
  what orders the travel; the unit is metres, not pixels.
"""

from __future__ import annotations

import numpy as np

SMALL = "small"
LARGE = "large"
CLASS_DTYPE = "<U5"
"""NumPy dtype of the small/large class arrays."""


def size_class(extents: np.ndarray, large_min_volume: float) -> tuple[np.ndarray, np.ndarray]:
    """Box volume (N,) float64 m^3 and its class (N,) "small"/"large"; extents (N, 3) m."""
    volume = extents.prod(axis=1)
    return volume, two_class(volume >= large_min_volume)


def rotation_class(tilt_deg: np.ndarray, small_max_deg: float) -> np.ndarray:
    """(N,) "small"/"large": "small" when tilt_deg (N,) degrees is <= small_max_deg."""
    return two_class(tilt_deg > small_max_deg)


def distance_to_robot(centers: np.ndarray, ee_pose: np.ndarray) -> np.ndarray:
    """(N,) float64 metres: planar distance from box centres (N, 3) m, world, to the
    end-effector start position, ee_pose (7,) xyz (m) + quaternion xyzw, world."""
    ee_pose = np.asarray(ee_pose, dtype=np.float64)
    if ee_pose.shape != (7,) or not np.all(np.isfinite(ee_pose)):
        raise ValueError(f"ee_pose: expected 7 finite values (xyz, xyzw), got {ee_pose!r}")
    return np.linalg.norm(centers[:, :2] - ee_pose[None, :2], axis=1)


def two_class(is_large: np.ndarray) -> np.ndarray:
    """(N,) bool -> (N,) "large" where True, "small" where False."""
    return np.where(is_large, LARGE, SMALL).astype(CLASS_DTYPE)
