"""The evaluator's view of a PyBullet scene: objects by id, poses, settling, residuals.

An ``EvalWorld`` owns nothing but references: the ``BulletClient``, the static table's
body id and one ``EvalObject`` per object still in the scene. Scenes come either from
the generator (``scenes.generated_world``) or are built by hand from ``BoxSpec`` (the
known-answer tests); the evaluator treats both alike.

Poses are read from pybullet's base frame, which for the evaluator's objects is the box
centre (primitive boxes, or meshes whose base frame the generator puts at the box
centre). World frame, z up, table top at z = 0, metres, quaternions xyzw.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from generators.bullet import BulletClient, from_pb_quat, to_pb_quat
from generators.sim.config import SimConfig
from generators.sim.scene import SimScene
from generators.sim.shapes import level_roll
from generators.sim.static import GRAVITY, TIME_STEP
from labelkit.picking.config import SimSettings
from priors.workspace import (
    FALLEN_Z,
    FLOOR_Z,
    TABLE_HALF_EXTENT,
    TABLE_THICKNESS,
    in_workspace,
)
from schemas.records import ObjectArrays


@dataclass
class EvalObject:
    """One pickable object: pybullet body, record id (= mask value), box size, mass (kg).

    extent: (3,) float64, metres, full edge lengths along the box's own axes (the oriented
    box of its true shape). scale: the factor its category's size was drawn with.
    round_axis: the box axis a lone cylinder or capsule is round about
    (``ObjectSpec.round_axis``): its box is levelled about it (``EvalWorld.pose``).
    """

    body_id: int
    object_id: int
    category: str
    extent: np.ndarray
    mass: float
    scale: float = 1.0
    round_axis: int | None = None


@dataclass
class BoxSpec:
    """A box to place by hand: centre (3,) m world, quat (4,) xyzw, extent (3,) m full edges."""

    object_id: int
    center: tuple[float, float, float]
    extent: tuple[float, float, float]
    quat: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    mass: float = 0.2
    category: str = "pudding_box"
    friction: float = 0.6


@dataclass
class SettleResult:
    """What one settle did: steps run, whether it hit the cap, objects that fell off.

    fallen: object id -> (3,) float64 last centre (m, world) before it was removed.
    """

    steps: int
    timeout: bool
    fallen: dict[int, np.ndarray] = field(default_factory=dict)


class EvalWorld:
    """Objects of one scene, keyed by object id, in creation order."""

    def __init__(
        self,
        client: BulletClient,
        table_id: int,
        objects: list[EvalObject],
        support_half_extent: float = TABLE_HALF_EXTENT,
    ) -> None:
        """table_id: the support's body (table or tray); support_half_extent: half side (m)
        of the square an object's centre must stay in (``SimConfig.support_half_extent``)."""
        self.client = client
        self.table_id = table_id
        self.support_half_extent = support_half_extent
        self.objects: dict[int, EvalObject] = {o.object_id: o for o in objects}
        self._by_body = {o.body_id: o.object_id for o in objects}

    @classmethod
    def of_scene(cls, scene: SimScene) -> EvalWorld:
        """A live generator scene's bodies as an ``EvalWorld`` in the same client (nothing
        is rebuilt): its support, objects (with scale and round axis) and square."""
        objects = [
            EvalObject(
                o.body_id, o.object_id, o.category, o.extent, o.mass, o.scale, o.spec.round_axis
            )  # fmt: skip
            for o in scene.objects
        ]
        return cls(scene.client, scene.static_ids[0], objects, scene.support_half_extent)

    @property
    def ids(self) -> list[int]:
        """Object ids still in the scene, in creation order."""
        return list(self.objects)

    def object_of_body(self, body_id: int) -> int | None:
        """The object id of a pybullet body, or None (table, cup, unknown)."""
        oid = self._by_body.get(body_id)
        return oid if oid in self.objects else None

    def positions(self) -> dict[int, np.ndarray]:
        """Object id -> (3,) float64 centre, metres, world."""
        return {
            oid: np.array(self.client.getBasePositionAndOrientation(o.body_id)[0])
            for oid, o in self.objects.items()
        }

    def pose(self, object_id: int) -> tuple[np.ndarray, np.ndarray]:
        """(3,) centre (m, world) and (4,) quaternion xyzw of one object's box: its body's
        pose, levelled about a round object's axis as the generator records it
        (``shapes.level_roll``)."""
        centre, quat = self.body_pose(object_id)
        axis = self.objects[object_id].round_axis
        return centre, quat if axis is None else level_roll(quat, axis)

    def body_pose(self, object_id: int) -> tuple[np.ndarray, np.ndarray]:
        """(3,) centre (m, world) and (4,) quaternion xyzw of one object's body, as pybullet
        holds it (what a snapshot must keep to rebuild the same simulation)."""
        pos, quat = self.client.getBasePositionAndOrientation(self.objects[object_id].body_id)
        return np.array(pos), np.array(from_pb_quat(quat))

    def arrays(self) -> ObjectArrays:
        """The scene's ground-truth boxes, vectorised (the privileged observation)."""
        ids = self.ids
        poses = [self.pose(i) for i in ids]
        n = len(ids)
        return ObjectArrays(
            ids=np.array(ids, dtype=np.int32).reshape(n),
            centers=np.array([p for p, _ in poses], dtype=np.float64).reshape(n, 3),
            quats=np.array([q for _, q in poses], dtype=np.float64).reshape(n, 4),
            extents=np.array([self.objects[i].extent for i in ids], dtype=np.float64).reshape(n, 3),
            categories=tuple(self.objects[i].category for i in ids),
        )

    def remove(self, object_id: int) -> None:
        """Delete an object's body from the simulation and forget it."""
        obj = self.objects.pop(object_id)
        self.client.removeBody(obj.body_id)

    def settle(self, sim: SimSettings) -> SettleResult:
        """Step until at rest (see ``SimSettings``), removing objects that fall off the table.

        Each step reads every pose once (the fall test) and the velocities only until one
        object is found moving, starting with the one that moved last: the same decisions
        as testing every object's speed, with a fraction of the queries.
        """
        fallen: dict[int, np.ndarray] = {}
        calm = 0
        limit_sq = sim.settle_speed**2
        step = self.client.stepSimulation
        moving: list[int] = []  # the body found moving at the last step, tested first
        for n in range(1, sim.settle_max_steps + 1):
            step()
            fallen.update(self.remove_fallen())
            calm = calm + 1 if self._all_slow(limit_sq, moving) else 0
            if n >= sim.settle_min_steps and calm >= sim.settle_hold_steps:
                return SettleResult(steps=n, timeout=False, fallen=fallen)
        return SettleResult(steps=sim.settle_max_steps, timeout=True, fallen=fallen)

    def remove_fallen(self) -> dict[int, np.ndarray]:
        """Remove objects that fell off the support (centre below ``FALLEN_Z`` or outside the
        table's or tray's square, as the generator decides); returns id -> last centre (3,) m.
        Plain floats per body: the settle runs it every step."""
        get_pose = self.client.getBasePositionAndOrientation
        half = self.support_half_extent
        out = [
            (oid, p)
            for oid, o in self.objects.items()
            if _off_table(p := get_pose(o.body_id)[0], half)
        ]
        for oid, _ in out:
            self.remove(oid)
        return {oid: np.array(p) for oid, p in out}

    def _all_slow(self, limit_sq: float, moving: list[int]) -> bool:
        """Whether every object's linear speed is below the limit (squared, m^2/s^2)."""
        get_velocity = self.client.getBaseVelocity
        bodies = [o.body_id for o in self.objects.values()]
        if moving and moving[0] in bodies:
            bodies.remove(moving[0])
            bodies.insert(0, moving[0])
        for body in bodies:
            v = get_velocity(body)[0]
            if v[0] * v[0] + v[1] * v[1] + v[2] * v[2] >= limit_sq:
                moving[:] = [body]
                return False
        return True

    def outside_workspace(self) -> list[int]:
        """Ids of objects whose centre left the reachable workspace W (residual test).

        W: |x| and |y| <= ``WORKSPACE_HALF_EXTENT``, z >= ``WORKSPACE_MIN_Z`` (m, world;
        ``priors.workspace.in_workspace``).
        """
        return [oid for oid, p in self.positions().items() if not in_workspace(p)[0]]

    def pile_top(self) -> float:
        """Highest z (m, world) of any object's axis-aligned bounding box; 0 when empty."""
        tops = [self.client.getAABB(o.body_id)[1][2] for o in self.objects.values()]
        return max(tops, default=0.0)


