"""The scene's fixed geometry: table, drop area, reachable workspace, camera, robot start.

One home for these numbers; the generator, the priors defaults and the closed-loop
evaluator import them. It lives in ``priors`` (numpy only, the lowest floor) so that
``priors``, ``generators`` and ``labelkit`` (the pick, the evaluator, the model) all
import it from below. World frame: z up, table top at z = 0, metres.
"""

from __future__ import annotations

import math

import numpy as np

TABLE_HALF_EXTENT = 0.5
"""The table is a 1.0 x 1.0 m static slab centred at the origin, top at z = 0."""

TABLE_THICKNESS = 0.05
"""Thickness of the table slab (metres); its top face is z = 0."""

FLOOR_Z = -0.75
"""A static floor below the table (z, metres): image borders beyond the table show floor,
not empty background, and objects that fall off the table come to rest instead of
falling forever."""

FALLEN_Z = -0.05
"""An object whose centre drops below this z (metres), or leaves the table's square, has
fallen off the table and is removed from the scene."""

DROP_HALF_EXTENT = 0.3
"""Objects are dropped over a 0.6 x 0.6 m square centred on the table."""

WORKSPACE_HALF_EXTENT = 0.35
"""Reachable workspace (closed-loop residual test): |x|, |y| <= 0.35 m, z >= -0.02 m."""

WORKSPACE_MIN_Z = -0.02

CAMERA_HEIGHT = 1.0
"""Top-down camera optical centre at (0, 0, 1.0) m looking straight down."""

PILE_HEIGHT_M = 0.35
"""Design bound (z, metres) on the top of a settled pile. Measured 2026-12-15 on 30
settled scenes (primitives set, 10 seeds per difficulty): the highest box top was
0.337 m, the highest top of a box lying inside the workspace 0.302 m."""

CAMERA_FOV_Y_DEG = 57.0
"""Default vertical field of view (degrees) of the top-down camera: the smallest whole
degree that keeps the workspace (``WORKSPACE_HALF_EXTENT``) in view up to
``PILE_HEIGHT_M`` from ``CAMERA_HEIGHT`` (56.6 degrees at 1408 x 1024; checked by
``generators.sim.config.min_fov_y_deg``). The former 42 degrees saw only +-0.38 m at
the table and +-0.25 m at the top of a tall pile, so boxes inside the workspace were
cut by the image border. At 1408 x 1024 it images the table at about 940 px per metre."""

CAMERA_NEAR = 0.05
CAMERA_FAR = 2.0

IMAGE_WIDTH = 1408
IMAGE_HEIGHT = 1024

EE_START_HEIGHT = 0.5
"""The suction end effector starts 0.5 m above the table, above the image's bottom-right corner."""

MAX_APPROACH_TILT_DEG = 60.0
"""The closed loop's reach limit: the largest angle (degrees) between the suction cup's
approach axis (the pick face's normal) and vertical that the arm reaches. A box lying
at rest tilts its most upward face at most 54.7 degrees (arccos(1/sqrt(3))), so at 60 the
limit refuses only boxes held up at steep angles by their neighbours."""

SUCTION_CUP_RADIUS = 0.015
"""Radius of the suction cup (metres); the priors' isolation threshold derives from it."""


def in_workspace(centers: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """(N,) bool: whether each point of ``centers`` (N, 3) (or one (3,)) m, world, lies in
    the reachable workspace W (``|x|, |y| <= WORKSPACE_HALF_EXTENT`` and ``z >=
    WORKSPACE_MIN_Z``), shrunk by ``margin`` (m) at its sides. The one workspace test: the
    priors, the generator's fill, the pick's refusal and the evaluator's residuals use it."""
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    planar = np.abs(centers[:, :2]).max(axis=1) <= WORKSPACE_HALF_EXTENT - margin
    return planar & (centers[:, 2] >= WORKSPACE_MIN_Z)


def intrinsics(width: int, height: int, fov_y_deg: float = CAMERA_FOV_Y_DEG) -> np.ndarray:
    """Pinhole K (3, 3) float64 in pixels for a ``width`` x ``height`` image, square pixels."""
    fy = 0.5 * height / math.tan(math.radians(fov_y_deg) / 2.0)
    return np.array([[fy, 0.0, width / 2.0], [0.0, fy, height / 2.0], [0.0, 0.0, 1.0]])


def cam_to_world(height: float = CAMERA_HEIGHT) -> np.ndarray:
    """T_wc (4, 4) float64 of the top-down camera, OpenCV axes.

    Camera x (image right) = world +x, camera y (image down) = world -y,
    camera z (forward) = world -z. So the image's bottom-right corner is world (+x, -y).
    """
    t = np.eye(4)
    t[:3, :3] = np.diag([1.0, -1.0, -1.0])
    t[:3, 3] = (0.0, 0.0, height)
    return t


def ee_start_pose(
    width: int, height: int, fov_y_deg: float = CAMERA_FOV_Y_DEG, cam_height: float = CAMERA_HEIGHT
) -> np.ndarray:
    """(7,) float64: xyz (m) + quaternion xyzw of the end effector's start, world frame.

    The table point seen at pixel (width, height), the image's bottom-right corner,
    lifted to ``EE_START_HEIGHT``; the cup points straight down (identity rotation).
    """
    k = intrinsics(width, height, fov_y_deg)
    x_cam = (width - k[0, 2]) / k[0, 0] * cam_height
    y_cam = (height - k[1, 2]) / k[1, 1] * cam_height
    p = cam_to_world(cam_height) @ np.array([x_cam, y_cam, cam_height, 1.0])
    return np.array([p[0], p[1], EE_START_HEIGHT, 0.0, 0.0, 0.0, 1.0])
