"""Trying one pick in simulation: a fresh world from a pose snapshot, the closed loop's
suction pick, a settle, and what it did to the scene.

A ``PoseState`` is a snapshot of a settled scene: each object's spec (shape and mass),
id and box pose. ``try_pick`` builds a new PyBullet world from it (the table and floor
of ``labelkit.picking.world``, collision shapes only), parks the suction cup at the
end effector's start pose, runs ``labelkit.picking.attempt.attempt_pick`` on the
target and, when the robot moved, settles the scene (``PhysicsConfig.sim``) and
measures:

- the others' displacement, centre to centre, settled before -> settled after (sum and
  max, metres) and the disturbance OD in centimetres (the eval's: displacements of at
  least ``disturbance_threshold`` summed);
- objects that fell off the table, or whose centre left the workspace W (residuals; an
  object already outside W before the pick is not counted, and stays in the scene);
- ``disturbing``: some other object moved at least ``disturbance_threshold``, or fell,
  or left W.

Every trial starts from the same snapshot in its own client, so trials are independent
and deterministic (a pure function of the state, the target and the config), and the
scene they came from is never touched. Building the world costs ~25 ms; the pick and
settle ~1 000 physics steps (see BENCHMARKS.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from generators.bullet import BulletClient
from generators.sim.config import SimConfig
from generators.sim.objects import CollisionSpec, ObjectSpec, VisualSpec
from generators.sim.scene import ShapeLibrary, SimScene, add_object
from generators.sim.static import add_static_scene
from labelkit.physics.config import PhysicsConfig
from labelkit.picking.attempt import attempt_pick
from labelkit.picking.displacement import displacements, disturbance_cm
from labelkit.picking.outcomes import PRECHECK_OUTCOMES
from labelkit.picking.suction import SuctionCup
from labelkit.picking.world import BoxSpec, EvalObject, EvalWorld, add_table, configure_physics
from schemas.records import ObjectArrays


@dataclass
class Body:
    """One object of a snapshot: spec (shape, mass), id, box centre (3,) m and quat (4,)
    xyzw, world."""

    object_id: int
    spec: ObjectSpec
    center: np.ndarray
    quat: np.ndarray


@dataclass
class PoseState:
    """A settled scene: its objects in creation order (the order bodies are rebuilt in)."""

    bodies: list[Body]

    @property
    def ids(self) -> list[int]:
        return [b.object_id for b in self.bodies]

    def arrays(self) -> ObjectArrays:
        """The boxes as ``ObjectArrays`` (for the priors)."""
        n = len(self.bodies)
        return ObjectArrays(
            ids=np.array(self.ids, dtype=np.int32).reshape(n),
            centers=np.array([b.center for b in self.bodies], dtype=np.float64).reshape(n, 3),
            quats=np.array([b.quat for b in self.bodies], dtype=np.float64).reshape(n, 4),
            extents=np.array([b.spec.extent for b in self.bodies], dtype=np.float64).reshape(n, 3),
            categories=tuple(b.spec.category for b in self.bodies),
        )


def snapshot(scene: SimScene) -> PoseState:
    """The poses of a live generator scene (its objects sorted by id, creation order)."""
    centres, quats = scene.poses()
    return PoseState(
        [
            Body(o.object_id, o.spec, centres[i].copy(), quats[i].copy())
            for i, o in enumerate(scene.objects)
        ]
    )


def box_state(specs: list[BoxSpec]) -> PoseState:
    """A hand-built snapshot from ``BoxSpec`` boxes (tests, known answers)."""
    return PoseState(
        [
            Body(
                s.object_id,
                ObjectSpec(s.category, tuple(s.extent), s.mass, VisualSpec(), CollisionSpec()),
                np.asarray(s.center, dtype=np.float64),
                np.asarray(s.quat, dtype=np.float64),
            )
            for s in specs
        ]
    )


@dataclass
class Trial:
    """What one simulated pick of ``target`` did (the fields of the stored outcomes).

    outcome: a ``labelkit.picking.outcomes`` code; reason: the seal's reason for
    ``no_seal`` / ``seal_lost`` (a face narrower than the cup, an edge, a peel under the
    load; ``labelkit.picking.seal``), else "". refused: decided before any motion.
    moved_sum_m / moved_max_m: the others' displacements (m). od_cm: the eval's
    disturbance. fell / left_workspace: ids of residuals. steps: physics steps of the
    pick and the settle. after: the settled state the pick left (greedy search).
    """

    target: int
    outcome: str
    refused: bool
    success: bool
    od_cm: float = 0.0
    moved_sum_m: float = 0.0
    moved_max_m: float = 0.0
    fell: list[int] = field(default_factory=list)
    left_workspace: list[int] = field(default_factory=list)
    steps: int = 0
    disturbing: bool = False
    after: PoseState | None = None
    reason: str = ""

    @property
    def residuals(self) -> int:
        return len(self.fell) + len(self.left_workspace)


def build_world(client: BulletClient, state: PoseState, scene: SimConfig) -> EvalWorld:
    """The snapshot as an ``EvalWorld`` in a fresh ``client`` (bodies at rest), on the
    scene's support: the table, or the generator's tray with its walls (``support = "tray"``)."""
    configure_physics(client, scene)
    if scene.support == "tray":
        table = add_static_scene(client, scene)[0]
    else:
        table = add_table(client)
    shapes = ShapeLibrary(client, _unique_specs(state), visuals=False)
    objects = []
    for b in state.bodies:
        body = add_object(client, shapes, b.spec, b.center.tolist(), b.quat)  # frictions too
        objects.append(
            EvalObject(
                body,
                b.object_id,
                b.spec.category,
                np.asarray(b.spec.extent),
                b.spec.mass,
                round_axis=b.spec.round_axis,
            )  # fmt: skip
        )
    return EvalWorld(client, table, objects, scene.support_half_extent)


def _unique_specs(state: PoseState) -> list[ObjectSpec]:
    seen: dict[int, ObjectSpec] = {}
    for b in state.bodies:
        seen.setdefault(id(b.spec), b.spec)
    return list(seen.values())


def try_pick(
    state: PoseState,
    target: int,
    park: np.ndarray,
    cfg: PhysicsConfig,
    scene: SimConfig,
    keep_after: bool = False,
) -> Trial:
    """Simulate the pick of ``target`` from ``state``; ``park``: (3,) m, the cup's start tip.

    keep_after: also return the settled state the pick left (``Trial.after``).
    """
    with BulletClient(renderer="tiny") as client:
        world = build_world(client, state, scene)
        cup = SuctionCup(client, cfg.pick, np.asarray(park, dtype=np.float64))
        before = world.positions()
        outside_before = set(world.outside_workspace())
        result = attempt_pick(world, cup, target, park, cfg.pick)
        refused = result.outcome in PRECHECK_OUTCOMES
        trial = Trial(target, result.outcome, refused, result.success, steps=result.steps,
                      reason=result.reason)  # fmt: skip
        if refused:
            return trial
        settle = world.settle(cfg.sim)
        after = world.positions()
        after.update(settle.fallen)
        outside = [i for i in world.outside_workspace() if i not in outside_before]
        for oid in outside:
            world.remove(oid)
        moved = displacements(before, after, exclude=target)
        trial.moved_sum_m = float(sum(moved.values()))
        trial.moved_max_m = float(max(moved.values(), default=0.0))
        trial.od_cm = disturbance_cm(moved, cfg.disturbance_threshold)
        trial.fell = sorted(int(i) for i in settle.fallen)
        trial.left_workspace = sorted(int(i) for i in outside)
        trial.steps += settle.steps
        trial.disturbing = trial.moved_max_m >= cfg.disturbance_threshold or trial.residuals > 0
        if keep_after:
            trial.after = _state_after(state, world)
        return trial


def _state_after(state: PoseState, world: EvalWorld) -> PoseState:
    specs = {b.object_id: b.spec for b in state.bodies}
    bodies = []
    for oid in world.ids:
        centre, quat = world.body_pose(oid)  # the body as it lies: the next trial rebuilds it
        bodies.append(Body(oid, specs[oid], centre, quat))
    return PoseState(bodies)
