"""Tiny synthetic benchmark samples for tests and benchmarks (no simulator).

Boxes lie flat on the table (z up, yaw only) under the workspace's top-down camera;
they are rasterised with cv2 into consistent rgb / depth / instances, with
``center_cam``, ``bbox_2d`` and ``visible_px`` computed from that image. The label
order is "nearest to the end effector first" so that a model can learn it.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from labelkit.ordermind.geometry import box_corners_np
from priors import workspace
from schemas.records import SIM_CATEGORIES, ObjectRecord, Sample, sample_id_for

EXTENT_RANGE = ((0.04, 0.12), (0.03, 0.08), (0.02, 0.05))
"""Metres, (min, max) per box axis; roughly YCB box sizes."""

SPREAD = 0.25
"""Object centres are drawn uniformly in |x|, |y| <= SPREAD metres."""

CATEGORY_COLOURS = np.array(
    [[200, 40, 40], [40, 160, 40], [40, 40, 200], [200, 200, 40], [160, 40, 160]]
)


def synthetic_sample(
    rng: np.random.Generator, width: int, height: int, n_objects: int, index: int = 0
) -> Sample:
    """One sample of ``n_objects`` flat boxes at ``width`` x ``height`` pixels."""
    k = workspace.intrinsics(width, height)
    t_wc = workspace.cam_to_world()
    t_cw = np.linalg.inv(t_wc)
    ee = workspace.ee_start_pose(width, height)
    lo, hi = np.array(EXTENT_RANGE).T
    extents = rng.uniform(lo, hi, size=(n_objects, 3))
    yaws = rng.uniform(-np.pi, np.pi, n_objects)
    centers = np.column_stack([rng.uniform(-SPREAD, SPREAD, (n_objects, 2)), extents[:, 2] / 2])
    cats = rng.integers(0, len(SIM_CATEGORIES), n_objects)
    rots = Rotation.from_euler("z", yaws[:, None]).as_matrix()
    rgb = np.full((height, width, 3), 90, np.uint8)
    depth = np.full((height, width), workspace.CAMERA_HEIGHT, np.float32)
    inst = np.zeros((height, width), np.uint16)
    for i in np.argsort(extents[:, 2]):  # taller boxes drawn last (they occlude)
        top = box_corners_np(centers[i : i + 1], extents[i : i + 1], rots[i : i + 1])[
            0, 1::2
        ]  # +z corners
        cam = top @ t_cw[:3, :3].T + t_cw[:3, 3]
        px = (cam @ k.T)[:, :2] / cam[:, 2:3]
        hull = cv2.convexHull(px.astype(np.float32)).reshape(-1, 2)
        poly = np.rint(hull).astype(np.int32)
        cv2.fillConvexPoly(inst, poly, int(i + 1))
        cv2.fillConvexPoly(rgb, poly, CATEGORY_COLOURS[cats[i]].tolist())
        cv2.fillConvexPoly(depth, poly, float(workspace.CAMERA_HEIGHT - extents[i, 2]))
    objects = []
    for i in range(n_objects):
        ys, xs = np.nonzero(inst == i + 1)
        bbox = (
            (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))
            if len(xs)
            else (0.0,) * 4
        )
        r = Rotation.from_matrix(rots[i])
        objects.append(
            ObjectRecord(
                id=i + 1, category=SIM_CATEGORIES[cats[i]], center_world=tuple(centers[i]),
                quat_world=tuple(r.as_quat()), euler_world=tuple(r.as_euler("xyz")),
                extent=tuple(extents[i]), center_cam=tuple(t_cw[:3, :3] @ centers[i] + t_cw[:3, 3]),
                bbox_2d=bbox, visible_px=len(xs), visibility=1.0,
            )
        )  # fmt: skip
    dist = np.linalg.norm(centers[:, :2] - ee[:2], axis=1)
    order = [objects[i].id for i in np.argsort(dist)]
    return Sample(
        sample_id=sample_id_for("sim", "easy", index, 0), scene_id=f"sim-easy-s{index:07d}", step=0,
        source="sim", difficulty="easy", split="train", seed=index, rgb=rgb, depth=depth, instances=inst,
        intrinsics=k, cam_to_world=t_wc, ee_pose=ee, objects=objects, order=order,
        order_scores=[0.0] * n_objects, label_agreement=1.0,
    )  # fmt: skip
