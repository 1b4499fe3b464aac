"""One pick attempt, step-capped, with an outcome code (``outcomes``).

Steps 0-2 are planned before anything moves (``approach``); steps 3-6 are simulated
here. Procedure (at the simulation's fixed step; every loop is capped in steps):

0. **The aimed box.** Under ``PickConfig.aim = "plan"`` (default) the cup aims at the
   box the plan believes in (``targets.Target``: the truth at planning time for a GT
   policy, a prediction or a fitted box for an image policy); under ``"live"``, or for a
   bare object id, at the named object's true pose now. Steps 1-3 read only that box.
1. **Checks before moving** (no simulation). ``out_of_workspace`` if the box's centre
   is outside W. The **cup** is chosen from the tool (``tool.cup_preference``: the
   largest whose sealing line fits the believed face and, mass known, holds it) and
   mounted. The **pick point** is the centre of the box's most upward face
   (``point = "face_centre"``) or the best-sealing contact point on it
   (``"best_seal"``; the first cup in the preference with one): scored on the true
   shape for a named object (``contact.aim_point``), on the plan's depth image for a
   detection given a ``SurfaceView`` (``sensed_contact.sensed_aim``).
   The **approach axis** is that face's normal (``PickConfig.approach = "normal"``, a 6D
   approach: the cup's axis, and so the end effector's orientation, follows the face) or
   world +z (``"vertical"``). ``surface_tilt`` if the axis would be further from vertical
   than the reach limit (``max_approach_tilt_deg``; ``max_surface_tilt_deg`` for the
   vertical cup, whose seal fails on tilted faces). These are the only refusals by
   default: they depend on the target's own pose alone. Under the surface pick
   (``refine = "surface"``, an image policy's detection, given its ``SurfaceView``) the
   pick point and the normal are the sensed surface's about that point
   (``surface.refine_face``).
2. **Cover test**: 1 + ``rim_rays`` rays are cast along the axis onto the face, one
   through the pick point and the others on the cup's rim around it. A ray whose first
   hit is another body at or above the face plane (less ``occluder_tolerance``) means
   something lies between the cup and the face. With ``refuse_not_exposed`` that is a
   ``not_exposed`` refusal; by default the pick goes ahead physically and the rays only
   place the pre-pick pose beyond what covers the face (so the cup never starts inside
   a body).
3. **Pre-pick**: the cup, oriented along the axis, is placed ``prepick_clearance`` (or
   just beyond the highest cover) from the pick point along the axis; where the cup would
   overlap a neighbour there (the rays sample the rim and can miss a corner), it is placed
   ``prepick_fallback_clearance`` out instead, and meets that neighbour on its way in as
   a longer approach would. One step is run; any contact is ``collision_at_prepick``.
4. **Approach** along the axis at ``approach_speed``, for at most the pre-pick distance
   plus ``approach_travel - prepick_clearance``. The first contact decides. One object
   alone, the named target or (a detection, no name) whatever object it is -> the seal
   test (``seal.seal_failure``): the seal forms, or the attempt is ``no_seal`` with its
   reason (an edge, a face narrower than the sealing line, a tilted or curved surface)
   and the cup pushes ``press_depth`` further and retreats. Another object than the
   named one -> ``contact_other``: with ``on_wrong_contact = "lift"`` (default) and a
   seal on it (a real cup grips whatever closes it), it is lifted as in step 5 and let
   go at the top, so it falls back on the scene (``"bin"``: carried out of the
   scene, removed and logged as a wrong pick, ``PickResult.binned``); otherwise
   (several bodies, no seal, a static body such as a tray's wall met before the
   believed face, or ``"stop"``) the cup pushes on and retreats. Only the support, met
   at or past the believed face, or no contact within the travel -> ``missed`` (the
   aimed box was not there: a stale pose, a false positive);
   under ``aim = "live"`` the earlier codes, ``contact_other`` and ``no_contact``.
5. **Attach and lift** straight up, accelerating at ``lift_accel`` to ``lift_speed``, to
   max(``lift_height``, pile top + ``lift_above_pile``); pulling a target out from under
   others drags them physically. Every step the seal's load is tested
   (``seal.load_failure``): a pull beyond the vacuum's force, a shear beyond the lip's
   friction or a peeling moment -> ``seal_lost`` with the reason, and the object falls.
   A seal gap over ``seal_tolerance`` (the constraint gave way) -> ``dropped``. With
   ``lift_mode = "clear"`` (default) the lift is stepped only until the target hangs free
   above the pile; the rest of it is free motion that cannot change the outcome.
6. **Success test** (``success_rule``): ``physical``: the suction constraint still holds,
   the target rose at least ``lift_fraction`` of the commanded lift (or, ``clear`` lift,
   hangs free above the pile), and the stored contact point on the target's surface is
   within ``seal_tolerance`` of the cup tip. ``paper``: the seal held and the cup tip is
   within ``paper_tolerance`` (0.05 m) of the target's pose (its centre) at the end of
   the lift. The object is then removed.

The cup then returns to its park pose (the end effector's start) by teleporting, so the
next observation sees the robot at its start pose.
"""

