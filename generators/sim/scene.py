"""Build and settle a cluttered tabletop scene in an owned pybullet client.

``build_scene`` drops objects in waves onto the table (``priors.workspace``), settles
them on a velocity threshold held for several steps with a step cap, removes the objects
that fell off and numbers the rest 1..N in creation order (the instance-mask values).
``SimScene`` is reused by the pick rollouts and the closed-loop evaluator: ``remove`` an
object, ``settle`` again, read ``poses``. ``generators.sim.fill`` refills the scene until
every object lies in the workspace. The table, floor and tray and the physics settings
are ``generators.sim.static``'s.

Determinism: fixed time step, ``deterministicOverlappingPairs=1``, a fixed body creation
order and all randomness drawn from the ``rng`` passed in, so the same seed rebuilds a
bit-identical scene (within one pybullet build and CPU).
"""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from generators.bullet import BulletClient, from_pb_quat, to_pb_quat
from generators.sim.config import SimConfig
from generators.sim.object_sets import scale_factors, scene_object_set
from generators.sim.objects import ObjectSpec
from generators.sim.shapes import Part, level_roll
from generators.sim.static import add_static_scene
from priors.workspace import (
    DROP_HALF_EXTENT,
    FALLEN_Z,
    TABLE_HALF_EXTENT,
)
from schemas.records import ObjectArrays

SPAWN_GAP = 0.01
"""Clearance (m) between the bounding spheres of objects spawned in one wave, and above
the current pile top, so nothing starts interpenetrated."""

SPAWN_TRIES = 8
"""Candidate drop columns drawn per object; it takes the one where it starts lowest."""


@dataclass
class SimObject:
    """One object in a scene.

    body_id: the pybullet body. object_id: its instance-mask value (1..N; 0 until the
    scene is numbered). spawn_index: 1-based creation order. box_from_body: (4, 4)
    float64, T_body_box, the box frame in the body frame (identity here: bodies are built
    in their box frame, so their base pose is the box pose). spec: the category's spec at
    the object's own size; scale: the factor drawn for it (``ObjectSpec.scaled``; 1.0 for
    categories without a scale range).
    """

    body_id: int
    object_id: int
    spawn_index: int
    spec: ObjectSpec
    box_from_body: np.ndarray = field(default_factory=lambda: np.eye(4))
    scale: float = 1.0

    @property
    def category(self) -> str:
        return self.spec.category

    @property
    def extent(self) -> np.ndarray:
        """(3,) float64, metres, full box edges along the box axes."""
        return np.asarray(self.spec.extent, dtype=np.float64)

    @property
    def mass(self) -> float:
        return self.spec.mass


