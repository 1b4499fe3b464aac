"""A realistic-sensor test set: rendered box scenes degraded like a real RGB-D camera and SAM.

``render_box_scene`` places boxes in one layer on the table (each resting on one of
its faces, random yaw, no two footprints closer than ``GAP_M``) and renders them with
PyBullet through the camera of ``priors.workspace`` (a projection built from K, a
view from T_wc). It returns the clean frame and the ground-truth boxes.

``degrade_depth`` then does what real sensors do:

- axial noise growing with distance, sigma(z) = a + b (z - z0)^2 (Nguyen et al.'s
  Kinect model), applied in disparity, which is then quantised to ``disparity_step_px``
  of a stereo / structured-light pair with ``baseline_m`` (steps grow with z^2);
- missing depth next to depth discontinuities (edge shadows, mixed pixels), on dark
  surfaces and on surfaces seen at grazing angles, and in random speckle holes.

``degrade_masks`` does what SAM masks do: per object, its border eroded or dilated by
a pixel or two (dilation overwrites the neighbour: merged borders) and ragged.

All randomness comes from the ``np.random.Generator`` passed in.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from generators.bullet import BulletClient, to_pb_quat
from generators.real.frames import initial_objects, mask_bbox
from generators.real.masks import InstanceMasks
from generators.real.metrics import UprightBox, clip_convex, footprint, polygon_area, upright
from priors.workspace import (
    CAMERA_FAR,
    CAMERA_NEAR,
    DROP_HALF_EXTENT,
    TABLE_HALF_EXTENT,
    cam_to_world,
    intrinsics,
)
from schemas.records import ObjectRecord, Sample

BOX_SIZES = (
    (0.060, 0.158, 0.210),
    (0.038, 0.089, 0.175),
    (0.035, 0.110, 0.089),
    (0.028, 0.085, 0.073),
    (0.050, 0.120, 0.150),
)
"""Full edges (m) of the test boxes, close to the YCB cereal / sugar / pudding / gelatin boxes."""

GAP_M = 0.01
"""Smallest distance between two footprints of a rendered scene."""

TABLE_THICKNESS = 0.02
TABLE_RGBA = (0.55, 0.42, 0.3, 1.0)
DARK_PROBABILITY = 0.2
"""Share of boxes coloured near-black (their depth goes missing on a real sensor)."""
PLACEMENT_TRIES = 200
SENSOR_FOV_Y_DEG = 42.0
"""Vertical field of view of the simulated RGB-D sensor: a real camera framed on the
table (the simulated benchmark camera is wider, ``CAMERA_FOV_Y_DEG``, to keep piles in
view). At 42 degrees from 1 m the whole image sees the table, so every depth hole in a
degraded frame comes from the sensor model."""


@dataclass
class SensorModel:
    """Degradation parameters of ``degrade_depth`` (metres, pixels, degrees, probabilities)."""

    noise_a: float = 0.0012
    noise_b: float = 0.0019
    noise_z0: float = 0.4
    baseline_m: float = 0.05
    disparity_step_px: float = 0.125
    edge_jump_m: float = 0.01
    edge_width_px: int = 1
    edge_drop: float = 0.6
    dark_gray: float = 0.12
    dark_drop: float = 0.7
    grazing_deg: float = 75.0
    grazing_drop: float = 0.8
    speckle_density: float = 0.0015
    speckle_max_radius_px: int = 2


@dataclass
class MaskModel:
    """Degradation parameters of ``degrade_masks``: probabilities and border widths (px)."""

    erode: float = 0.3
    dilate: float = 0.3
    max_px: int = 2
    ragged: float = 0.3


@dataclass
class SyntheticScene:
    """sample: the (degraded, if so made) frame, source ``real``; truth: ground-truth boxes."""

    sample: Sample
    truth: list[ObjectRecord]


def render_box_scene(
    num_objects: int,
    width: int,
    height: int,
    rng: np.random.Generator,
    scene_index: int = 0,
    size_scale: float = 1.0,
) -> SyntheticScene:
    """Render ``num_objects`` boxes (fewer if they do not fit) at ``width`` x ``height``; clean sensor.

    ``size_scale`` scales ``BOX_SIZES``: one layer of 60 full-size boxes does not fit the
    drop area, so dense test frames use smaller boxes.
    """
    k, t_wc = intrinsics(width, height, SENSOR_FOV_Y_DEG), cam_to_world()
    boxes = _place_boxes(num_objects, rng, size_scale)
    colours = [_colour(rng) for _ in boxes]
    rgb, depth, seg = _render(boxes, colours, k, t_wc, width, height)
    truth = [_truth(i + 1, box, seg, k, t_wc) for i, box in enumerate(boxes)]
    sample = Sample(
        sample_id=f"synthetic-{scene_index:04d}",
        scene_id=f"synthetic-{scene_index:04d}",
        step=0,
        source="real",
        difficulty="easy",
        split="test",
        seed=scene_index,
        rgb=rgb,
        depth=depth,
        instances=seg,
        intrinsics=k,
        cam_to_world=t_wc,
        ee_pose=np.full(7, np.nan),
        objects=initial_objects(InstanceMasks(seg, tuple(o.id for o in truth)), depth, {}),
    )
    return SyntheticScene(sample=sample, truth=truth)


def degrade(
    scene: SyntheticScene, rng: np.random.Generator, sensor: SensorModel, masks: MaskModel
) -> SyntheticScene:
    """The scene as a real sensor and SAM would give it (truth unchanged)."""
    s = scene.sample
    depth = degrade_depth(s.depth, s.rgb, s.intrinsics, rng, sensor)
    labels = degrade_masks(s.instances, rng, masks)
    ids = tuple(o.id for o in scene.truth)
    objects = initial_objects(InstanceMasks(labels, ids), depth, {})
    sample = Sample(**{**vars(s), "depth": depth, "instances": labels, "objects": objects})
    return SyntheticScene(sample=sample, truth=scene.truth)


def degrade_depth(
    depth: np.ndarray, rgb: np.ndarray, k: np.ndarray, rng: np.random.Generator, sensor: SensorModel
) -> np.ndarray:
    """(H, W) float32 metres (0 = missing) -> the same with noise, quantisation and holes."""
    valid = depth > 0
    drop = _edge_pixels(depth, sensor) & (rng.random(depth.shape) < sensor.edge_drop)
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) / 255.0
    drop |= (gray < sensor.dark_gray) & (rng.random(depth.shape) < sensor.dark_drop)
    drop |= (_view_angle_deg(depth, k) > sensor.grazing_deg) & (
        rng.random(depth.shape) < sensor.grazing_drop
    )
    drop |= _speckles(depth.shape, rng, sensor)
    z = depth.astype(np.float64)
    sigma = sensor.noise_a + sensor.noise_b * (z - sensor.noise_z0) ** 2
    fb = k[0, 0] * sensor.baseline_m
    disparity = fb / np.where(valid, z, 1.0)
    disparity += rng.standard_normal(depth.shape) * sigma * disparity**2 / fb  # dz = z^2/fb dd
    disparity = np.round(disparity / sensor.disparity_step_px) * sensor.disparity_step_px
    noisy = np.where(valid & ~drop & (disparity > 0), fb / np.maximum(disparity, 1e-9), 0.0)
    return noisy.astype(np.float32)


def degrade_masks(instances: np.ndarray, rng: np.random.Generator, model: MaskModel) -> np.ndarray:
    """(H, W) uint16 labels -> labels with eroded / dilated / ragged borders, as SAM gives them."""
    out = instances.copy()
    ids = [int(i) for i in np.unique(instances) if i != 0]
    for obj_id in rng.permutation(ids):
        mask = instances == obj_id
        roll = rng.random()
        px = int(rng.integers(1, model.max_px + 1))
        disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
        if roll < model.erode:
            out[mask & ~(cv2.erode(mask.astype(np.uint8), disk) > 0)] = 0
        elif roll < model.erode + model.dilate:
            out[cv2.dilate(mask.astype(np.uint8), disk) > 0] = obj_id
        if rng.random() < model.ragged:
            current = out == obj_id
            border = current & ~(cv2.erode(current.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0)
            out[border & (rng.random(out.shape) < 0.5)] = 0
    return out


def _place_boxes(count: int, rng: np.random.Generator, size_scale: float) -> list[UprightBox]:
    boxes: list[UprightBox] = []
    for _ in range(count * PLACEMENT_TRIES):
        if len(boxes) == count:
            break
        size = size_scale * np.array(BOX_SIZES[int(rng.integers(len(BOX_SIZES)))])
        up = int(rng.integers(3))
        flat = sorted((i for i in range(3) if i != up), key=lambda i: -size[i])
        extent = np.array([size[flat[0]], size[flat[1]], size[up]])
        xy = rng.uniform(-DROP_HALF_EXTENT, DROP_HALF_EXTENT, size=2)
        box = UprightBox(
            center=np.array([*xy, extent[2] / 2]),
            yaw=float(rng.uniform(-np.pi, np.pi)),
            extent=extent,
        )
        grown = UprightBox(box.center, box.yaw, box.extent + [2 * GAP_M, 2 * GAP_M, 0.0])
        if all(polygon_area(clip_convex(footprint(grown), footprint(b))) == 0.0 for b in boxes):
            boxes.append(box)
    return boxes


def _colour(rng: np.random.Generator) -> tuple[float, float, float, float]:
    if rng.random() < DARK_PROBABILITY:
        return (*rng.uniform(0.0, 0.06, size=3), 1.0)
    return (*rng.uniform(0.25, 1.0, size=3), 1.0)


def _quat(box: UprightBox) -> np.ndarray:
    """xyzw of a box whose local x = length, y = width, z = height axes, turned by yaw."""
    return Rotation.from_euler("z", box.yaw).as_quat()


def _render(
    boxes: list[UprightBox], colours: list, k: np.ndarray, t_wc: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(H, W, 3) uint8 RGB, (H, W) float32 depth metres (0 = nothing), (H, W) uint16 ids 1..N."""
    with BulletClient() as client:
        half = [TABLE_HALF_EXTENT, TABLE_HALF_EXTENT, TABLE_THICKNESS / 2]
        table = client.createMultiBody(
            baseMass=0,
            baseCollisionShapeIndex=client.createCollisionShape(client.GEOM_BOX, halfExtents=half),
            baseVisualShapeIndex=client.createVisualShape(
                client.GEOM_BOX, halfExtents=half, rgbaColor=TABLE_RGBA
            ),
            basePosition=[0.0, 0.0, -TABLE_THICKNESS / 2],
        )
        body_to_id = {table: 0}
        for i, (box, rgba) in enumerate(zip(boxes, colours, strict=True)):
            shape = client.createVisualShape(
                client.GEOM_BOX, halfExtents=(box.extent / 2).tolist(), rgbaColor=rgba
            )
            body = client.createMultiBody(
                baseMass=0,
                baseVisualShapeIndex=shape,
                basePosition=box.center.tolist(),
                baseOrientation=to_pb_quat(_quat(box)),
            )
            body_to_id[body] = i + 1
        _, _, rgba, zbuf, seg = client.getCameraImage(
            width,
            height,
            viewMatrix=_view_matrix(t_wc),
            projectionMatrix=_projection_matrix(k, width, height),
            renderer=client.render_flag,
        )
    rgb = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3].copy()
    zbuf = np.asarray(zbuf, dtype=np.float64).reshape(height, width)
    depth = CAMERA_FAR * CAMERA_NEAR / (CAMERA_FAR - (CAMERA_FAR - CAMERA_NEAR) * zbuf)
    seg = np.asarray(seg, dtype=np.int64).reshape(height, width)
    depth = np.where(seg >= 0, depth, 0.0).astype(np.float32)
    labels = np.zeros((height, width), np.uint16)
    for body, obj_id in body_to_id.items():
        labels[seg == body] = obj_id
    return rgb, depth, labels