from __future__ import annotations

import math

import numpy as np

from generators.sim.static import TIME_STEP
from labelkit.picking.approach import Approach, believed_target, pick_face, plan_approach
from labelkit.picking.config import PickConfig, PickMotion
from labelkit.picking.contact import aim_point
from labelkit.picking.geometry import quat_z_to
from labelkit.picking.outcomes import (
    COLLISION_AT_PREPICK,
    CONTACT_OTHER,
    DROPPED,
    MISSED,
    NO_CONTACT,
    NO_SEAL,
    SEAL_LOST,
    SUCCESS,
    TABLE_BODY,
    PickResult,
)
from labelkit.picking.seal import load_failure, seal_failure
from labelkit.picking.sensed_contact import sensed_aim
from labelkit.picking.suction import SuctionCup
from labelkit.picking.surface import SurfaceView, refine_face
from labelkit.picking.targets import Target
from labelkit.picking.tool import CupChoice, cup_preference, face_sides
from labelkit.picking.world import EvalWorld


def attempt_pick(
    world: EvalWorld,
    cup: SuctionCup,
    target: int | Target,
    park: np.ndarray,
    cfg: PickConfig,
    surface: SurfaceView | None = None,
    refine: str | None = None,
) -> PickResult:
    """Attempt a pick under ``cfg`` (its motion and rules; the cup is the tool); the cup
    ends parked with its tip at ``park`` (3,) m.

    ``target``: an object id (aimed at its true pose now) or a plan ``Target`` (aimed at
    its believed box under ``aim = "plan"``). ``surface``: what the robot sensed, given
    for a detection (the caller decides when: an image policy's attempt). ``refine``:
    that policy's aim (default ``cfg.refine``); under ``surface`` the pick point and
    normal are read from the sensed surface (``surface.refine_face``) and
    ``PickResult.refine`` logs them against the believed ones. Under ``point =
    "best_seal"`` the contact point is chosen on it (``sensed_contact.sensed_aim``),
    whatever the refine. On success the object picked is removed from ``world``. The
    caller settles the scene.
    """
    aim = believed_target(world, target, cfg)
    choice, point = _choose(world, aim, cfg, surface)
    changed = cup.mount(choice.cup)
    refined = None
    if surface is not None and (cfg.refine if refine is None else refine) == "surface":
        centre, normal = pick_face(aim.center, aim.quat, aim.extent)
        centre = centre if point is None else point
        refined = refine_face(surface, centre, normal, choice.cup.seal_radius,
                              cfg.max_approach_tilt_deg)  # fmt: skip
    face = None if refined is None else (refined.point, refined.normal)
    plan = plan_approach(world, aim, cfg, choice.cup.lip_radius, point, face)
    log = None if refined is None else refined.to_json()
    if plan.outcome is not None:
        return PickResult(aim.object_id, plan.outcome, plan.point, tilt_deg=plan.tilt_deg,
                          covered=plan.covered, cup=choice.cup.name, cup_changed=changed,
                          refine=log)  # fmt: skip
    result = _execute(world, cup, aim.object_id, plan, world.pile_top(), cfg)
    result.tilt_deg, result.covered, result.refine = plan.tilt_deg, plan.covered, log
    result.cup, result.cup_changed = choice.cup.name, changed
    cup.release()
    cup.teleport(park)
    if result.success:
        world.remove(result.object)
    elif result.binned:
        world.remove(result.object)  # carried to the bin: out of the scene, not a pick
    return result


