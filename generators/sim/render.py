"""Render a scene: RGB, metric depth and the instance mask in one ``getCameraImage`` call.

The camera is a pinhole with intrinsics K and pose T_wc (``priors.workspace``); the
pybullet view and projection matrices are built from exactly those, so a world point
projected with K and T_wc lands on the pixel where it is rendered (tested).

Visibility (visible pixels / pixels of the unoccluded silhouette) needs the silhouette of
each object as if it were alone. Rendering every object alone costs one extra render per
object (60 renders per image); instead each object's silhouette is computed
analytically: its silhouette points (the 8 box corners, or a mesh's collision-hull
vertices) are projected with K and T_wc and the area of their 2-D convex hull is taken
(shoelace). A convex object's silhouette is exactly the hull of its projected vertices
(for a mesh object: of its collision hull), and the area equals the rendered pixel count
up to edge rounding (a pixel counts when its centre is covered), so a fully visible
object scores ~1.0 (clipped to 1). Cost: ~30 us per object (2 ms for 60 objects),
against ~50 ms per extra EGL render at 1408 x 1024.

Objects cut by the image border: the silhouette is NOT clipped to the image before the
ratio, so the part of an object outside the frame counts as hidden (an object half out
of the frame and otherwise unoccluded has visibility ~0.5). Such an object is
*truncated*: ``ObjectView.in_frame`` (the fraction of its silhouette inside the image)
is below 1 and ``ObjectView.truncated`` is True.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from generators.bullet import BulletClient
from generators.sim.scene import SimScene
from priors.workspace import CAMERA_FAR, CAMERA_NEAR, cam_to_world, intrinsics

_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])
"""OpenCV camera axes (x right, y down, z forward) -> OpenGL (x right, y up, z back)."""

_ROI_PAD = 2
"""Pixels added around a projected silhouette when cropping the mask (rasteriser slack)."""

TRUNCATION_TOLERANCE = 1e-6
"""Relative silhouette area outside the image below which an object is not truncated
(float round-off of the clip; a silhouette inside the image is never changed by it)."""


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera: width x height pixels, K (3, 3) pixels, T_wc (4, 4) world-from-camera
    (OpenCV axes), near / far clipping planes in metres along the optical axis."""

    width: int
    height: int
    intrinsics: np.ndarray
    cam_to_world: np.ndarray
    near: float = CAMERA_NEAR
    far: float = CAMERA_FAR

    @classmethod
    def top_down(cls, width: int, height: int, fov_y_deg: float) -> Camera:
        """The benchmark's top-down camera (``priors.workspace``) at this image size."""
        return cls(width, height, intrinsics(width, height, fov_y_deg), cam_to_world())

    @property
    def world_to_cam(self) -> np.ndarray:
        """(4, 4) float64, T_cw."""
        return np.linalg.inv(self.cam_to_world)

    def view_matrix(self) -> list[float]:
        """pybullet view matrix (16 floats, column-major): world -> OpenGL camera."""
        return (_GL_FROM_CV @ self.world_to_cam).T.reshape(16).tolist()

    def projection_matrix(self) -> list[float]:
        """pybullet projection matrix (16 floats, column-major) equivalent to K.

        Pixel (u, v) covers [u, u + 1) x [v, v + 1); row 0 is the top of the image.
        """
        k, w, h = self.intrinsics, self.width, self.height
        n, f = self.near, self.far
        p = np.zeros((4, 4))
        p[0, 0] = 2.0 * k[0, 0] / w
        p[0, 1] = -2.0 * k[0, 1] / w
        p[0, 2] = 1.0 - 2.0 * k[0, 2] / w
        p[1, 1] = 2.0 * k[1, 1] / h
        p[1, 2] = 2.0 * k[1, 2] / h - 1.0
        p[2, 2] = -(f + n) / (f - n)
        p[2, 3] = -2.0 * f * n / (f - n)
        p[3, 2] = -1.0
        return p.T.reshape(16).tolist()

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """points_world (..., 3) metres -> pixels (..., 2) (u, v) float64 and depth (...,) metres
        along the optical axis (camera z)."""
        t = self.world_to_cam
        cam = points_world @ t[:3, :3].T + t[:3, 3]
        uvw = cam @ self.intrinsics.T
        return uvw[..., :2] / uvw[..., 2:3], cam[..., 2]


@dataclass(frozen=True, eq=False)
class Frame:
    """One rendered image.

    rgb: (H, W, 3) uint8. depth: (H, W) float32 metres along the optical axis (z-depth,
    linearised), 0 where nothing was hit. instances: (H, W) uint16, the object_id of the
    object seen at each pixel, 0 for the table, floor and background.
    """

    rgb: np.ndarray
    depth: np.ndarray
    instances: np.ndarray


def render(client: BulletClient, camera: Camera, scene: SimScene) -> Frame:
    """Render ``scene`` from ``camera`` with the client's renderer (EGL or TinyRenderer)."""
    _, _, rgba, zbuf, seg = client.getCameraImage(
        camera.width,
        camera.height,
        viewMatrix=camera.view_matrix(),
        projectionMatrix=camera.projection_matrix(),
        renderer=client.render_flag,
    )
    shape = (camera.height, camera.width)
    rgb = np.ascontiguousarray(np.reshape(rgba, (*shape, 4))[:, :, :3], dtype=np.uint8)
    seg = np.reshape(seg, shape)
    depth = _linear_depth(np.reshape(zbuf, shape), camera.near, camera.far)
    depth[seg < 0] = 0.0
    return Frame(rgb=rgb, depth=depth, instances=_instance_mask(seg, scene))