def _off_table(p, half: float) -> bool:
    """Whether a centre (3,) m, world, is below ``FALLEN_Z`` or outside the support's square
    of half side ``half`` (m)."""
    return bool(p[2] < FALLEN_Z or abs(p[0]) > half or abs(p[1]) > half)


def configure_physics(client: BulletClient, scene: SimConfig) -> None:
    """The generator's stepping for hand-built scenes: gravity, fixed step, solver
    iterations, ordered overlapping pairs (deterministic)."""
    client.setGravity(0.0, 0.0, -GRAVITY)
    client.setPhysicsEngineParameter(
        fixedTimeStep=TIME_STEP,
        numSolverIterations=scene.solver_iterations,
        deterministicOverlappingPairs=1,
    )


FLOOR_HALF_EXTENT = 1.5
"""Half side (m) of the hand-built floor slab (at ``FLOOR_Z``, as in generated scenes)."""


def add_table(client: BulletClient) -> int:
    """Static table (top face at z = 0) and floor (top at ``FLOOR_Z``, where objects that
    fall off come to rest, as in generated scenes); returns the table's body id."""
    table = _static_slab(client, TABLE_HALF_EXTENT, 0.0, (0.6, 0.5, 0.4, 1.0))
    _static_slab(client, FLOOR_HALF_EXTENT, FLOOR_Z, (0.25, 0.25, 0.27, 1.0))
    return table