def _view_matrix(t_wc: np.ndarray) -> list[float]:
    """OpenGL view matrix (column-major 16) of an OpenCV T_wc: flip y and z."""
    view = np.diag([1.0, -1.0, -1.0, 1.0]) @ np.linalg.inv(t_wc)
    return view.T.reshape(-1).tolist()


def _projection_matrix(k: np.ndarray, width: int, height: int) -> list[float]:
    """OpenGL projection (column-major 16) matching K; pixel centres at integer coordinates of K."""
    fx, fy = k[0, 0], k[1, 1]
    cx, cy = k[0, 2] + 0.5, k[1, 2] + 0.5
    n, f = CAMERA_NEAR, CAMERA_FAR
    proj = np.array(
        [
            [2 * fx / width, 0.0, 1.0 - 2 * cx / width, 0.0],
            [0.0, 2 * fy / height, 2 * cy / height - 1.0, 0.0],
            [0.0, 0.0, -(f + n) / (f - n), -2 * f * n / (f - n)],
            [0.0, 0.0, -1.0, 0.0],
        ]
    )
    return proj.T.reshape(-1).tolist()


def _truth(
    obj_id: int, box: UprightBox, labels: np.ndarray, k: np.ndarray, t_wc: np.ndarray
) -> ObjectRecord:
    mask = labels == obj_id
    visible = int(mask.sum())
    silhouette = _silhouette_px(box, k, t_wc, labels.shape)
    quat = _quat(box)
    t_cw = np.linalg.inv(t_wc)
    return ObjectRecord(
        id=obj_id,
        category="box",
        center_world=tuple(float(x) for x in box.center),
        quat_world=tuple(float(x) for x in quat),
        euler_world=tuple(float(x) for x in Rotation.from_quat(quat).as_euler("xyz")),
        extent=tuple(float(x) for x in box.extent),
        center_cam=tuple(float(x) for x in t_cw[:3, :3] @ box.center + t_cw[:3, 3]),
        bbox_2d=mask_bbox(mask),
        visible_px=visible,
        visibility=min(1.0, visible / silhouette) if silhouette else 0.0,
    )