def _linear_depth(zbuf: np.ndarray, near: float, far: float) -> np.ndarray:
    """OpenGL depth buffer (H, W) in [0, 1] -> (H, W) float32 z-depth in metres.

    float32 throughout: the buffer is float32 already, and at 1 m the result is good to
    ~1e-6 m, far below the 1e-4 m depth PNG quantum.
    """
    z = np.asarray(zbuf, dtype=np.float32)
    return np.float32(far * near) / (np.float32(far) - np.float32(far - near) * z)


def _instance_mask(seg: np.ndarray, scene: SimScene) -> np.ndarray:
    """pybullet segmentation (H, W) body ids (-1 = none) -> (H, W) uint16 object ids."""
    top = max([o.body_id for o in scene.objects] + list(scene.static_ids) + [int(seg.max()), 0])
    lut = np.zeros(top + 2, dtype=np.uint16)
    for obj in scene.objects:
        lut[obj.body_id + 1] = obj.object_id
    return lut[seg + 1]


@dataclass(frozen=True)
class ObjectView:
    """How one object appears in a frame.

    visible_px: its pixels in the instance mask. silhouette_px: area (pixels) of its
    unoccluded silhouette on the image plane, including any part outside the image.
    visibility: visible_px / silhouette_px, clipped to [0, 1] (0 when the silhouette is
    empty): pixels beyond the border count as hidden. in_frame: the fraction of the
    silhouette inside the image, in [0, 1]. truncated: the image border cuts the object
    (``in_frame < 1``). bbox_2d: x0, y0, x1, y1 pixels of the visible mask, half-open;
    zeros when unseen.
    """

    visible_px: int
    silhouette_px: float
    visibility: float
    bbox_2d: tuple[int, int, int, int]
    in_frame: float = 1.0
    truncated: bool = False


def object_views(
    camera: Camera, scene: SimScene, instances: np.ndarray, centres: np.ndarray, quats: np.ndarray
) -> list[ObjectView]:
    """One ``ObjectView`` per object of ``scene.objects`` (same order).

    instances: (H, W) uint16 from ``render``; centres (N, 3) metres and quats (N, 4) xyzw,
    world: the box poses from ``scene.poses()``.
    """
    counts = np.bincount(
        instances.ravel(), minlength=max([o.object_id for o in scene.objects], default=0) + 1
    )
    views = []
    for obj, centre, quat in zip(scene.objects, centres, quats, strict=True):
        points = Rotation.from_quat(quat).apply(obj.spec.silhouette_points()) + centre
        uv, _ = camera.project(points)
        views.append(_view(uv, instances, obj.object_id, int(counts[obj.object_id])))
    return views


def _view(uv: np.ndarray, instances: np.ndarray, object_id: int, visible: int) -> ObjectView:
    h, w = instances.shape
    hull = cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    silhouette = polygon_area(hull)
    inside = polygon_area(clip_polygon(hull, w, h))
    in_frame = min(1.0, inside / silhouette) if silhouette > 0 else 0.0
    truncated = bool(silhouette > 0 and inside < silhouette * (1.0 - TRUNCATION_TOLERANCE))
    bbox = (0, 0, 0, 0)
    if visible > 0:
        x0, y0 = np.floor(uv.min(axis=0)).astype(int) - _ROI_PAD
        x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + _ROI_PAD
        roi = (max(x0, 0), max(y0, 0), min(x1, w), min(y1, h))
        bbox = _mask_bbox(instances, object_id, roi, visible)
    visibility = min(1.0, visible / silhouette) if silhouette > 0 else 0.0
    return ObjectView(visible, silhouette, float(visibility), bbox, float(in_frame), truncated)


def clip_polygon(poly: np.ndarray, width: int, height: int) -> np.ndarray:
    """Convex polygon (K, 2) pixels clipped to the image [0, width] x [0, height]
    (Sutherland-Hodgman); (K', 2), possibly empty."""
    for axis, bound, keep_below in (
        (0, 0.0, False),
        (0, width, True),
        (1, 0.0, False),
        (1, height, True),
    ):
        if len(poly) == 0:
            break
        inside = poly[:, axis] <= bound if keep_below else poly[:, axis] >= bound
        out = []
        for i in range(len(poly)):
            a, b = poly[i - 1], poly[i]
            if inside[i - 1] != inside[i]:
                t = (bound - a[axis]) / (b[axis] - a[axis])
                out.append(a + t * (b - a))
            if inside[i]:
                out.append(b)
        poly = np.array(out).reshape(-1, 2)
    return poly


def polygon_area(poly: np.ndarray) -> float:
    """Area (pixels^2) of a simple polygon (K, 2) by the shoelace formula; 0 if K < 3."""
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _mask_bbox(
    instances: np.ndarray, object_id: int, roi: tuple[int, int, int, int], visible: int
) -> tuple[int, int, int, int]:
    """Half-open pixel box of ``instances == object_id``, searched inside ``roi`` first.

    Falls back to the whole image when the ROI holds fewer than ``visible`` pixels (the
    rasterised silhouette missed part of the rendered object).
    """
    x0, y0, x1, y1 = roi
    mask = instances[y0:y1, x0:x1] == object_id
    if int(np.count_nonzero(mask)) != visible:
        x0, y0 = 0, 0
        mask = instances == object_id
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    return (int(x0 + cols[0]), int(y0 + rows[0]), int(x0 + cols[-1] + 1), int(y0 + rows[-1] + 1))
