"""Local-optimality prior: ``is_local_highest`` by an exact prism-box intersection test.

The paper's V_above(o_i) = {(x, y, z) : (x, y) in A_i, z > z_max_i} is an upward prism
over the footprint. Box k *blocks* box i when B_k meets that prism.

Boundary semantics (documented choice): box k blocks box i only when it enters the
prism's *interior*, i.e. B_k contains a point with (x, y) strictly inside A_i and
z > z_max_i; equivalently the two bodies overlap with positive volume. So

- a box whose top is exactly at z_max_i (a neighbour of equal height) does not block;
- a tall box standing face to face beside box i (touching the prism's side) does not block;
- a box resting on top of box i (its bottom face at z_max_i) blocks;
- ties in z_max never block, so the highest box of any scene is always topmost, and two
  coincident boxes are both topmost.

The test is the separating-axis theorem on the Minkowski difference D = B_k - P_i,
where P_i is the prism's closure. B_k is a zonotope (three half-axes h_m) and P_i is the
zonotope of its bottom face (three horizontal generators G_j = (g_j, 0) at height
z_max_i) plus the ray along +z. D is a polyhedron whose facet normals are cross products
of two of the seven directions {h_1..3, G_1..3, z}; with z itself that gives 22 candidate
axes. For an axis n the support of D is

    h_D(n) = n . delta + R + (+inf if n_z < 0),   R = sum_m |n . h_m| + sum_j |n . G_j|

(the ray makes D unbounded along -z), with delta = c_k - (c_i,x, c_i,y, z_max_i). The
interiors are disjoint iff some candidate n has h_D(n) <= 0 or h_D(-n) <= 0, i.e.
``n . delta <= -R`` with n_z >= 0, or ``n . delta >= R`` with n_z <= 0. These tests are
invariant to the length of n, so the axes stay unnormalised; cross products of
(nearly) parallel directions vanish, carry no information and are skipped (a zero axis
would otherwise "separate" everything). Only pairs whose footprints meet (distance 0)
and with z_max_k > z_max_i can block; the axis test runs on those pairs only, which also
makes "isolated implies topmost" hold by construction.
"""

from __future__ import annotations

import numpy as np

from priors.geometry import BoxGeometry

_PARALLEL_TOLERANCE = 1e-12
"""Cross products shorter than this fraction of |a| |b| count as parallel (no axis)."""

_PAIRS = np.triu_indices(7, k=1)
"""The 21 unordered pairs of the seven directions of D."""


def blocked_matrix(geometry: BoxGeometry, footprint_distances: np.ndarray) -> np.ndarray:
    """(N, N) bool: ``blocked[i, k]`` when box k enters the open prism above box i.

    footprint_distances: (N, N) float64 metres, from
    ``priors.independence.footprint_distance_matrix`` (used to prune pairs that cannot
    block: disjoint footprints, or k not higher than i). The diagonal is False.
    """
    n = geometry.count
    z_max = geometry.z_max
    candidate = (footprint_distances == 0.0) & (z_max[None, :] > z_max[:, None])
    rows, cols = np.nonzero(candidate)
    blocked = np.zeros((n, n), dtype=bool)
    blocked[rows, cols] = pair_prism_box_overlap(geometry, rows, cols)
    return blocked


def local_highest(blocked: np.ndarray) -> np.ndarray:
    """(N,) bool: no other box enters the prism above the object."""
    return ~blocked.any(axis=1)


def pair_prism_box_overlap(geometry: BoxGeometry, prism: np.ndarray, box: np.ndarray) -> np.ndarray:
    """(P,) bool: box ``box[p]`` overlaps the open prism above box ``prism[p]``.

    prism, box: (P,) int indices into the scene. Exact up to float rounding; see the
    module docstring for the axis set and the boundary semantics. Arrays keep the pair
    axis last, (rows, P), so that each step is a contiguous row-wise operation.
    """
    half = geometry.half_axes[box]  # (P, 3, 3): pair, axis m, xyz
    floor = geometry.footprint_generators[prism]  # (P, 3, 2): pair, generator j, xy
    p = prism.shape[0]
    # The seven directions of D (rows): world z, the box's half-axes, the floor generators.
    dx = np.concatenate([np.zeros((1, p)), half[:, :, 0].T, floor[:, :, 0].T])  # (7, P)
    dy = np.concatenate([np.zeros((1, p)), half[:, :, 1].T, floor[:, :, 1].T])
    dz = np.concatenate([np.ones((1, p)), half[:, :, 2].T, np.zeros((3, p))])
    ax, ay, az, valid = _candidate_axes(dx, dy, dz)  # (22, P) each

    delta = geometry.centers[box] - geometry.centers[prism]  # (P, 3)
    delta_z = geometry.centers[box, 2] - geometry.z_max[prism]
    along = ax * delta[:, 0] + ay * delta[:, 1] + az * delta_z  # (22, P)
    radius = np.zeros_like(along)
    for g in range(1, 7):  # the six generators (direction 0 is the ray)
        radius += np.abs(ax * dx[g] + ay * dy[g] + az * dz[g])
    # Axis oriented up (az > 0): only h_D(n) can be <= 0; oriented down: only h_D(-n);
    # horizontal: either. Scaling n does not change the signs, so axes stay unnormalised.
    separating = ((az >= 0.0) & (along <= -radius)) | ((az <= 0.0) & (along >= radius))
    return ~np.any(separating & valid, axis=0)


def _candidate_axes(
    dx: np.ndarray, dy: np.ndarray, dz: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Candidate separating axes of D from its seven directions (rows of dx, dy, dz).

    dx, dy, dz: (7, P) float64, direction 0 = world z. Returns the axis components
    ax, ay, az (22, P) float64, unnormalised (world z, then the 21 pairwise cross
    products), and valid (22, P) bool: False where a cross product of (nearly)
    parallel directions vanishes.
    """
    first, second = _PAIRS
    ax = np.concatenate([dx[:1], dy[first] * dz[second] - dz[first] * dy[second]])
    ay = np.concatenate([dy[:1], dz[first] * dx[second] - dx[first] * dz[second]])
    az = np.concatenate([dz[:1], dx[first] * dy[second] - dy[first] * dx[second]])
    norm2 = dx * dx + dy * dy + dz * dz  # (7, P)
    scale2 = np.concatenate([norm2[:1], norm2[first] * norm2[second]])
    valid = ax * ax + ay * ay + az * az > _PARALLEL_TOLERANCE**2 * scale2
    return ax, ay, az, valid
