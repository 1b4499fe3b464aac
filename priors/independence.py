"""Independence prior: exact distances between footprints, and ``is_isolated``.

The paper's d(A_i, A_j) = inf ||p_i - p_j|| over p_i in A_i, p_j in A_j equals the
distance from the origin to the Minkowski difference A_j - A_i. Both footprints are 2D
zonotopes (``priors.geometry``), so the difference is again a zonotope: centre
c_j - c_i, generators = the three of A_i together with the three of A_j. Its boundary is
a 12-gon whose edges are those six generators sorted by angle (then negated), so each
pair costs one sort of six angles and twelve point-to-segment distances, all pairs at
once in arrays of shape (6, P).

Boundary semantics: footprints are closed sets. Overlapping or touching footprints have
distance 0 (exactly 0 when the arithmetic is exact, e.g. axis-aligned boxes on dyadic
coordinates; otherwise touching may come out as a rounding-sized positive number). ``is_isolated[i]`` holds when ``min_j d(A_i, A_j) >= tau``; with a
single object the minimum over an empty set is +inf, so a lone object is isolated.
"""

from __future__ import annotations

import numpy as np

from priors.geometry import BoxGeometry


def footprint_distance_matrix(geometry: BoxGeometry) -> np.ndarray:
    """(N, N) float64 metres: exact footprint distances; symmetric, 0 when touching or
    overlapping, +inf on the diagonal (an object is not its own neighbour)."""
    n = geometry.count
    rows, cols = np.triu_indices(n, k=1)
    out = np.full((n, n), np.inf)
    d = pair_footprint_distances(geometry, rows, cols)
    out[rows, cols] = d
    out[cols, rows] = d
    return out


def pair_footprint_distances(geometry: BoxGeometry, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(P,) float64 metres: exact distance between footprints ``a[p]`` and ``b[p]``.

    a, b: (P,) int indices into the scene's boxes.
    """
    # (3, 3, N): quantity (angle, g_x, g_y), generator, object; gathered per pair below.
    per_object = np.stack(
        [
            geometry.footprint_angles.T,
            geometry.footprint_generators[:, :, 0].T,
            geometry.footprint_generators[:, :, 1].T,
        ]
    )
    pairs = np.concatenate([per_object[:, :, a], per_object[:, :, b]], axis=1)  # (3, 6, P)
    order = np.argsort(pairs[0], axis=0, kind="stable")  # (6, P), generators by angle
    gx = np.take_along_axis(pairs[1], order, axis=0)
    gy = np.take_along_axis(pairs[2], order, axis=0)
    centre = np.stack(
        [
            geometry.centers[b, 0] - geometry.centers[a, 0],
            geometry.centers[b, 1] - geometry.centers[a, 1],
        ]
    )  # (2, P)
    return origin_to_zonotope_distance(centre, gx, gy)


def origin_to_zonotope_distance(centre: np.ndarray, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """Distance from (0, 0) to P closed 2D zonotopes, 0 when inside or on the boundary.

    centre: (2, P) float64. gx, gy: (K, P) float64, the generators' x and y components,
    each with direction angle in [0, pi), sorted along axis 0. Returns (P,) float64.

    The boundary, walked counter-clockwise from ``v_0 = c - sum g``, has the edges
    ``2 g_1 .. 2 g_K`` (starts v_0 .. v_{K-1}) and then their mirror images through the
    centre c. The distance from the origin to a mirrored edge equals the distance from
    2c to the original one, so only the first K edges are built and two query points,
    0 and 2c, are measured against them. The pair axis is last so that every step is a
    row-wise operation on contiguous arrays (reductions over a short last axis are slow).
    """
    ex = 2.0 * gx  # (K, P) edge vectors
    ey = 2.0 * gy
    vx = np.empty(ex.shape)  # (K, P) edge start points, C order (rows contiguous)
    vy = np.empty(ey.shape)
    vx[0] = centre[0] - gx.sum(axis=0)
    vy[0] = centre[1] - gy.sum(axis=0)
    for k in range(1, ex.shape[0]):
        np.add(vx[k - 1], ex[k - 1], out=vx[k])
        np.add(vy[k - 1], ey[k - 1], out=vy[k])
    inverse_length2 = 1.0 / np.where(ex * ex + ey * ey > 0.0, ex * ex + ey * ey, np.inf)
    nearest2 = np.full(ex.shape[1], np.inf)
    inside = np.ones(ex.shape[1], dtype=bool)
    for qx, qy in ((0.0, 0.0), (2.0 * centre[0], 2.0 * centre[1])):
        wx = qx - vx  # (K, P) from each edge start to the query point
        wy = qy - vy
        # Parameter of the edge point closest to the query, clamped to the segment.
        t = (wx * ex + wy * ey) * inverse_length2
        np.clip(t, 0.0, 1.0, out=t)
        cx = wx - t * ex
        cy = wy - t * ey
        np.minimum(nearest2, (cx * cx + cy * cy).min(axis=0), out=nearest2)
        # The query lies left of (or on) every counter-clockwise edge <=> inside.
        inside &= np.all(ex * wy - ey * wx >= 0.0, axis=0)
    return np.where(inside, 0.0, np.sqrt(nearest2))


def isolation(distances: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-object nearest footprint distance and isolation flag.

    distances: (N, N) float64 metres from ``footprint_distance_matrix``. threshold: tau, m.
    Returns min_distance (N,) float64 metres (+inf for a lone object) and is_isolated (N,)
    bool, ``min_distance >= threshold`` (a gap of exactly tau counts as isolated).
    """
    min_distance = distances.min(axis=1, initial=np.inf)
    return min_distance, min_distance >= threshold
