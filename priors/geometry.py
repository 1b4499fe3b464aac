"""Oriented-box geometry, vectorised over the N boxes of a scene.

A box is its centre ``c`` (3,), rotation ``R`` (3, 3) whose columns are the box axes in
world, and full edge lengths ``e`` (3,). Its *half-axes* are ``h_m = (e_m / 2) R[:, m]``,
so the box is the zonotope ``{c + sum_m t_m h_m : |t_m| <= 1}``.

Footprints. The projection of a box on the table plane z = 0 (the paper's A_i) is the
2D zonotope spanned by the projected half-axes ``g_m = h_m[:2]``: a convex polygon with
at most six vertices. We always return exactly six vertices, counter-clockwise, starting
at ``c - g_1 - g_2 - g_3`` with the generators sorted by direction angle in [0, pi); when a
box axis is vertical its generator is zero and two consecutive vertices coincide (a
zero-length edge), so the array needs no padding and every consumer can stay
vectorised. The six vertices are the convex hull of the eight projected corners.

World frame: z up, table top at z = 0, metres. Quaternions are xyzw; the rotation math
lives in ``priors.rotations``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import priors.rotations as rotations
from priors.rotations import quat_to_matrix
from schemas.records import ObjectArrays

__all__ = ["BoxGeometry", "box_corners", "box_geometry", "quat_to_matrix", "rim_offsets"]

FOOTPRINT_VERTICES = 6
"""Vertices per footprint polygon (a projected box is a zonotope with three generators)."""


@dataclass(frozen=True)
class BoxGeometry:
    """Derived geometry of N oriented boxes (all world frame, metres).

    centers: (N, 3) float64. rotations: (N, 3, 3) float64, columns = box axes.
    extents: (N, 3) float64 full edges. half_axes: (N, 3, 3) float64,
        ``half_axes[n, m]`` = the m-th half-axis vector (e_m / 2 along axis m).
    footprint_generators: (N, 3, 2) float64, the projected half-axes, each flipped to a
        direction angle in [0, pi) and sorted by that angle (zero for a vertical axis).
    footprint_angles: (N, 3) float64 radians in [0, pi), the generators' angles.
    footprints: (N, 6, 2) float64, footprint polygon vertices, counter-clockwise.
    z_max: (N,) float64, height of each box's topmost point.
    """

    centers: np.ndarray
    rotations: np.ndarray
    extents: np.ndarray
    half_axes: np.ndarray
    footprint_generators: np.ndarray
    footprint_angles: np.ndarray
    footprints: np.ndarray
    z_max: np.ndarray

    @property
    def count(self) -> int:
        return int(self.centers.shape[0])


def box_geometry(objects: ObjectArrays) -> BoxGeometry:
    """All derived box geometry of a scene; validates shapes and finite, positive extents."""
    return box_geometry_from_arrays(objects.centers, objects.quats, objects.extents)


def box_geometry_from_arrays(
    centers: np.ndarray, quats: np.ndarray, extents: np.ndarray
) -> BoxGeometry:
    """Like ``box_geometry`` from raw arrays: centers (N, 3) m, quats (N, 4) xyzw, extents (N, 3) m."""
    centers, quats, extents = _validated(centers, quats, extents)
    rotations = quat_to_matrix(quats)
    half_axes = half_axis_vectors(rotations, extents)
    generators, angles = footprint_generators(half_axes)
    return BoxGeometry(
        centers=centers,
        rotations=rotations,
        extents=extents,
        half_axes=half_axes,
        footprint_generators=generators,
        footprint_angles=angles,
        footprints=zonotope_polygon(centers[:, :2], generators),
        z_max=centers[:, 2] + np.abs(half_axes[:, :, 2]).sum(axis=1),
    )


def _validated(
    centers: np.ndarray, quats: np.ndarray, extents: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    centers = np.asarray(centers, dtype=np.float64)
    quats = np.asarray(quats, dtype=np.float64)
    extents = np.asarray(extents, dtype=np.float64)
    n = centers.shape[0] if centers.ndim == 2 else -1
    for name, arr, width in (("centers", centers, 3), ("quats", quats, 4), ("extents", extents, 3)):
        if arr.shape != (n, width):
            raise ValueError(f"{name}: expected shape (N, {width}) with N = {n}, got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name}: contains non-finite values")
    if np.any(extents <= 0.0):
        raise ValueError("extents: every edge length must be > 0")
    if np.any(np.linalg.norm(quats, axis=1) < 1e-12):
        raise ValueError("quats: zero-norm quaternion")
    return centers, quats, extents


def half_axis_vectors(rotations: np.ndarray, extents: np.ndarray) -> np.ndarray:
    """(N, 3, 3) float64 metres: row m of box n is its m-th axis scaled by half its edge."""
    return np.swapaxes(rotations, 1, 2) * (0.5 * extents)[:, :, None]


def box_corners(geometry: BoxGeometry) -> np.ndarray:
    """The 8 corners of each box, (N, 8, 3) float64 metres, world frame
    (``priors.rotations.box_corners``, the one home of the corner order)."""
    return rotations.box_corners(geometry.centers, geometry.rotations, geometry.extents)


def footprint_generators(half_axes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Projected half-axes of each box, canonicalised and sorted by direction angle.

    half_axes: (N, 3, 3) float64 metres. Returns generators (N, 3, 2) float64 metres,
    each flipped (the zonotope is symmetric, so the sign is free) to point into the upper
    half plane, angle in [0, pi), and sorted by that angle; and the angles (N, 3) radians.
    """
    g = half_axes[:, :, :2].copy()
    flip = (g[..., 1] < 0.0) | ((g[..., 1] == 0.0) & (g[..., 0] < 0.0))
    g[flip] *= -1.0
    angles = np.arctan2(g[..., 1], g[..., 0])
    order = np.argsort(angles, axis=1, kind="stable")
    return (
        np.take_along_axis(g, order[:, :, None], axis=1),
        np.take_along_axis(angles, order, axis=1),
    )