def _choose(
    world: EvalWorld, aim: Target, cfg: PickConfig, surface: SurfaceView | None
) -> tuple[CupChoice, np.ndarray | None]:
    """(the cup to mount, the contact point to aim at or None for the face centre):
    the tool's preferred cup (``tool.cup_preference``); under ``best_seal`` the first
    cup in that order with a contact point that seals, on the true shape for a named
    object (``contact.aim_point``) or on ``surface`` for a detection
    (``sensed_contact.sensed_aim``)."""
    prefs = cup_preference(cfg, face_sides(aim), _known_mass(world, aim), cfg.lift_accel)
    named = aim.object_id in world.objects
    if cfg.point != "best_seal" or (not named and surface is None):
        return prefs[0], None
    for choice in prefs:
        if named:
            point = aim_point(world, aim, choice.cup, cfg)
        else:
            sensed = sensed_aim(surface, aim, choice.cup, cfg)
            point = None if sensed is None else sensed.point
        if point is not None:
            return choice, point
    return prefs[0], None


def _known_mass(world: EvalWorld, aim: Target) -> float | None:
    """kg: the mass the policy knows, the named object's (a privileged policy); None
    for a detection."""
    oid = aim.object_id
    return float(world.objects[oid].mass) if oid in world.objects else None


def _execute(
    world: EvalWorld,
    cup: SuctionCup,
    target: int | None,
    plan: Approach,
    pile_top: float,
    cfg: PickConfig,
) -> PickResult:
    """Pre-pick, approach, seal and lift (steps 3-6); the cup may still hold the target.
    ``target``: the object the plan named, or None for a detection."""
    c = world.client
    point, axis = plan.point, plan.axis
    standoff = plan.standoff
    tip = point + axis * standoff
    cup.teleport(tip, quat_z_to(axis))
    if cfg.prepick_fallback_clearance > standoff:
        c.performCollisionDetection()  # contacts at the placed pose, without a step
        if cup.touching():
            standoff = cfg.prepick_fallback_clearance
            tip = point + axis * standoff
            cup.teleport(tip, quat_z_to(axis))
    c.stepSimulation()
    steps = 1
    if cup.touching():
        return PickResult(target, COLLISION_AT_PREPICK, point, steps, _ids(world, cup.touching()))
    step = cfg.approach_speed * TIME_STEP
    travel = standoff + cfg.approach_travel - cfg.prepick_clearance
    for _ in range(math.ceil(travel / step)):
        tip = tip - axis * step
        cup.command(tip)
        c.stepSimulation()
        steps += 1
        touching = cup.touching()
        if touching:
            break
    else:
        missed = NO_CONTACT if cfg.aim == "live" else MISSED
        return PickResult(target, missed, point, steps)
    touched = _ids(world, touching)
    only = world.object_of_body(next(iter(touching))) if len(touching) == 1 else None
    reached = float(np.dot(cup.tip() - point, axis)) <= cfg.occluder_tolerance
    if only is None and len(touching) == 1 and cfg.aim == "plan" and reached:
        # the support alone, at or past the believed face: nothing was where the box was
        steps += _press_on(cup, tip, axis, cfg)
        return PickResult(target, MISSED, point, steps, touched)
    if only is None or (target is not None and only != target):
        if cfg.on_wrong_contact in ("lift", "bin") and only is not None:
            grip = next(iter(touching))
            if _seal_fails(world, cup, grip) is None:
                cup.attach(grip)
                wrong = _lift(world, cup, only, point, pile_top, steps, touched, cfg)
                held = wrong.outcome == SUCCESS
                if cfg.lift_mode == "clear" and held:
                    top = max(cfg.lift_height, pile_top + cfg.lift_above_pile)
                    wrong.rise += _hoist(world, cup, grip, top, cfg.lift_speed)
                cup.release()  # "lift": the wrong object falls back on the scene
                return PickResult(target, CONTACT_OTHER, point, wrong.steps, touched,
                                  wrong.rise, object=only,
                                  binned=held and cfg.on_wrong_contact == "bin")  # fmt: skip
        steps += _press_on(cup, tip, axis, cfg)
        return PickResult(target, CONTACT_OTHER, point, steps, touched, object=only)
    body = world.objects[only].body_id
    reason = _seal_fails(world, cup, body)
    if reason is not None:
        steps += _press_on(cup, tip, axis, cfg)
        return PickResult(target, NO_SEAL, point, steps, touched, object=only, reason=reason)
    cup.attach(body)
    result = _lift(world, cup, only, point, pile_top, steps, touched, cfg)
    result.target = target
    return result


