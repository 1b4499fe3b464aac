"""The per-frame arrays of a box fit and the point sets taken from one instance's crop.

``FitFrame`` holds what every object fit of a frame shares (filled depth, masks, K, the
table plane, T_wc, the scene's points). The helpers turn a mask crop (its top-left pixel
(r0, c0) in the full image) into (N, 3) float64 camera-frame points, metres: all of them
(``crop_points``), those past the height and depth gates (``gated_points``), the top
face's connected region (``face_region``), the footprint without mixed-depth edge
pixels (``edge_free_footprint``), and a voxel-downsampled, outlier-free cloud
(``clean_cloud``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from generators.real.fitconfig import FitConfig
from generators.real.frames import mask_bbox
from generators.real.plane import Plane, backproject
from generators.real.support import ScenePoints


@dataclass
class FitFrame:
    """Per-frame arrays shared by the object fits."""

    depth: np.ndarray  # (H, W) float32 metres, filled, 0 outside [min, max] depth
    raw_valid: np.ndarray  # (H, W) bool, the sensor's own valid pixels
    instances: np.ndarray  # (H, W) uint16
    k: np.ndarray  # (3, 3)
    plane: Plane
    t_wc: np.ndarray  # (4, 4)
    e1: np.ndarray  # (3,) in-plane axes, camera frame
    e2: np.ndarray
    scene: ScenePoints  # the frame's sensor points, for what lies under each object


def crop_mask(mask: np.ndarray, pad: int) -> tuple[tuple[int, int], np.ndarray] | None:
    x0, y0, x1, y1 = (int(v) for v in mask_bbox(mask))
    if x1 == 0:
        return None
    h, w = mask.shape
    r0, c0 = max(0, y0 - pad), max(0, x0 - pad)
    r1, c1 = min(h, y1 + pad), min(w, x1 + pad)
    return (r0, c0), mask[r0:r1, c0:c1]


def gated_points(sel: np.ndarray, r0: int, c0: int, frame: FitFrame, cfg: FitConfig) -> np.ndarray:
    """(N, 3) camera points of the selected crop pixels that pass the height and depth gates."""
    points = crop_points(sel, r0, c0, frame)
    if not len(points):  # no valid depth under the mask: nothing to gate (and no median)
        return points
    z = points[:, 2]
    keep = (frame.plane.height(points) >= cfg.min_height_m) & (
        np.abs(z - np.median(z)) <= cfg.depth_gate_m
    )
    return points[keep]


def crop_points(sel: np.ndarray, r0: int, c0: int, frame: FitFrame) -> np.ndarray:
    """(N, 3) camera points of the ``sel`` pixels of the crop whose top-left pixel is (r0, c0)."""
    rows, cols = np.nonzero(sel)
    return backproject(frame.depth, frame.k, rows + r0, cols + c0)


def clean_cloud(points: np.ndarray, cfg: FitConfig) -> np.ndarray:
    """Voxel-downsample and drop statistical outliers: (N, 3) -> (M, 3) camera frame."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud = cloud.voxel_down_sample(cfg.voxel_m)
    if len(cloud.points) > cfg.outlier_neighbors:
        cloud, _ = cloud.remove_statistical_outlier(cfg.outlier_neighbors, cfg.outlier_std_ratio)
    return np.asarray(cloud.points)


def edge_free_footprint(
    sel: np.ndarray,
    depth: np.ndarray,
    r0: int,
    c0: int,
    frame: FitFrame,
    cfg: FitConfig,
    cloud: np.ndarray,
) -> np.ndarray:
    """(N, 3) footprint points of an object without a top face: the gated ``sel`` pixels
    whose 3 x 3 neighbourhood spans at most ``edge_jump_m`` of depth (mixed-depth pixels
    along silhouette edges stretch a footprint along the view rays); ``cloud`` when too
    few remain."""
    kernel = np.ones((3, 3), np.uint8)
    high = cv2.dilate(depth, kernel)
    low = cv2.erode(np.where(depth > 0, depth, np.float32(1e6)).astype(np.float32), kernel)
    steady = (high - low) <= cfg.edge_jump_m
    points = gated_points(sel & steady, r0, c0, frame, cfg)
    if len(points) < cfg.min_points:
        return cloud
    kept = clean_cloud(points, cfg)
    return kept if len(kept) >= cfg.min_points else cloud


def face_region(
    mask: np.ndarray,
    depth: np.ndarray,
    r0: int,
    c0: int,
    face: Plane,
    frame: FitFrame,
    cfg: FitConfig,
) -> np.ndarray:
    """(N, 3) camera points of the top face: on its plane, inside the mask, largest connected part."""
    sel = mask & (depth > 0)
    rows, cols = np.nonzero(sel)
    points = crop_points(sel, r0, c0, frame)
    on = np.abs(face.height(points)) <= cfg.face_distance_m
    image = np.zeros(mask.shape, np.uint8)
    image[rows[on], cols[on]] = 1
    count, comps, stats, _ = cv2.connectedComponentsWithStats(image, connectivity=8)
    if count <= 1:
        return points[:0]
    largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return points[on & (comps[rows, cols] == largest)]


def disk(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