@dataclass
class SimScene:
    """A settled scene: the present ``objects`` (sorted by object_id) and what left it.

    fallen: objects removed because they fell off the table (during the build their
    object_id is 0). removed: objects taken out by ``remove`` (picks), in order.
    settle_timeouts: settles that hit their step cap.
    """

    client: BulletClient
    objects: list[SimObject]
    settle_speed: float
    hold_steps: int
    fallen: list[SimObject] = field(default_factory=list)
    removed: list[SimObject] = field(default_factory=list)
    settle_timeouts: int = 0
    static_ids: tuple[int, ...] = ()
    support_half_extent: float = TABLE_HALF_EXTENT
    """Half side (m) of the square holding the scene (``SimConfig.support_half_extent``)."""
    drop_half_extent: float = DROP_HALF_EXTENT
    """Objects drop over ``|x|, |y| <=`` this (m) (``SimConfig.drop_half_extent``)."""
    wall_height: float = 0.0
    """Height (m) of the walls around ``support_half_extent`` (a tray's; 0: the table).
    Between walls each drop starts inside them, one layer deep (``_spawn_wave``)."""

    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        """Box poses of the present objects: centres (N, 3) metres and quats (N, 4) xyzw,
        world; a round object's box levelled about its axis (``shapes.level_roll``)."""
        n = len(self.objects)
        centres, quats = np.zeros((n, 3)), np.zeros((n, 4))
        get_pose = self.client.getBasePositionAndOrientation
        for i, obj in enumerate(self.objects):
            pos, orn = get_pose(obj.body_id)
            rot = Rotation.from_quat(from_pb_quat(orn))
            box_rot = rot * Rotation.from_matrix(obj.box_from_body[:3, :3])
            centres[i] = np.asarray(pos) + rot.apply(obj.box_from_body[:3, 3])
            quats[i] = box_rot.as_quat()
            if (axis := obj.spec.round_axis) is not None:
                quats[i] = level_roll(quats[i], axis)
        return centres, quats

    def object_arrays(self) -> ObjectArrays:
        """The present objects as ``ObjectArrays`` (for ``priors``)."""
        centres, quats = self.poses()
        return ObjectArrays(
            ids=np.array([o.object_id for o in self.objects], dtype=np.int32),
            centers=centres,
            quats=quats,
            extents=np.array([o.extent for o in self.objects]).reshape(-1, 3),
            categories=tuple(o.category for o in self.objects),
        )

    def find(self, object_id: int) -> SimObject:
        for obj in self.objects:
            if obj.object_id == object_id:
                return obj
        raise KeyError(f"object {object_id} is not in the scene")

    def remove(self, object_id: int) -> SimObject:
        """Take object ``object_id`` out of the scene (a pick); returns it."""
        obj = self.find(object_id)
        self._drop(obj)
        self.removed.append(obj)
        return obj

    def settle(self, max_steps: int) -> int:
        """Step until every linear speed stays below ``settle_speed`` for ``hold_steps``
        consecutive steps, or ``max_steps`` steps (counted in ``settle_timeouts``);
        returns the steps taken. Objects found falling off the table are removed.
        """
        steps, converged = self.step_until_calm(max_steps)
        if not converged:
            self.settle_timeouts += 1
        return steps

    def step_until_calm(self, max_steps: int) -> tuple[int, bool]:
        """``settle`` without the timeout count: (steps taken, whether it came to rest)."""
        step = self.client.stepSimulation
        calm = 0
        for i in range(1, max_steps + 1):
            step()
            calm = calm + 1 if self._all_slow() else 0
            if calm >= self.hold_steps:
                return i, True
        return max_steps, False

    def remove_fallen(self) -> list[SimObject]:
        """Remove the objects whose centre left the table (see ``workspace.FALLEN_Z``)."""
        get_pose = self.client.getBasePositionAndOrientation
        half = self.support_half_extent
        gone = [o for o in self.objects if is_fallen(get_pose(o.body_id)[0], half)]
        for obj in gone:
            self._fall(obj)
        return gone

    def _all_slow(self) -> bool:
        """True when every object moves slower than ``settle_speed``; removes fallers."""
        get_velocity = self.client.getBaseVelocity
        get_pose = self.client.getBasePositionAndOrientation
        limit_sq = self.settle_speed**2
        slow = True
        for obj in list(self.objects):
            v = get_velocity(obj.body_id)[0]
            if v[0] * v[0] + v[1] * v[1] + v[2] * v[2] < limit_sq:
                continue
            if is_fallen(get_pose(obj.body_id)[0], self.support_half_extent):
                self._fall(obj)
                continue
            slow = False
            break  # one moving object is enough to keep stepping
        return slow

    def _fall(self, obj: SimObject) -> None:
        self._drop(obj)
        self.fallen.append(obj)

    def _drop(self, obj: SimObject) -> None:
        self.client.removeBody(obj.body_id)
        self.objects.remove(obj)


def is_fallen(position: Sequence[float], half_extent: float = TABLE_HALF_EXTENT) -> bool:
    """Whether a centre (3,) m, world, fell below ``FALLEN_Z`` or left the square
    ``|x|, |y| <= half_extent`` (m) of the support."""
    x, y, z = position
    return z < FALLEN_Z or abs(x) > half_extent or abs(y) > half_extent