def _seal_fails(world: EvalWorld, cup: SuctionCup, body_id: int) -> str | None:
    """The seal model's reason the cup cannot seal on ``body_id`` now (None: it seals,
    and always under ``seal = "rigid"``)."""
    return seal_failure(world, cup, body_id) if cup.tool.seal == "model" else None


def _press_on(cup: SuctionCup, tip: np.ndarray, axis: np.ndarray, cfg: PickConfig) -> int:
    """Keep pushing ``press_depth`` along the approach after a wrong contact; steps run."""
    step = cfg.approach_speed * TIME_STEP
    n = math.ceil(cfg.press_depth / step) if cfg.press_depth > 0 else 0
    for _ in range(n):
        tip = tip - axis * step
        cup.command(tip)
        cup.client.stepSimulation()
    return n


def _lift(
    world: EvalWorld,
    cup: SuctionCup,
    target: int,
    point: np.ndarray,
    pile_top: float,
    steps: int,
    touched: list[int],
    cfg: PickConfig,
) -> PickResult:
    """Lift the held ``target`` straight up (step 5) and judge it (step 6).

    With ``lift_mode = "clear"`` the stepping stops once the target hangs free above the
    pile (``_Clearance``) and the success test reads that moment: under the physical
    rule a target held while it hangs free is lifted (it has left everything it rested
    on), whatever fraction of the full lift that took; the paper's rule measures the cup
    tip to the centre, which the rest of a free lift would not change.
    """
    c = world.client
    start_z = float(world.pose(target)[0][2])
    tip = cup.tip()
    goal = max(cfg.lift_height, pile_top + cfg.lift_above_pile)
    commanded = max(goal - tip[2], 0.0)
    clearance = _Clearance(world, target, cup, goal, cfg) if cfg.lift_mode == "clear" else None
    freed = False
    for dz in _lift_steps(commanded, cfg):
        tip = np.array([tip[0], tip[1], min(tip[2] + dz, goal)])
        cup.command(tip)
        c.stepSimulation()
        steps += 1
        if cup.seal_gap() > cfg.seal_tolerance:
            rise = float(world.pose(target)[0][2]) - start_z
            return PickResult(target, DROPPED, point, steps, touched, rise, cup.seal_gap(),
                              object=target)  # fmt: skip
        lost = load_failure(cup) if cup.tool.seal == "model" else None
        if lost is not None:
            rise = float(world.pose(target)[0][2]) - start_z
            cup.release()  # the vacuum gives way: the object falls
            return PickResult(target, SEAL_LOST, point, steps, touched, rise, object=target,
                              reason=lost)  # fmt: skip
        if clearance is not None and clearance.free():
            freed = True
            break
    centre = world.pose(target)[0]
    rise = float(centre[2]) - start_z
    gap = cup.seal_gap()
    ee_to_object = float(np.linalg.norm(cup.tip() - centre))
    held = cup.held is not None and gap <= cfg.seal_tolerance
    if cfg.success_rule == "paper":
        ok = held and ee_to_object < cfg.paper_tolerance
    else:
        ok = held and (freed or rise >= cfg.lift_fraction * commanded)
    outcome = SUCCESS if ok else DROPPED
    return PickResult(target, outcome, point, steps, touched, rise, gap,
                      ee_to_object=ee_to_object, object=target)  # fmt: skip


