"""One pick attempt, step-capped, with an outcome code.

Procedure (at the simulation's fixed step; every loop is capped in steps):

1. **Checks before moving** (no simulation). ``out_of_workspace`` if the target's centre
   is outside W. The pick point is aimed at the centre of the target's most upward box
   face; 1 + ``rim_rays`` rays are cast straight down, one through the aim point and the
   others on the cup's rim around it. ``not_exposed`` if the central ray's first hit is
   not the target, or a rim ray's first hit is another body at or above the central hit
   (less ``occluder_tolerance``): something would meet the cup before the target does.
   Rim rays that fall past the target's edge onto something lower are allowed (a narrow
   face under a wide cup). ``surface_tilt`` if the central hit's normal is more than
   ``max_surface_tilt_deg`` from vertical. The central hit is the **pick point**.
2. **Pre-pick**: the cup is placed ``prepick_clearance`` above the pick point and one
   step is run; any contact is ``collision_at_prepick``.
3. **Approach** straight down at ``approach_speed`` for at most ``approach_travel``.
   The first contact decides: only the target -> attach; anything else (another object,
   the table) -> ``contact_other``; no contact within the travel -> ``no_contact``.
4. **Attach and lift** at ``lift_speed`` to max(``lift_height``, pile top +
   ``lift_above_pile``). A seal gap over ``seal_tolerance`` during the lift -> ``dropped``.
5. **Success test**: the suction constraint still holds, the target rose at least
   ``lift_fraction`` of the commanded lift, and the stored contact point on the target's
   surface is within ``seal_tolerance`` of the cup tip. The object is then removed.

The cup then returns to its park pose (the end effector's start) by teleporting, so the
next observation sees the robot at its start pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from generators.sim.scene import TIME_STEP
from generators.workspace import WORKSPACE_HALF_EXTENT, WORKSPACE_MIN_Z
from labelkit.closed_loop.config import PickConfig
from labelkit.closed_loop.geometry import rim_offsets, top_face
from labelkit.closed_loop.suction import SuctionCup
from labelkit.closed_loop.world import EvalWorld

SUCCESS = "success"
NOT_EXPOSED = "not_exposed"
SURFACE_TILT = "surface_tilt"
OUT_OF_WORKSPACE = "out_of_workspace"
COLLISION_AT_PREPICK = "collision_at_prepick"
CONTACT_OTHER = "contact_other"
NO_CONTACT = "no_contact"
DROPPED = "dropped"
OUTCOMES = (
    SUCCESS,
    NOT_EXPOSED,
    SURFACE_TILT,
    OUT_OF_WORKSPACE,
    COLLISION_AT_PREPICK,
    CONTACT_OTHER,
    NO_CONTACT,
    DROPPED,
)
PRECHECK_OUTCOMES = (NOT_EXPOSED, SURFACE_TILT, OUT_OF_WORKSPACE)
"""Failures decided before the robot moves: the scene is untouched, nothing to settle."""

RAY_START_ABOVE_PILE = 0.05
"""Rays start this far (m) above the pile top and end this far below the table top."""

TABLE_BODY = -1
"""Object id used in ``PickResult.touched`` for the table (and any non-object body)."""


@dataclass
class PickResult:
    """The outcome of one attempt on ``target`` (an object id).

    pick_point: (3,) float64 m world, the central ray's hit on the target (NaN if none).
    touched: object ids the cup touched at first contact (``TABLE_BODY`` for non-objects).
    rise: how far (m) the target's centre rose during the lift (0 if not lifted).
    seal_gap: contact point to cup tip (m) at the end of the lift (inf if not attached).
    steps: simulation steps the attempt ran.
    """

    target: int
    outcome: str
    pick_point: np.ndarray
    steps: int = 0
    touched: list[int] = field(default_factory=list)
    rise: float = 0.0
    seal_gap: float = float("inf")

    @property
    def success(self) -> bool:
        return self.outcome == SUCCESS


def in_workspace(point: np.ndarray) -> bool:
    """Whether a world point (3,) m lies in the reachable workspace W."""
    return bool(
        max(abs(point[0]), abs(point[1])) <= WORKSPACE_HALF_EXTENT and point[2] >= WORKSPACE_MIN_Z
    )


@dataclass
class _Exposure:
    outcome: str | None
    point: np.ndarray
    tilt_deg: float


def check_exposure(world: EvalWorld, target: int, cfg: PickConfig) -> _Exposure:
    """The pre-motion checks (step 1 of the module docs); ``outcome`` None means go."""
    center, quat = world.pose(target)
    nan = np.full(3, np.nan)
    if not in_workspace(center):
        return _Exposure(OUT_OF_WORKSPACE, nan, 0.0)
    aim, _ = top_face(center, quat, world.objects[target].extent)
    hits = _cast_down(world, aim[:2], cfg)
    body = world.objects[target].body_id
    if hits[0][0] != body:
        return _Exposure(NOT_EXPOSED, nan, 0.0)
    point = np.array(hits[0][3])
    for hit in hits[1:]:
        if hit[0] not in (body, -1) and hit[3][2] >= point[2] - cfg.occluder_tolerance:
            return _Exposure(NOT_EXPOSED, point, 0.0)
    normal_z = abs(float(hits[0][4][2]))
    tilt = math.degrees(math.acos(min(1.0, normal_z)))
    if tilt > cfg.max_surface_tilt_deg:
        return _Exposure(SURFACE_TILT, point, tilt)
    return _Exposure(None, point, tilt)


def _cast_down(world: EvalWorld, xy: np.ndarray, cfg: PickConfig) -> list:
    """First hits of vertical rays through ``xy`` and the cup rim around it.

    rayTestBatch tuples: 0 = body id (-1 none), 3 = hit position (m), 4 = hit normal.
    """
    top = world.pile_top() + RAY_START_ABOVE_PILE
    offsets = rim_offsets(cfg.cup_radius, cfg.rim_rays) + xy
    starts = [[x, y, top] for x, y in offsets]
    ends = [[x, y, -RAY_START_ABOVE_PILE] for x, y in offsets]
    return list(world.client.rayTestBatch(starts, ends))


def attempt_pick(world: EvalWorld, cup: SuctionCup, target: int, park: np.ndarray) -> PickResult:
    """Attempt to pick object ``target``; the cup ends parked with its tip at ``park`` (3,) m.

    On success the target is removed from ``world``. The caller settles the scene.
    """
    cfg = cup.cfg
    exposure = check_exposure(world, target, cfg)
    if exposure.outcome is not None:
        return PickResult(target, exposure.outcome, exposure.point)
    result = _execute(world, cup, target, exposure.point, world.pile_top())
    cup.release()
    cup.teleport(park)
    if result.success:
        world.remove(target)
    return result


def _execute(
    world: EvalWorld, cup: SuctionCup, target: int, point: np.ndarray, pile_top: float
) -> PickResult:
    """Pre-pick, approach, attach and lift (steps 2-5); the cup may still hold the target."""
    cfg = cup.cfg
    c = world.client
    dt = TIME_STEP
    tip = point + np.array([0.0, 0.0, cfg.prepick_clearance])
    cup.teleport(tip)
    c.stepSimulation()
    steps = 1
    if cup.touching():
        return PickResult(target, COLLISION_AT_PREPICK, point, steps, _ids(world, cup.touching()))
    step_down = cfg.approach_speed * dt
    for _ in range(math.ceil(cfg.approach_travel / step_down)):
        tip = tip - np.array([0.0, 0.0, step_down])
        cup.command(tip)
        c.stepSimulation()
        steps += 1
        touching = cup.touching()
        if touching:
            break
    else:
        return PickResult(target, NO_CONTACT, point, steps)
    body = world.objects[target].body_id
    touched = _ids(world, touching)
    if touching != {body}:
        return PickResult(target, CONTACT_OTHER, point, steps, touched)
    cup.attach(body)
    return _lift(world, cup, target, point, pile_top, steps, touched, dt)


def _lift(
    world: EvalWorld,
    cup: SuctionCup,
    target: int,
    point: np.ndarray,
    pile_top: float,
    steps: int,
    touched: list[int],
    dt: float,
) -> PickResult:
    cfg = cup.cfg
    c = world.client
    start_z = float(world.pose(target)[0][2])
    tip = cup.tip()
    goal = max(cfg.lift_height, pile_top + cfg.lift_above_pile)
    commanded = max(goal - tip[2], 0.0)
    step_up = cfg.lift_speed * dt
    for _ in range(math.ceil(commanded / step_up)):
        tip = np.array([tip[0], tip[1], min(tip[2] + step_up, goal)])
        cup.command(tip)
        c.stepSimulation()
        steps += 1
        if cup.seal_gap() > cfg.seal_tolerance:
            rise = float(world.pose(target)[0][2]) - start_z
            return PickResult(target, DROPPED, point, steps, touched, rise, cup.seal_gap())
    rise = float(world.pose(target)[0][2]) - start_z
    gap = cup.seal_gap()
    ok = (
        cup.held is not None and rise >= cfg.lift_fraction * commanded and gap <= cfg.seal_tolerance
    )
    outcome = SUCCESS if ok else DROPPED
    return PickResult(target, outcome, point, steps, touched, rise, gap)


def _ids(world: EvalWorld, bodies: set[int]) -> list[int]:
    """Sorted object ids of touched bodies; ``TABLE_BODY`` for the table or other bodies."""
    ids = {world.object_of_body(b) for b in bodies}
    return sorted(TABLE_BODY if i is None else i for i in ids)