def _static_slab(client: BulletClient, half_side: float, top_z: float, rgba) -> int:
    half = [half_side, half_side, TABLE_THICKNESS / 2.0]
    shape = client.createCollisionShape(client.GEOM_BOX, halfExtents=half)
    visual = client.createVisualShape(client.GEOM_BOX, halfExtents=half, rgbaColor=list(rgba))
    return client.createMultiBody(
        baseMass=0.0,
        baseCollisionShapeIndex=shape,
        baseVisualShapeIndex=visual,
        basePosition=[0.0, 0.0, top_z - TABLE_THICKNESS / 2.0],
    )


def add_box(client: BulletClient, spec: BoxSpec) -> int:
    """A dynamic box primitive at ``spec``'s pose; its body id."""
    half = [e / 2.0 for e in spec.extent]
    shape = client.createCollisionShape(client.GEOM_BOX, halfExtents=half)
    shade = 0.3 + 0.6 * ((spec.object_id * 37) % 11) / 10.0
    visual = client.createVisualShape(
        client.GEOM_BOX, halfExtents=half, rgbaColor=[shade, 0.8 - 0.5 * shade, 0.5, 1]
    )
    body = client.createMultiBody(
        baseMass=spec.mass,
        baseCollisionShapeIndex=shape,
        baseVisualShapeIndex=visual,
        basePosition=list(spec.center),
        baseOrientation=to_pb_quat(spec.quat),
    )
    client.changeDynamics(body, -1, lateralFriction=spec.friction)
    return body


def build_box_world(client: BulletClient, specs: list[BoxSpec], scene: SimConfig) -> EvalWorld:
    """A hand-built scene: the table and ``specs`` in order (a fixed creation order)."""
    configure_physics(client, scene)
    table = add_table(client)
    objects = [
        EvalObject(
            body_id=add_box(client, s),
            object_id=s.object_id,
            category=s.category,
            extent=np.array(s.extent, dtype=np.float64),
            mass=s.mass,
        )
        for s in specs
    ]
    return EvalWorld(client, table, objects)