def build_scene(
    client: BulletClient,
    cfg: SimConfig,
    num_objects: int,
    rng: np.random.Generator,
    specs: Sequence[ObjectSpec] | None = None,
) -> SimScene:
    """Drop ``num_objects`` objects in waves, settle, remove fallers, number 1..N.

    Objects that fall off the table are recorded in ``fallen`` and replaced by a new
    drop, at most ``cfg.refill_rounds`` times, so the scene holds ``num_objects`` objects
    unless the refills also spill.

    client: a fresh client holding no bodies. specs: the object set (loaded from
    ``cfg.object_set`` when None; pass it in to load a mesh set once per process).
    Categories, scale factors (categories with a scale range only), spawn poses and the
    creation order all come from ``rng``.
    """
    if num_objects < 0:
        raise ValueError(f"num_objects: must be >= 0, got {num_objects}")
    if client.getNumBodies() != 0:
        raise ValueError("build_scene needs a client without bodies (one client per scene)")
    specs = tuple(specs) if specs is not None else scene_object_set(cfg)
    static_ids = add_static_scene(client, cfg)
    shapes = ShapeLibrary(client, specs)
    scene = SimScene(
        client=client,
        objects=[],
        settle_speed=cfg.settle_speed,
        hold_steps=cfg.hold_steps,
        static_ids=static_ids,
        support_half_extent=cfg.support_half_extent,
        drop_half_extent=cfg.drop_half_extent,
        wall_height=cfg.tray_wall_height if cfg.support == "tray" else 0.0,
    )
    spawned = 0
    for _ in range(cfg.refill_rounds + 1):
        missing = num_objects - len(scene.objects)
        if missing <= 0:
            break
        spawned = _drop_waves(scene, shapes, specs, cfg, missing, spawned, rng)
        scene.settle(cfg.max_settle_steps)
        scene.remove_fallen()
    for number, obj in enumerate(scene.objects, start=1):
        obj.object_id = number
    return scene


def _drop_waves(
    scene: SimScene,
    shapes: ShapeLibrary,
    specs: Sequence[ObjectSpec],
    cfg: SimConfig,
    count: int,
    spawned: int,
    rng: np.random.Generator,
) -> int:
    """Drop ``count`` objects of random categories in waves of ``cfg.wave_size``, with
    ``cfg.wave_steps`` steps after each but the last; returns the total spawned so far.
    Between walls a wave drops one layer at a time (``_spawn_wave``), with
    ``cfg.wave_steps`` steps after each layer."""
    for start in range(0, count, cfg.wave_size):
        size = min(cfg.wave_size, count - start)
        wave = [specs[k] for k in rng.integers(0, len(specs), size=size)]
        pending = list(zip(wave, scale_factors(wave, rng), strict=True))
        while pending:
            placed = len(pending)
            pending = _spawn_wave(scene, shapes, pending, spawned, rng)
            spawned += placed - len(pending)
            if pending or start + size < count:
                scene.step_until_calm(cfg.wave_steps)
    return spawned


