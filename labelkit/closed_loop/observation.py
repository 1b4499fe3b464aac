"""What a policy sees at a decision: RGB-D (when it reads images), camera, robot, GT boxes.

The camera is the benchmark's top-down camera (``priors.workspace``), rendered by the
generator's own ``generators.sim.render.render`` at the scene config's resolution with the
client's renderer, so the pixels match the dataset's for the same renderer and size. Rendering is skipped for
policies that do not read images: physics is unaffected either way.

``to_sample`` turns an observation into a ``schemas.records.Sample`` so labellers and
models written against the dataset records (the VLM labellers, the trained model) run in
the loop unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from generators.sim.render import Camera, Frame
from generators.sim.render import render as render_scene
from labelkit.picking.world import EvalObject, EvalWorld
from priors.rotations import box_corners, roll_pitch_yaw
from priors.workspace import cam_to_world, intrinsics
from schemas.records import ObjectArrays, ObjectRecord, Sample


@dataclass
class Observation:
    """The input of one planning decision.

    scene_key: names the episode's scene (``<difficulty>-e<episode>``; labeller caches).
    decision: index of this decision in the episode (0 first).
    ee_pose: (7,) float64, end effector in world: xyz (m) + quaternion xyzw.
    intrinsics: (3, 3) float64 pixels; cam_to_world: (4, 4) float64 T_wc (OpenCV camera).
    frame: the render, or None for policies that read no images.
    objects: ground-truth boxes of the objects in the scene (privileged policies only).
    """

    scene_key: str
    decision: int
    ee_pose: np.ndarray
    intrinsics: np.ndarray
    cam_to_world: np.ndarray
    frame: Frame | None
    objects: ObjectArrays | None


@dataclass
class _RenderView:
    """The two fields ``generators.sim.render.render`` reads from a scene."""

    objects: list[EvalObject]
    static_ids: tuple[int, ...]


def render(world: EvalWorld, width: int, height: int, fov_y_deg: float) -> Frame:
    """Render the scene from the benchmark's top-down camera at ``width`` x ``height``
    with the generator's renderer (same matrices, same pixels as the dataset's images)."""
    camera = Camera.top_down(width, height, fov_y_deg)
    view = _RenderView(list(world.objects.values()), (world.table_id,))
    return render_scene(world.client, camera, view)  # BulletClient silences EGL's prints


def observe(
    world: EvalWorld,
    scene_key: str,
    decision: int,
    ee_pose: np.ndarray,
    size: tuple[int, int],
    fov_y_deg: float,
    *,
    with_image: bool,
    privileged: bool,
) -> Observation:
    """Build the observation of one decision; ``size`` is (width, height) in pixels and
    ``fov_y_deg`` the camera's vertical field of view (the scene config's)."""
    width, height = size
    return Observation(
        scene_key=scene_key,
        decision=decision,
        ee_pose=np.asarray(ee_pose, dtype=np.float64),
        intrinsics=intrinsics(width, height, fov_y_deg),
        cam_to_world=cam_to_world(),
        frame=render(world, width, height, fov_y_deg) if with_image else None,
        objects=world.arrays() if privileged else None,
    )


def to_sample(obs: Observation, objects: ObjectArrays | None, sample_id: str) -> Sample:
    """The observation as a dataset ``Sample`` (needs a frame); ``objects`` gives the boxes
    (None: a sample without objects, for image-only consumers).

    ``visibility`` is approximated by visible pixels / pixels of the box's projected
    silhouette (its projected corners' convex hull), which needs no extra render.
    """
    if obs.frame is None:
        raise ValueError("to_sample needs an observation with a rendered frame")
    world_to_cam = np.linalg.inv(obs.cam_to_world)
    count = 0 if objects is None else len(objects.ids)
    records = [_record(obs, objects, i, world_to_cam) for i in range(count)]
    return Sample(
        sample_id=sample_id,
        scene_id=sample_id,
        step=obs.decision,
        source="sim",
        difficulty=obs.scene_key.partition("-")[0],
        split="test",
        seed=0,
        rgb=obs.frame.rgb,
        depth=obs.frame.depth,
        instances=obs.frame.instances,
        intrinsics=obs.intrinsics,
        cam_to_world=obs.cam_to_world,
        ee_pose=obs.ee_pose,
        objects=records,
    )


def _record(
    obs: Observation, objects: ObjectArrays, i: int, world_to_cam: np.ndarray
) -> ObjectRecord:
    oid = int(objects.ids[i])
    center = objects.centers[i]
    quat = objects.quats[i]
    mask = obs.frame.instances == oid
    rows, cols = np.nonzero(mask)
    bbox = (
        (float(cols.min()), float(rows.min()), float(cols.max() + 1), float(rows.max() + 1))
        if rows.size
        else (0.0, 0.0, 0.0, 0.0)
    )
    silhouette = _silhouette_px(obs, center, quat, objects.extents[i], world_to_cam)
    return ObjectRecord(
        id=oid,
        category=objects.categories[i] if objects.categories else "unknown",
        center_world=tuple(float(x) for x in center),
        quat_world=tuple(float(x) for x in quat),
        euler_world=tuple(float(v) for v in roll_pitch_yaw(quat)),
        extent=tuple(float(x) for x in objects.extents[i]),
        center_cam=tuple(float(x) for x in (world_to_cam @ np.append(center, 1.0))[:3]),
        bbox_2d=bbox,
        visible_px=int(rows.size),
        visibility=min(1.0, rows.size / silhouette) if silhouette > 0 else 0.0,
    )


def _silhouette_px(obs, center, quat, extent, world_to_cam) -> float:
    """Pixel area of the convex hull of the box's 8 projected corners."""
    corners = box_corners(center, quat, extent)[0]  # (8, 3) m, world
    cam = (world_to_cam[:3, :3] @ corners.T).T + world_to_cam[:3, 3]  # (8, 3) m, camera
    uv = (obs.intrinsics @ (cam / cam[:, 2:3]).T).T[:, :2].astype(np.float32)
    return float(cv2.contourArea(cv2.convexHull(uv)))
