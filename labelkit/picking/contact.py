"""Where on the believed pick face the cup aims (``PickConfig.point``).

``face_centre``: the centre of the believed box's most upward face (a box's top; for a
bottle, the top of its bounding box, which may lie over nothing flat).

``best_seal`` (``aim_point``): a deterministic grid of ``contact_grid`` x
``contact_grid`` candidate points on the believed face, inset so that the sealing line
stays inside it, each scored by the test the attempt's seal will run
(``seal.seal_failure``), on the true shape by ray casts along the approach axis:

1. the first contact: the highest hit (along the axis) of rays through the candidate,
   the lip's outer ring and the sealing line; the object that ray meets must be the
   target (a neighbour met first is ``contact_other``);
2. the seal: every point of the sealing line meets the target within the mounted cup's
   stroke of that first contact (the bellows close on it);
3. the load: among candidates that seal, the one nearest the centre of mass across the
   axis (the least peeling moment), then nearest the face centre.

The point aimed at is the candidate at its first contact's height, on the true surface,
so the guarded approach starts its travel from the surface the cup will meet. A face
where no candidate seals keeps its centre. Only a policy that names its object (a
privileged policy) knows the true shape; an image policy's detection is scored on the
plan's depth image instead (``sensed_contact.sensed_aim``). Frames: world, z up, metres.
No random draws.
"""

from __future__ import annotations

import numpy as np

from labelkit.picking.catalogue import Cup
from labelkit.picking.config import PickConfig
from labelkit.picking.geometry import disc_offsets
from labelkit.picking.targets import Target
from labelkit.picking.world import EvalWorld
from priors.rotations import quat_to_matrix

RAY_LENGTH = 0.3
"""Scoring rays start this far (m) out from the believed face along the axis..."""
RAY_DEPTH = 0.1
"""...and end this far (m) behind it (a surface under a bounding box's top)."""
LIP_RAYS = 16
"""Points on the lip's outer ring (the body that touches first)."""


def face_frame(target: Target) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(centre (3,), normal (3,), u (3,), v (3,)) of the believed most upward face, world;
    u and v are the box axes spanning it, with half-sides folded in (u, v scaled by the
    face's half side lengths, m)."""
    rot = quat_to_matrix(np.asarray(target.quat))
    k = int(np.argmax(np.abs(rot[2])))
    sign = 1.0 if rot[2, k] >= 0 else -1.0
    normal = rot[:, k] * sign
    centre = np.asarray(target.center, dtype=np.float64) + normal * float(target.extent[k]) / 2
    i, j = (a for a in range(3) if a != k)
    u = rot[:, i] * float(target.extent[i]) / 2.0
    v = rot[:, j] * float(target.extent[j]) / 2.0
    return centre, normal, u, v


def candidates(target: Target, cup: Cup, n: int) -> np.ndarray:
    """(n * n, 3) m, world: candidate contact points on the believed face, inset by the
    sealing line's radius (a side no wider than the line gives its centre alone); the
    face centre first, then the grid row by row."""
    centre, _, u, v = face_frame(target)
    steps = np.linspace(-1.0, 1.0, n) if n > 1 else np.zeros(1)
    out = [centre]
    for a in steps:
        for b in steps:
            du = _inset(u, cup.seal_radius) * a
            dv = _inset(v, cup.seal_radius) * b
            out.append(centre + du + dv)
    return np.asarray(out)


def _inset(half: np.ndarray, radius: float) -> np.ndarray:
    length = float(np.linalg.norm(half))
    if length <= radius:
        return np.zeros(3)
    return half * (length - radius) / length


def score(world: EvalWorld, body_id: int, point: np.ndarray, axis: np.ndarray, cup: Cup,
          seal_rays: int) -> float | None:  # fmt: skip
    """Height (m, along ``axis`` from ``point``) of the first contact when the cup aimed at
    ``point`` would seal on ``body_id``, or None when it would not (module docs, 1-2)."""
    lip = disc_offsets(axis, cup.lip_radius, LIP_RAYS)[1:]
    ring = disc_offsets(axis, cup.seal_radius, seal_rays)[1:]
    offsets = np.vstack([np.zeros((1, 3)), lip, ring]) + point
    starts = offsets + axis * RAY_LENGTH
    ends = offsets - axis * RAY_DEPTH
    # rayTestBatch tuples: 0 = body id (-1 none), 3 = hit position (m)
    hits = world.client.rayTestBatch(starts.tolist(), ends.tolist())
    heights = np.array([np.dot(np.asarray(h[3]) - point, axis) if h[0] != -1 else -np.inf
                        for h in hits])  # fmt: skip
    bodies = [h[0] for h in hits]
    first = int(np.argmax(heights))
    if not np.isfinite(heights[first]) or bodies[first] != body_id:
        return None
    top = float(heights[first])
    seal = slice(1 + LIP_RAYS, None)
    on_target = all(b == body_id for b in bodies[seal])
    if not on_target or float(np.max(top - heights[seal])) > cup.stroke:
        return None
    return top


def aim_point(world: EvalWorld, target: Target, cup: Cup, cfg: PickConfig) -> np.ndarray | None:
    """(3,) m, world: the contact point ``best_seal`` aims at on ``target``'s believed
    face with ``cup`` mounted, or None for the face centre (``face_centre``, a detection,
    or no candidate that seals)."""
    if cfg.point != "best_seal" or target.object_id not in world.objects:
        return None
    obj = world.objects[target.object_id]
    centre, normal, _, _ = face_frame(target)
    axis = normal if cfg.approach == "normal" else np.array([0.0, 0.0, 1.0])
    com = np.asarray(world.pose(target.object_id)[0])
    best, best_key = None, None
    for p in candidates(target, cup, cfg.contact_grid):
        top = score(world, obj.body_id, p, axis, cup, cfg.seal_rays)
        if top is None:
            continue
        point = p + axis * top
        across = (point - com) - np.dot(point - com, axis) * axis
        key = (round(float(np.linalg.norm(across)), 6), float(np.linalg.norm(p - centre)))
        if best_key is None or key < best_key:
            best, best_key = point, key
    return best