class ShapeLibrary:
    """Collision / visual shapes and textures of each spec, created once per client and
    shared by every body of that spec (EGL uploads a mesh texture once, not per body).
    A spec first seen by ``shapes`` (an object's scaled spec) gets its shapes then.

    visuals: False creates collision shapes only (visual -1, no texture): for worlds that
    are simulated but never rendered (the physics labeller's trials).
    """

    def __init__(
        self, client: BulletClient, specs: Sequence[ObjectSpec], visuals: bool = True
    ) -> None:
        self._client = client
        self._visuals = visuals
        self._shapes: dict[int, tuple[ObjectSpec, tuple[int, int, int]]] = {}
        self._add(specs)

    def shapes(self, spec: ObjectSpec) -> tuple[int, int, int]:
        """(collision shape, visual shape, texture id or -1) of ``spec``."""
        if id(spec) not in self._shapes:
            self._add([spec])
        return self._shapes[id(spec)][1]

    def _add(self, specs: Sequence[ObjectSpec]) -> None:
        # Textures reach pybullet as image files: written to a temporary folder that only
        # lives while they load. The spec is kept with its shapes so its id stays its own.
        with tempfile.TemporaryDirectory(prefix="labelkit-tex-") as tmp:
            for i, s in enumerate(specs):
                self._shapes[id(s)] = (s, self._create(s, Path(tmp) / f"{i}.png"))

    def _create(self, spec: ObjectSpec, texture_path: Path) -> tuple[int, int, int]:
        c = self._client
        half = [0.5 * e for e in spec.extent]
        parts = spec.collision.parts
        if parts:
            col = c.createCollisionShapeArray(**_part_arrays(c, parts, "collision"))
        elif spec.collision.vertices is None:
            col = c.createCollisionShape(c.GEOM_BOX, halfExtents=half)
        else:
            col = c.createCollisionShape(c.GEOM_MESH, vertices=spec.collision.vertices.tolist())
        if not self._visuals:
            return col, -1, -1
        if spec.visual.mesh is not None:
            t = spec.visual.mesh_to_box
            vis = c.createVisualShape(
                c.GEOM_MESH,
                fileName=str(spec.visual.mesh),
                meshScale=[spec.visual.mesh_scale] * 3,
                rgbaColor=spec.visual.rgba,
                visualFramePosition=t[:3, 3].tolist(),
                visualFrameOrientation=to_pb_quat(Rotation.from_matrix(t[:3, :3]).as_quat()),
            )
        elif parts:
            vis = c.createVisualShapeArray(
                **_part_arrays(c, parts, "visual"), rgbaColors=[spec.visual.rgba] * len(parts)
            )
        else:
            vis = c.createVisualShape(c.GEOM_BOX, halfExtents=half, rgbaColor=spec.visual.rgba)
        texture = -1
        if spec.visual.texture is not None:
            cv2.imwrite(str(texture_path), cv2.cvtColor(spec.visual.texture, cv2.COLOR_RGB2BGR))
            texture = c.loadTexture(str(texture_path))
        return col, vis, texture


_GEOM = {"box": "GEOM_BOX", "cylinder": "GEOM_CYLINDER", "capsule": "GEOM_CAPSULE"}


def _part_arrays(client: BulletClient, parts: Sequence[Part], kind: str) -> dict:
    """Keyword arrays of ``create{Collision,Visual}ShapeArray`` for ``parts`` (box frame).
    pybullet's cylinder and capsule ``lengths`` are the straight section (a capsule's
    without its caps); quaternions go out in pybullet's order."""
    radii, lengths, halves = [], [], []
    for p in parts:
        r = 0.5 * p.size[0] if p.shape != "box" else 0.0
        radii.append(r)
        lengths.append(
            0.0 if p.shape == "box" else p.size[1] - (2 * r if p.shape == "capsule" else 0)
        )
        halves.append([0.5 * x for x in p.size] if p.shape == "box" else [0.0, 0.0, 0.0])
    return {
        "shapeTypes": [getattr(client, _GEOM[p.shape]) for p in parts],
        "radii": radii,
        "lengths": lengths,
        "halfExtents": halves,
        f"{kind}FramePositions": [list(p.position) for p in parts],
        f"{kind}FrameOrientations": [to_pb_quat(np.asarray(p.quat)) for p in parts],
    }


def add_object(
    client: BulletClient,
    shapes: ShapeLibrary,
    spec: ObjectSpec,
    centre: Sequence[float],
    quat: Sequence[float],
) -> int:
    """A dynamic body of ``spec`` with its box at ``centre`` (3,) m and ``quat`` (4,) xyzw,
    world; its inertia, frictions (those the spec sets) and texture applied. Body id."""
    col, vis, texture = shapes.shapes(spec)
    body = client.createMultiBody(
        spec.mass, col, vis, basePosition=list(centre), baseOrientation=to_pb_quat(np.asarray(quat))
    )
    client.changeDynamics(body, -1, localInertiaDiagonal=spec.inertia.tolist())
    if spec.friction is not None:
        client.changeDynamics(body, -1, lateralFriction=spec.friction)
    if spec.rolling_friction is not None:
        client.changeDynamics(body, -1, rollingFriction=spec.rolling_friction)
    if texture >= 0:
        client.changeVisualShape(body, -1, textureUniqueId=texture)
    return body


