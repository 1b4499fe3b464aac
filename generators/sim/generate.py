"""Simulated samples: one scene, its pick-rollout states, one ``Sample`` per state.

``generate_scene_samples`` owns one ``BulletClient`` per scene: build and settle the
scene (``generators.sim.fill.build_workspace_scene``: every object in reach when
``workspace_fill_rounds`` > 0), render step 0 (the full scene), then repeatedly remove one object by the rollout
policy, settle, and render again, ``cfg.states_per_scene`` states in all (fewer if the
table empties). The same (cfg, difficulty, scene_index, seed) gives bit-identical arrays.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from generators.bullet import BulletClient
from generators.sim.config import SimConfig
from generators.sim.fill import build_workspace_scene
from generators.sim.object_sets import scene_object_set
from generators.sim.objects import ObjectSpec
from generators.sim.render import Camera, Frame, object_views, render
from generators.sim.rollout import ROLLOUT_POLICIES, RolloutPick, RolloutPicker, sph_reachable_order
from generators.sim.scene import SimScene
from priors.rotations import roll_pitch_yaw
from priors.workspace import ee_start_pose
from schemas.records import DIFFICULTIES, ObjectRecord, Sample, sample_id_for, scene_id_for

SOURCE = "sim"

_INT63 = (1 << 63) - 1
"""Seeds are stored as int64: the derived 64-bit state is masked to 63 bits."""


@dataclass
class PhaseTime:
    """Accumulated time of one phase: wall seconds and process CPU seconds (all threads)."""

    wall_s: float = 0.0
    cpu_s: float = 0.0


@dataclass
class GenerationStats:
    """Counts and per-phase times, accumulated over the scenes it is passed to.

    phases: ``physics_scene`` (build and settle the scene), ``physics_rollout`` (pick
    removals and the settles after them), ``render`` (getCameraImage, depth, mask),
    ``records`` (poses, visibility, boxes); callers may add their own (``encode``, ``write``).
    """

    scenes: int = 0
    samples: int = 0
    objects: int = 0
    fallen: int = 0
    settle_timeouts: int = 0
    renderer: str = ""
    phases: dict[str, PhaseTime] = field(default_factory=dict)
    picks: list[RolloutPick] = field(default_factory=list)
    """The ``pick`` rollout steps, in order (empty for ``teleport`` rollouts)."""

    @contextmanager
    def timed(self, phase: str) -> Iterator[None]:
        """Add the wall and CPU time of the ``with`` block to ``phases[phase]``."""
        wall, cpu = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            acc = self.phases.setdefault(phase, PhaseTime())
            acc.wall_s += time.perf_counter() - wall
            acc.cpu_s += time.process_time() - cpu

    def merge(self, other: GenerationStats) -> None:
        """Add ``other``'s counts and times into this one (e.g. from worker processes)."""
        for name in ("scenes", "samples", "objects", "fallen", "settle_timeouts"):
            setattr(self, name, getattr(self, name) + getattr(other, name))
        self.renderer = self.renderer or other.renderer
        self.picks += other.picks
        for phase, t in other.phases.items():
            acc = self.phases.setdefault(phase, PhaseTime())
            acc.wall_s += t.wall_s
            acc.cpu_s += t.cpu_s


def scene_seed(base_seed: int, difficulty: str, scene_index: int) -> int:
    """The seed of one scene (0 <= seed < 2**63), derived from the config's base seed.

    ``np.random.SeedSequence(base_seed, spawn_key=(difficulty index, scene_index))``:
    independent streams per scene, stable across processes and shard layouts.
    """
    if difficulty not in DIFFICULTIES:
        raise ValueError(f"difficulty: {difficulty!r} is not one of {DIFFICULTIES}")
    if base_seed < 0 or scene_index < 0:
        raise ValueError(f"base_seed and scene_index must be >= 0, got {base_seed}, {scene_index}")
    seq = np.random.SeedSequence(base_seed, spawn_key=(DIFFICULTIES.index(difficulty), scene_index))
    return int(seq.generate_state(1, dtype=np.uint64)[0]) & _INT63


def generate_scene_samples(
    cfg: SimConfig,
    difficulty: str,
    scene_index: int,
    seed: int,
    stats: GenerationStats | None = None,
    specs: Sequence[ObjectSpec] | None = None,
    picker: RolloutPicker | None = None,
) -> Iterator[Sample]:
    """Yield the rollout states of one scene as ``Sample``s (split "", source "sim").

    seed: the scene's seed (``scene_seed``). stats: accumulates counts and timings.
    specs: the object set, loaded from ``cfg`` when None (pass it to load a mesh set once).
    picker: the closed-loop pick of ``rollout_mode = "pick"`` (see ``rollout_states``).
    The pybullet client closes when the iterator is exhausted or closed (``close()``, or
    garbage collection after ``itertools.islice``).
    """
    stats = stats if stats is not None else GenerationStats()
    camera = Camera.top_down(cfg.width, cfg.height, cfg.fov_y_deg)
    ee_pose = ee_start_pose(cfg.width, cfg.height, cfg.fov_y_deg)
    with BulletClient(renderer=cfg.renderer) as client:
        stats.renderer = client.renderer
        for step, scene in rollout_states(client, cfg, difficulty, seed, stats, specs, picker):
            with stats.timed("render"):
                frame = render(client, camera, scene)
            with stats.timed("records"):
                objects = object_records(camera, scene, frame)
            stats.samples += 1
            stats.objects += len(objects)
            yield Sample(
                sample_id=sample_id_for(SOURCE, difficulty, scene_index, step),
                scene_id=scene_id_for(SOURCE, difficulty, scene_index),
                step=step,
                source=SOURCE,
                difficulty=difficulty,
                split="",
                seed=int(seed),
                rgb=frame.rgb,
                depth=frame.depth,
                instances=frame.instances,
                intrinsics=camera.intrinsics.copy(),
                cam_to_world=camera.cam_to_world.copy(),
                ee_pose=ee_pose.copy(),
                objects=objects,
            )


