"""Depth frames of simple solids on a table, by point splatting (tests and benchmarks).

``render_solids`` draws oriented boxes (at any pose: on the table, on each other,
hanging, leaning) and open bowls (a frustum-shaped wall with a floor) on an infinite
table at world z = 0, seen by a pinhole camera looking at ``target`` from ``eye``.
Each solid's surface is sampled densely (spacing well under a pixel's footprint) and
z-buffered into the image; the table's depth is exact (ray-plane). The result is a
clean ``Sample`` with instance masks, K, T_wc, the end-effector start and the
import-time object records (boxes NaN, as ``generators.real.frames`` makes them), so
``generators.real.boxfit`` fits it like an imported frame. No randomness.

World frame: z up, metres. Camera frame: OpenCV. Quaternions xyzw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from generators.real.frames import initial_objects
from generators.real.masks import InstanceMasks
from schemas.records import HELD, Sample

SPACING_M = 0.0007
"""Surface sample spacing (m): under half a pixel's footprint at 1 m with fx = 600."""


@dataclass(frozen=True)
class Solid:
    """One object. kind ``box``: extent = full edges (m) along its own axes, centre and
    quat_xyzw its pose (world). kind ``bowl``: extent = (bottom diameter, top diameter,
    height), centre = the middle of its bottom disk, upright; ``wall_m`` its thickness.
    held: the frame's metadata names it held by the robot."""

    kind: str
    center: tuple[float, float, float]
    extent: tuple[float, float, float]
    quat_xyzw: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    wall_m: float = 0.004
    held: bool = False


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """T_wc (4, 4) of an OpenCV camera at ``eye`` (3,) looking at ``target`` (3,), world z up."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    t = np.eye(4)
    t[:3, :3] = np.column_stack([x, y, z])
    t[:3, 3] = eye
    return t


def box_surface(solid: Solid, spacing: float = SPACING_M) -> np.ndarray:
    """(N, 3) world points on the six faces of a box solid."""
    half = 0.5 * np.asarray(solid.extent, dtype=np.float64)
    faces = []
    for axis in range(3):
        a, b = [i for i in range(3) if i != axis]
        ua = np.arange(-half[a], half[a] + 1e-9, spacing)
        ub = np.arange(-half[b], half[b] + 1e-9, spacing)
        ga, gb = np.meshgrid(ua, ub, indexing="ij")
        for sign in (-1.0, 1.0):
            face = np.zeros((ga.size, 3))
            face[:, a], face[:, b], face[:, axis] = ga.ravel(), gb.ravel(), sign * half[axis]
            faces.append(face)
    local = np.concatenate(faces)
    rot = Rotation.from_quat(solid.quat_xyzw).as_matrix()
    return local @ rot.T + np.asarray(solid.center)


def bowl_surface(solid: Solid, spacing: float = SPACING_M) -> np.ndarray:
    """(N, 3) world points of a bowl: outer and inner walls, rim, floor and base."""
    r0, r1 = solid.extent[0] / 2, solid.extent[1] / 2
    height, wall = solid.extent[2], solid.wall_m
    parts = []
    for inset, z_lo in ((0.0, 0.0), (wall, wall)):  # outer wall, inner wall
        zs = np.arange(z_lo, height + 1e-9, spacing)
        for z in zs:
            r = r0 + (r1 - r0) * z / height - inset
            phi = np.arange(0.0, 2 * math.pi, spacing / r)
            parts.append(np.column_stack([r * np.cos(phi), r * np.sin(phi), np.full(phi.size, z)]))
    for z, r_in, r_out in ((height, r1 - wall, r1), (wall, 0.0, r0 - wall), (0.0, 0.0, r0)):
        for r in np.arange(r_in, r_out + 1e-9, spacing):  # rim, floor, base
            phi = np.arange(0.0, 2 * math.pi, spacing / max(r, spacing))
            parts.append(np.column_stack([r * np.cos(phi), r * np.sin(phi), np.full(phi.size, z)]))
    return np.concatenate(parts) + np.asarray(solid.center)


def render_solids(
    solids: list[Solid],
    eye: tuple[float, float, float] = (0.0, -0.6, 0.75),
    target: tuple[float, float, float] = (0.0, 0.0, 0.0),
    width: int = 640,
    height: int = 480,
    focal_px: float = 600.0,
    sample_id: str = "real-easy-s0000000-t00-solids",
) -> Sample:
    """A clean frame of ``solids`` (ids 1 .. N in order) on the table; see the module docstring."""
    k = np.array([[focal_px, 0, (width - 1) / 2], [0, focal_px, (height - 1) / 2], [0, 0, 1.0]])
    t_wc = look_at(np.asarray(eye, dtype=np.float64), np.asarray(target, dtype=np.float64))
    depth = _table_depth(k, t_wc, width, height)
    labels = np.zeros((height, width), np.uint16)
    for idx, solid in enumerate(solids, start=1):
        world = box_surface(solid) if solid.kind == "box" else bowl_surface(solid)
        _splat(world, idx, k, t_wc, depth, labels)
    rgb = np.full((height, width, 3), 128, np.uint8)
    rgb[labels > 0] = (200, 60, 60)
    ids = tuple(range(1, len(solids) + 1))
    objects = initial_objects(InstanceMasks(labels=labels, ids=ids), depth, {})
    objects = [
        replace(o, fit_flags=(HELD,)) if s.held else o for o, s in zip(objects, solids, strict=True)
    ]
    return Sample(
        sample_id=sample_id,
        scene_id=sample_id.rsplit("-t", 1)[0],
        step=0,
        source="real",
        difficulty="easy",
        split="test",
        seed=0,
        rgb=rgb,
        depth=depth.astype(np.float32),
        instances=labels,
        intrinsics=k,
        cam_to_world=t_wc,
        ee_pose=np.array([0.3, -0.3, 0.4, 0.0, 0.0, 0.0, 1.0]),
        objects=objects,
    )


def _table_depth(k: np.ndarray, t_wc: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W) float64 depth (m, along the optical axis) of the plane z = 0; 0 where unseen."""
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    rays = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones(u.shape)], -1)
    dz = rays @ t_wc[:3, :3].T  # (H, W, 3) world directions of rays with unit camera z
    t = -t_wc[2, 3] / np.where(np.abs(dz[..., 2]) > 1e-9, dz[..., 2], np.nan)
    return np.where(np.isfinite(t) & (t > 0), t, 0.0)


def _splat(
    world: np.ndarray,
    idx: int,
    k: np.ndarray,
    t_wc: np.ndarray,
    depth: np.ndarray,
    labels: np.ndarray,
) -> None:
    """Z-buffer the (N, 3) world points of solid ``idx`` into depth / labels, in place."""
    cam = (world - t_wc[:3, 3]) @ t_wc[:3, :3]  # (N, 3) camera frame
    z = cam[:, 2]
    front = z > 1e-3
    u = np.rint(k[0, 0] * cam[front, 0] / z[front] + k[0, 2]).astype(np.int64)
    v = np.rint(k[1, 1] * cam[front, 1] / z[front] + k[1, 2]).astype(np.int64)
    z = z[front]
    h, w = depth.shape
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    flat = v[ok] * w + u[ok]
    best = np.full(h * w, np.inf)
    np.minimum.at(best, flat, z[ok])
    best = best.reshape(h, w)
    current = np.where(depth > 0, depth, np.inf)
    nearer = best < current
    depth[nearer] = best[nearer]
    labels[nearer] = idx