def _spawn_wave(
    scene: SimScene,
    shapes: ShapeLibrary,
    wave: list[tuple[ObjectSpec, float]],
    first_index: int,
    rng: np.random.Generator,
) -> list[tuple[ObjectSpec, float]]:
    """Create the bodies of one wave just above the pile, at non-overlapping random poses.

    wave: (spec, scale factor) pairs; the factor (1.0 = as specified) resizes the spec
    (``ObjectSpec.scaled``). On the table every object is created (spheres that find no
    free column stack on the wave's others). Between walls (``scene.wall_height`` > 0)
    each bounding sphere starts inside them, ``SPAWN_GAP`` clear (one too big to fit
    starts above the wall tops), and only the objects that start on the pile are created:
    the drop area of a tray is small, and a wave stacked into a tower there falls from
    above the camera and bounces over the walls. Returns the pairs not created (none on
    the table), for the next layer.
    """
    specs = [s.scaled(f) if f != 1.0 else s for s, f in wave]
    radii = np.array([0.5 * np.linalg.norm(s.extent) for s in specs])
    half = scene.drop_half_extent
    candidates = rng.uniform(-half, half, size=(len(specs), SPAWN_TRIES, 2))
    floor = np.full(len(specs), max(_pile_top(scene), 0.0) + SPAWN_GAP)
    walled = scene.wall_height > 0.0
    if walled:
        inside = scene.support_half_extent - radii - SPAWN_GAP  # (K,) m
        reach = np.maximum(inside, 0.0)[:, None, None]  # (K, 1, 1) m
        candidates = np.clip(candidates, -reach, reach)
        floor = np.where(inside > 0.0, floor, np.maximum(floor, scene.wall_height + SPAWN_GAP))
    quats = rng.standard_normal((len(specs), 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    centres = _place_spheres(candidates, radii, floor, one_layer=walled)
    pending = []
    index = first_index
    for k, spec in enumerate(specs):
        if np.isnan(centres[k, 2]):
            pending.append(wave[k])
            continue
        index += 1
        body = add_object(scene.client, shapes, spec, centres[k].tolist(), quats[k])
        scene.objects.append(SimObject(body, 0, index, spec, scale=wave[k][1]))
    return pending


def _pile_top(scene: SimScene) -> float:
    """Highest point (m, world z) of the present objects' AABBs; 0 (the table) if none."""
    tops = [scene.client.getAABB(o.body_id)[1][2] for o in scene.objects]
    return max(tops, default=0.0)


def _place_spheres(
    candidates: np.ndarray, radii: np.ndarray, floor: np.ndarray, one_layer: bool = False
) -> np.ndarray:
    """Centres (K, 3) of K bounding spheres placed one after the other.

    candidates: (K, T, 2) metres, T candidate xy columns per sphere; radii: (K,) metres;
    floor: (K,) lowest allowed bottom of each sphere (m, world z). Each sphere takes the
    candidate column where it rests lowest without touching the spheres placed before it
    (gap ``SPAWN_GAP``), so a wave fills the drop area before it stacks. one_layer: a
    sphere that could only rest on another is not placed (its row is NaN).
    """
    centres = np.zeros((len(radii), 3))
    placed = np.zeros(len(radii), dtype=bool)
    for k in range(len(radii)):
        below = centres[placed]
        heights = [_lowest_z(below, radii[placed], xy, radii[k], floor[k]) for xy in candidates[k]]
        best = int(np.argmin(heights))
        if one_layer and heights[best] > floor[k] + radii[k]:
            centres[k] = np.nan
            continue
        centres[k] = (*candidates[k, best], heights[best])
        placed[k] = True
    return centres


def _lowest_z(
    placed: np.ndarray, placed_r: np.ndarray, xy: np.ndarray, r: float, floor: float
) -> float:
    """Lowest centre z (m) at column ``xy`` for a sphere of radius ``r`` clear of ``placed``."""
    reach = placed_r + r + SPAWN_GAP
    d_xy = np.linalg.norm(placed[:, :2] - xy, axis=1)
    dz = np.sqrt(np.maximum(reach**2 - d_xy**2, 0.0))
    z = floor + r
    while True:
        clash = (d_xy < reach) & (np.abs(placed[:, 2] - z) < dz)
        if not clash.any():
            return z
        z = float(np.max(placed[clash, 2] + dz[clash])) + 1e-9