def rollout_states(
    client: BulletClient,
    cfg: SimConfig,
    difficulty: str,
    seed: int,
    stats: GenerationStats | None = None,
    specs: Sequence[ObjectSpec] | None = None,
    picker: RolloutPicker | None = None,
) -> Iterator[tuple[int, SimScene]]:
    """Yield (step, scene) for each rollout state of one scene, built in ``client``.

    The physics of ``generate_scene_samples`` without the rendering: the same (cfg,
    difficulty, seed) gives the same states bit for bit, so a consumer (the physics
    labeller) rebuilds the exact scene of any stored sample from its seed and step.
    ``client``: fresh, without bodies. The scene is live: a consumer must not step or
    change it between yields (copy its poses instead).

    ``cfg.rollout_mode = "pick"``: each step after the first is ``picker(scene, target)``,
    the suction pick of the policy's choice (``sph``: the first reachable object in
    SPH order that has not failed since the last success; the rollout ends when there is
    none), recorded in ``stats.picks``. ``picker`` is required then (the simulator does
    not depend on labelkit; ``labelkit.picking.rollout.picker_for`` makes one).
    """
    stats = stats if stats is not None else GenerationStats()
    if cfg.rollout_mode == "pick" and picker is None:
        raise ValueError("rollout_mode 'pick' needs a picker (labelkit.picking.rollout.picker_for)")
    specs = tuple(specs) if specs is not None else scene_object_set(cfg)
    policy = ROLLOUT_POLICIES[cfg.rollout_policy]
    ee_pose = ee_start_pose(cfg.width, cfg.height, cfg.fov_y_deg)
    scene_rng, rollout_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2)
    )
    with stats.timed("physics_scene"):
        scene = build_workspace_scene(
            client, cfg, cfg.num_objects(difficulty), scene_rng, specs, cfg.workspace_fill_rounds
        )
    stats.scenes += 1
    _count_losses(stats, scene, 0, 0)
    scene.settle_speed, scene.hold_steps = cfg.rollout_settle_speed, cfg.rollout_hold_steps
    failed: set[int] = set()
    for step in range(cfg.states_per_scene):
        if step > 0:
            fallen, timeouts = len(scene.fallen), scene.settle_timeouts
            with stats.timed("physics_rollout"):
                if cfg.rollout_mode == "pick":
                    target = _pick_target(cfg, scene, policy, ee_pose, rollout_rng, failed)
                    if target is None:
                        break
                    pick = picker(scene, target)
                    stats.picks.append(pick)
                    failed = set() if pick.success else failed | {target}
                else:
                    scene.remove(policy(scene, ee_pose, rollout_rng))
                    scene.settle(cfg.max_settle_steps)
                scene.remove_fallen()
            _count_losses(stats, scene, fallen, timeouts)
        if not scene.objects:
            break
        yield step, scene


def _pick_target(
    cfg: SimConfig,
    scene: SimScene,
    policy,
    ee_pose: np.ndarray,
    rng: np.random.Generator,
    failed: set[int],
) -> int | None:
    """The object a ``pick`` step aims at: ``sph``, the first reachable one in SPH order not
    in ``failed`` (None when there is none); other policies, their own choice."""
    if cfg.rollout_policy != "sph":
        return policy(scene, ee_pose, rng)
    return next((i for i in sph_reachable_order(scene, ee_pose) if i not in failed), None)


def _count_losses(stats: GenerationStats, scene: SimScene, fallen: int, timeouts: int) -> None:
    """Add the falls and settle timeouts since (``fallen``, ``timeouts``) to ``stats``; counted
    as they happen, so a consumer that stops early still gets them."""
    stats.fallen += len(scene.fallen) - fallen
    stats.settle_timeouts += scene.settle_timeouts - timeouts


def object_records(camera: Camera, scene: SimScene, frame: Frame) -> list[ObjectRecord]:
    """One ``ObjectRecord`` per present object (sorted by id), poses of its box."""
    centres, quats = scene.poses()
    eulers = roll_pitch_yaw(quats)
    t_cw = camera.world_to_cam
    centres_cam = centres @ t_cw[:3, :3].T + t_cw[:3, 3]
    views = object_views(camera, scene, frame.instances, centres, quats)
    return [
        ObjectRecord(
            id=obj.object_id,
            category=obj.category,
            center_world=_tuple(centres[i]),
            quat_world=_tuple(quats[i]),
            euler_world=_tuple(eulers[i]),
            extent=_tuple(obj.extent),
            center_cam=_tuple(centres_cam[i]),
            bbox_2d=tuple(float(x) for x in views[i].bbox_2d),
            visible_px=views[i].visible_px,
            visibility=views[i].visibility,
            truncated=views[i].truncated,
            scale=obj.scale,
        )
        for i, obj in enumerate(scene.objects)
    ]


def _tuple(a: np.ndarray) -> tuple[float, ...]:
    return tuple(float(x) for x in a)