def zonotope_polygon(centers_2d: np.ndarray, generators: np.ndarray) -> np.ndarray:
    """Vertices of 2D zonotopes, counter-clockwise, batched over leading dimensions.

    centers_2d: (..., 2) float64. generators: (..., K, 2) float64 with direction angles in
    [0, pi), sorted. Returns (..., 2K, 2) float64: starting at ``c - sum g``, the edges are
    ``2 g_1, ..., 2 g_K, -2 g_1, ..., -2 g_K``; zero generators give repeated vertices.
    """
    edges = 2.0 * np.concatenate([generators, -generators], axis=-2)  # (..., 2K, 2)
    start = centers_2d - generators.sum(axis=-2)  # (..., 2)
    steps = np.cumsum(edges[..., :-1, :], axis=-2)  # (..., 2K - 1, 2)
    return np.concatenate([start[..., None, :], start[..., None, :] + steps], axis=-2)


def polygon_area(vertices: np.ndarray) -> np.ndarray:
    """Shoelace area of closed polygons, vertices (..., V, 2) in order; returns (...) m^2 (CCW > 0)."""
    x, y = vertices[..., 0], vertices[..., 1]
    return 0.5 * (x * np.roll(y, -1, axis=-1) - np.roll(x, -1, axis=-1) * y).sum(axis=-1)


def tilt_degrees(rotations: np.ndarray) -> np.ndarray:
    """(N,) float64 degrees in [0, 54.74]: angle between world z and the closest box axis.

    rotations: (N, 3, 3), columns = box axes. A box lying on any face has tilt 0 (the
    angle ignores which face is up and ignores yaw).
    """
    closest = np.abs(rotations[:, 2, :]).max(axis=1)
    return np.degrees(np.arccos(np.clip(closest, 0.0, 1.0)))


def top_face_area(rotations: np.ndarray, extents: np.ndarray) -> np.ndarray:
    """(N,) float64 m^2: area of the face whose normal is closest to world z.

    The face normal to axis m has area ``e_a * e_b`` over the two other edges. Ties
    (an axis at 45 degrees between two candidates) take the lower axis index.
    """
    up_axis = np.argmax(np.abs(rotations[:, 2, :]), axis=1)  # (N,)
    return extents.prod(axis=1) / extents[np.arange(extents.shape[0]), up_axis]


def rim_offsets(radius: float, count: int) -> np.ndarray:
    """(1 + count, 2) float64 xy offsets (m): the centre, then ``count`` points on a circle
    of ``radius`` (m). The sample points of a suction cup's disc, or of a sphere's shadow."""
    angles = 2.0 * np.pi * np.arange(count) / count
    rim = radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    return np.vstack([np.zeros((1, 2)), rim])