def _lift_steps(commanded: float, cfg: PickConfig):
    """Per-step rises (m) of a lift of ``commanded`` m: from rest up to ``lift_speed`` at
    ``lift_accel`` (at once when 0), then at that speed."""
    step_up = cfg.lift_speed * TIME_STEP
    if cfg.lift_accel <= 0.0:
        for _ in range(math.ceil(commanded / step_up)):
            yield step_up
        return
    done, k = 0.0, 0
    while done < commanded:
        k += 1
        dz = min(cfg.lift_accel * k * TIME_STEP, cfg.lift_speed) * TIME_STEP
        done += dz
        yield dz


class _Clearance:
    """Whether a held object hangs free with nothing above it (the ``clear`` lift's stop).

    Free: for ``clear_hold_steps`` consecutive steps it touches nothing but the cup, and
    a grid of ``CLEAR_RAYS`` x ``CLEAR_RAYS`` vertical rays over its axis-aligned
    footprint, cast from ``clear_margin`` above its top up to the lift's target, meets no
    other object first (the cup, above it, may be met). Moving straight up from there,
    it can touch nothing: objects that rested on it would still touch it, and anything
    it could hit on the way lies in that column.
    """

    def __init__(
        self, world: EvalWorld, target: int, cup: SuctionCup, goal: float, cfg: PickMotion
    ) -> None:
        self.client = world.client
        self.body = world.objects[target].body_id
        self.cup = cup.body_id
        self.cfg = cfg
        self.goal = goal
        self.calm = 0

    def free(self) -> bool:
        c = self.client
        others = [p for p in c.getContactPoints(bodyA=self.body) if p[2] != self.cup]
        if others:
            self.calm = 0
            return False
        self.calm += 1
        if self.calm < self.cfg.clear_hold_steps:
            return False
        lo, hi = c.getAABB(self.body)
        u = (np.arange(CLEAR_RAYS) + 0.5) / CLEAR_RAYS
        xs = lo[0] + u * (hi[0] - lo[0])
        ys = lo[1] + u * (hi[1] - lo[1])
        z0 = hi[2] + self.cfg.clear_margin
        z1 = max(self.goal + (hi[2] - lo[2]), z0 + 1e-3)
        starts = [[x, y, z0] for x in xs for y in ys]
        ends = [[x, y, z1] for x in xs for y in ys]
        # rayTestBatch tuples: index 0 = the first body hit (-1 none)
        return all(h[0] in (-1, self.cup, self.body) for h in c.rayTestBatch(starts, ends))


CLEAR_RAYS = 5
"""Rays per side of the ``clear`` lift's overhead test (25 rays; the smallest box side,
3 cm, is wider than their spacing on a footprint up to 15 cm across)."""


def _hoist(world: EvalWorld, cup: SuctionCup, body: int, goal: float, speed: float) -> float:
    """Carry the cup and the object it holds straight up to z = ``goal`` (tip) without
    stepping, moving up at ``speed`` (m/s, the lift's: what the rest of a free lift would
    leave); returns the height (m) added."""
    c = world.client
    dz = goal - float(cup.tip()[2])
    if dz <= 0:
        return 0.0
    velocity = [0.0, 0.0, speed]
    for b in (cup.body_id, body):
        pos, quat = c.getBasePositionAndOrientation(b)
        c.resetBasePositionAndOrientation(b, [pos[0], pos[1], pos[2] + dz], quat)
        c.resetBaseVelocity(b, velocity, [0.0, 0.0, 0.0])
    cup.command(cup.tip())
    return dz


def _ids(world: EvalWorld, bodies: set[int]) -> list[int]:
    """Sorted object ids of touched bodies; ``TABLE_BODY`` for the table or other bodies."""
    ids = {world.object_of_body(b) for b in bodies}
    return sorted(TABLE_BODY if i is None else i for i in ids)