def _silhouette_px(box: UprightBox, k: np.ndarray, t_wc: np.ndarray, shape: tuple[int, int]) -> int:
    """Pixels of the box's full silhouette (convex hull of its projected corners), off-image included."""
    rot = Rotation.from_quat(_quat(box)).as_matrix()
    signs = np.array(
        [[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64
    )
    corners = box.center + (signs * box.extent / 2) @ rot.T
    t_cw = np.linalg.inv(t_wc)
    cam = corners @ t_cw[:3, :3].T + t_cw[:3, 3]
    uv = (cam @ k.T)[:, :2] / cam[:, 2:3]
    pad = np.array(shape[::-1])
    canvas = np.zeros((3 * shape[0], 3 * shape[1]), np.uint8)
    hull = cv2.convexHull(np.round(uv + pad).astype(np.int32))
    cv2.fillConvexPoly(canvas, hull, 1)
    return int(canvas.sum())


def _edge_pixels(depth: np.ndarray, sensor: SensorModel) -> np.ndarray:
    """(H, W) bool: within ``edge_width_px`` of a jump larger than ``edge_jump_m``."""
    grown = cv2.dilate(depth, np.ones((3, 3), np.uint8))
    shrunk = cv2.erode(depth, np.ones((3, 3), np.uint8))
    jump = (grown - shrunk) > sensor.edge_jump_m
    if sensor.edge_width_px > 1:
        jump = (
            cv2.dilate(
                jump.astype(np.uint8),
                np.ones((3, 3), np.uint8),
                iterations=sensor.edge_width_px - 1,
            )
            > 0
        )
    return jump


def _view_angle_deg(depth: np.ndarray, k: np.ndarray) -> np.ndarray:
    """(H, W) angle in degrees between the surface normal (from depth gradients) and the view ray."""
    h, w = depth.shape
    rows, cols = np.mgrid[0:h, 0:w]
    z = depth.astype(np.float64)
    pts = np.stack([(cols - k[0, 2]) * z / k[0, 0], (rows - k[1, 2]) * z / k[1, 1], z], axis=-1)
    du = np.gradient(pts, axis=1)
    dv = np.gradient(pts, axis=0)
    normal = np.cross(du, dv)
    norm = np.linalg.norm(normal, axis=-1) * np.linalg.norm(pts, axis=-1)
    cos = np.abs((normal * pts).sum(axis=-1)) / np.where(norm > 0, norm, 1.0)
    return np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))


def _speckles(shape: tuple[int, int], rng: np.random.Generator, sensor: SensorModel) -> np.ndarray:
    holes = np.zeros(shape, np.uint8)
    count = int(sensor.speckle_density * shape[0] * shape[1])
    rows = rng.integers(0, shape[0], size=count)
    cols = rng.integers(0, shape[1], size=count)
    radii = rng.integers(1, sensor.speckle_max_radius_px + 1, size=count)
    for r, c, rad in zip(rows, cols, radii, strict=True):
        cv2.circle(holes, (int(c), int(r)), int(rad), 1, thickness=-1)
    return holes > 0


def realistic_scenes(
    count: int, num_objects: int, width: int, height: int, rng: np.random.Generator
) -> list[SyntheticScene]:
    """``count`` rendered scenes degraded with the default sensor and mask models."""
    return [
        degrade(
            render_box_scene(num_objects, width, height, rng, i), rng, SensorModel(), MaskModel()
        )
        for i in range(count)
    ]


def upright_truth(obj: ObjectRecord) -> UprightBox:
    """A ground-truth (or fitted) record as an ``UprightBox`` for the metrics."""
    return upright(obj.center_world, obj.quat_world, obj.extent)
