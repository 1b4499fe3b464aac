"""The pre-motion plan of one attempt: the box the cup aims at, the checks before moving
and the approach geometry (steps 0-2 of ``attempt``'s procedure).

World frame, z up, metres; quaternions xyzw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from labelkit.picking.config import PickConfig
from labelkit.picking.geometry import disc_offsets, pick_faces
from labelkit.picking.outcomes import NOT_EXPOSED, OUT_OF_WORKSPACE, SURFACE_TILT
from labelkit.picking.targets import Target
from labelkit.picking.world import EvalWorld
from priors.rotations import quat_to_matrix
from priors.workspace import in_workspace

RAY_LENGTH = 1.0
"""Cover rays start this far (m) from the pick face along the approach axis..."""
RAY_BEYOND = 0.05
"""...and end this far (m) behind the face."""

PREPICK_GAP = 0.01
"""The pre-pick tip is at least this far (m) beyond the highest cover of the face."""


@dataclass
class Approach:
    """The pre-motion plan of one attempt (step 1-2 of the module docs).

    outcome: a refusal code, or None to go. point: (3,) m world, the pick point (NaN
    when out of the workspace). axis: (3,) unit vector, world, from the face out along
    the approach. tilt_deg: the axis's (or, vertical cup, the face's) angle from
    vertical. standoff: pre-pick distance (m) of the tip from the point along the axis.
    covered: a cover ray's first hit was another body above the face plane.
    """

    outcome: str | None
    point: np.ndarray
    axis: np.ndarray
    tilt_deg: float = 0.0
    standoff: float = 0.0
    covered: bool = False


def believed_target(world: EvalWorld, target: int | Target, cfg: PickConfig) -> Target:
    """The box the cup aims at: a ``Target``'s own box (``aim = "plan"``, or a detection),
    or the named object's true pose now (an object id, or ``aim = "live"``)."""
    if isinstance(target, Target):
        if cfg.aim == "plan" or target.object_id is None:
            return target
        target = target.object_id
    center, quat = world.pose(target)
    return Target(center, quat, np.asarray(world.objects[target].extent), target)


def plan_approach(
    world: EvalWorld,
    target: Target,
    cfg: PickConfig,
    lip_radius: float | None = None,
    point: np.ndarray | None = None,
    face: tuple[np.ndarray, np.ndarray] | None = None,
) -> Approach:
    """The pre-motion checks and the approach geometry (steps 1-2 of the module docs),
    on the believed box ``target``. ``lip_radius``: m, the mounted cup's outer lip, the
    cover rays' rim (None: the tool's first cup). ``point``: (3,) m world, the contact
    point aimed at on the pick face (None: the face's centre; ``contact.aim_point``).
    ``face``: the pick point (3,) m and outward unit normal (3,), world, to aim at
    instead of the box's most upward face (the surface pick, ``surface.refine_face``);
    it takes precedence over ``point``; the standoff and cover rays follow from it."""
    center, quat = target.center, target.quat
    up = np.array([0.0, 0.0, 1.0])
    if not in_workspace(center)[0]:
        return Approach(OUT_OF_WORKSPACE, np.full(3, np.nan), up)
    if face is not None:
        point, normal = (np.asarray(v, dtype=np.float64) for v in face)
    else:
        centre, normal = pick_face(center, quat, target.extent)
        point = centre if point is None else np.asarray(point, dtype=np.float64)
    radius = cfg.cups()[0].lip_radius if lip_radius is None else lip_radius
    tilt = math.degrees(math.acos(min(1.0, float(normal[2]))))
    if cfg.approach == "normal":
        axis, limit = normal, cfg.max_approach_tilt_deg
    else:
        axis, limit = up, cfg.max_surface_tilt_deg
    if tilt > limit:
        return Approach(SURFACE_TILT, point, axis, tilt)
    if cfg.aim == "live" and target.object_id is not None:
        covers = _cover_heights(world, target.object_id, point, axis, cfg, radius)
    else:
        covers = _clearance_heights(world, point, axis, cfg, radius)
    covered = bool(covers)
    if covered and cfg.refuse_not_exposed:
        return Approach(NOT_EXPOSED, point, axis, tilt, covered=True)
    standoff = max([cfg.prepick_clearance] + [h + PREPICK_GAP for h in covers])
    return Approach(None, point, axis, tilt, standoff, covered)


def pick_face(
    center: np.ndarray, quat: np.ndarray, extent: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Centre (3,) m world and outward unit normal (3,) of the box face most upward
    (``geometry.pick_faces`` of one box)."""
    centres, normals = pick_faces(center, quat_to_matrix(quat), extent)
    return centres[0], normals[0]


def _cover_heights(
    world: EvalWorld,
    target: int,
    point: np.ndarray,
    axis: np.ndarray,
    cfg: PickConfig,
    radius: float,
) -> list[float]:
    """Heights (m, along ``axis`` above the face plane) of the other bodies that the
    cover rays meet first; empty when the face is clear under the whole cup.

    The central ray must reach the target; a rim ray may pass the target's edge onto
    something below the face plane (a narrow face under a wide cup).
    """
    body = world.objects[target].body_id
    heights = []
    for k, (hit_body, height) in enumerate(_cover_hits(world, point, axis, cfg, radius)):
        if hit_body in (body, -1):
            continue
        if k == 0 or height >= -cfg.occluder_tolerance:
            heights.append(max(height, 0.0))
    return heights


def _cover_hits(
    world: EvalWorld, point: np.ndarray, axis: np.ndarray, cfg: PickConfig, radius: float
) -> list[tuple[int, float]]:
    """(first body hit, -1 for none; its height in m along ``axis`` above the face plane)
    of each cover ray: the central one through ``point``, then ``rim_rays`` on the cup's
    rim (``radius``, m), cast along the axis from ``RAY_LENGTH`` out to ``RAY_BEYOND``
    behind the face."""
    offsets = disc_offsets(axis, radius, cfg.rim_rays) + point  # (1 + R, 3)
    starts = offsets + axis * RAY_LENGTH
    ends = offsets - axis * RAY_BEYOND
    # rayTestBatch tuples: 0 = body id (-1 none), 3 = hit position (m)
    hits = world.client.rayTestBatch(starts.tolist(), ends.tolist())
    return [(hit[0], float(np.dot(np.asarray(hit[3]) - point, axis))) for hit in hits]


def _clearance_heights(
    world: EvalWorld, point: np.ndarray, axis: np.ndarray, cfg: PickConfig, radius: float
) -> list[float]:
    """Heights (m, along ``axis`` above the believed face plane) of whatever the cover
    rays meet first above that plane, the target included: the robot knows only the box
    it believes in, so the pre-pick pose is placed beyond anything in the cup's column
    (an object that moved up, a neighbour over the face). Empty when nothing is above."""
    hits = _cover_hits(world, point, axis, cfg, radius)
    return [h for body, h in hits if body != -1 and h > cfg.occluder_tolerance]
