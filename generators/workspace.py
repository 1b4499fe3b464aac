"""The scene geometry constants, re-exported from ``priors.workspace`` (their one home)."""

from priors.workspace import (  # noqa: F401
    CAMERA_FAR,
    CAMERA_FOV_Y_DEG,
    CAMERA_HEIGHT,
    CAMERA_NEAR,
    DROP_HALF_EXTENT,
    EE_START_HEIGHT,
    FALLEN_Z,
    FLOOR_Z,
    IMAGE_HEIGHT,
    IMAGE_WIDTH,
    PILE_HEIGHT_M,
    SUCTION_CUP_RADIUS,
    TABLE_HALF_EXTENT,
    TABLE_THICKNESS,
    WORKSPACE_HALF_EXTENT,
    WORKSPACE_MIN_Z,
    cam_to_world,
    ee_start_pose,
    intrinsics,
)
