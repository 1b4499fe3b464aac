"""Where episode scenes come from: the generator (held-out seeds) or hand-built boxes.

A scene source is a picklable object with ``build(client, difficulty, episode) ->
EvalWorld`` and ``seed(difficulty, episode) -> int`` (logged). Every policy of a run gets
the same scenes because a scene is a pure function of (source, difficulty, episode).

- ``GeneratedScenes``: ``generators.sim.scene.build_scene`` with the seed
  ``generators.sim.generate.scene_seed(base_seed, difficulty, episode)``. Use a
  ``base_seed`` that no training build uses: these are the held-out evaluation scenes.
  The paper's scenes start with every object within reach (24 / 36 / 60): objects that
  settle outside the workspace W are taken out and replaced by drops inside it
  (``generators.sim.fill.fill_workspace``, the builder the benchmark's generator uses
  too), round after round, before the first action.
- ``BoxScenes``: fixed lists of ``BoxSpec`` (the known-answer tests).

**Scene cache.** Building a generated scene (drops, settles, refills) costs about as
much physics as a third of a hard episode, and every policy, interval and rerun of an
evaluation uses the same scenes. With a ``cache_dir`` the built scene is stored once as
a pose snapshot (``<cache_dir>/<difficulty>/ep00000-<key>.npz``: each object's category,
centre and quaternion in creation order; the key hashes the scene config, the seed and
``fill_rounds``), and every episode, the first one included, starts from that snapshot
rebuilt in a fresh client (about 25 ms). So all policies of a run, and all later runs,
start from the same bodies at the same poses, at rest. A snapshot rebuilt this way is not
the bit-for-bit continuation of the build (velocities and the contact solver's warm
start are not stored), so ``EvalConfig.scene_cache = false`` gives the earlier direct
build for comparison.

Workers share the cache safely: a snapshot is built under a lock of its own (the first
worker that needs it builds it, the others wait, then read it) and written to a
temporary name renamed into place, so it is written once and never read half-written.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from generators.bullet import BulletClient
from generators.sim.config import SimConfig
from generators.sim.fill import (  # noqa: F401  (FILL_* re-exported for the eval's users)
    FILL_CANDIDATES,
    FILL_GAP,
    FILL_HALF_EXTENT,
    FILL_MARGIN,
    FILL_WAVE,
    build_workspace_scene,
    fill_workspace,
)
from labelkit.config import HASH_AS, to_dict
from labelkit.picking.world import BoxSpec, EvalObject, EvalWorld, build_box_world
from schemas.records import DIFFICULTIES


class SceneSource(Protocol):
    def build(self, client: BulletClient, difficulty: str, episode: int) -> EvalWorld: ...

    def seed(self, difficulty: str, episode: int) -> int: ...


@dataclass
class GeneratedScenes:
    """Scenes from the generator; ``scene`` decides object set, counts and physics.

    fill_rounds: rounds of ``fill_workspace`` (0: the generator's scene as it is).
    """

    scene: SimConfig
    base_seed: int
    fill_rounds: int = 0
    cache_dir: str = ""
    """Where built scenes are kept as pose snapshots ("" = no cache: build every time)."""

    def seed(self, difficulty: str, episode: int) -> int:
        from generators.sim.generate import scene_seed

        return int(scene_seed(self.base_seed, difficulty, episode))

    def build(self, client: BulletClient, difficulty: str, episode: int) -> EvalWorld:
        if not self.cache_dir:
            return self._build(client, difficulty, episode)
        path = self.snapshot_path(difficulty, episode)
        if not path.exists():
            with _snapshot_lock(path):  # one writer per snapshot; the others wait, then read
                if not path.exists():
                    with BulletClient("tiny") as scratch:
                        world = self._build(scratch, difficulty, episode)
                        _write_snapshot(path, world, self._key(difficulty, episode))
        return self._restore(client, path, self._key(difficulty, episode))

    def _key(self, difficulty: str, episode: int) -> str:
        fields = to_dict(self.scene)
        # Rendering only, or the generator's own rollouts and refills (this source fills
        # with ``fill_rounds``): left out, so the snapshots' keys stay as they were; so are
        # fields added later (object sets, the tray) while at their defaults.
        for f in dataclasses.fields(self.scene):
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            if f.metadata.get("labelkit_hash_if_set") and fields[f.name] == to_dict(default):
                fields.pop(f.name)
            elif HASH_AS in f.metadata:  # a set file keys with its content
                fields[f.name] = f.metadata[HASH_AS](getattr(self.scene, f.name))
        for name in (
            "width",
            "height",
            "renderer",
            "png_level",
            "workspace_fill_rounds",
            "rollout_mode",
        ):
            fields.pop(name, None)
        blob = json.dumps(
            [fields, self.base_seed, self.fill_rounds, difficulty, episode], sort_keys=True
        )
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def snapshot_path(self, difficulty: str, episode: int) -> Path:
        key = self._key(difficulty, episode)
        return Path(self.cache_dir) / difficulty / f"ep{episode:05d}-{key}.npz"

    def _restore(self, client: BulletClient, path: Path, key: str) -> EvalWorld:
        """The snapshot's objects, numbered 1..N in creation order, at rest, in ``client``
        (the generator's table, floor, physics settings and shapes, visuals included)."""
        from generators.sim.object_sets import scene_object_set
        from generators.sim.scene import ShapeLibrary, add_object
        from generators.sim.static import add_static_scene

        with np.load(path, allow_pickle=False) as data:
            if str(data["key"]) != key:
                raise ValueError(f"{path}: scene snapshot of another config (key mismatch)")
            categories = [str(c) for c in data["categories"]]
            centres, quats = data["centers"], data["quats"]
            scales = data["scales"] if "scales" in data.files else np.ones(len(categories))
        specs = {s.category: s for s in scene_object_set(self.scene)}
        table = add_static_scene(client, self.scene)[0]
        shapes = ShapeLibrary(client, list(specs.values()))
        objects = []
        for number, (category, centre, quat, scale) in enumerate(
            zip(categories, centres, quats, scales, strict=True), start=1
        ):
            spec = specs[category] if scale == 1.0 else specs[category].scaled(float(scale))
            body = add_object(client, shapes, spec, centre.tolist(), quat)
            objects.append(
                EvalObject(
                    body,
                    number,
                    category,
                    np.asarray(spec.extent),
                    spec.mass,
                    float(scale),
                    spec.round_axis,
                )  # fmt: skip
            )
        return EvalWorld(client, table, objects, self.scene.support_half_extent)

    def _build(self, client: BulletClient, difficulty: str, episode: int) -> EvalWorld:
        from generators.sim.object_sets import scene_object_set

        rng = np.random.default_rng(self.seed(difficulty, episode))
        count = self.scene.num_objects(difficulty)
        specs = scene_object_set(self.scene)
        sim_scene = build_workspace_scene(client, self.scene, count, rng, specs, self.fill_rounds)
        return EvalWorld.of_scene(sim_scene)


@contextlib.contextmanager
def _snapshot_lock(path: Path):
    """An exclusive ``flock`` on ``.NAME.lock`` beside snapshot ``path``: workers that
    need the same scene at once (every policy of a run starts from it) build and write
    it once; the lock ends with its holder, a killed one included."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(f".{path.name}.lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _write_snapshot(path: Path, world: EvalWorld, key: str) -> None:
    """The world's objects (creation order) as a pose snapshot (categories, centres,
    quaternions, and scale factors when any differs from 1), written atomically."""
    ids = world.ids
    poses = [world.body_pose(i) for i in ids]
    # Scale factors only for sets that draw them, so other snapshots keep their bytes.
    scale = np.array([world.objects[i].scale for i in ids], dtype=np.float64)
    scales = {"scales": scale} if np.any(scale != 1.0) else {}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with tmp.open("wb") as f:
        np.savez(
            f,
            key=np.array(key),
            categories=np.array([world.objects[i].category for i in ids]),
            centers=np.array([p for p, _ in poses], dtype=np.float64).reshape(len(ids), 3),
            quats=np.array([q for _, q in poses], dtype=np.float64).reshape(len(ids), 4),
            **scales,
        )
    tmp.replace(path)


@dataclass
class BoxScenes:
    """Hand-built scenes: ``specs[difficulty][episode]`` is the list of boxes, in order."""

    specs: dict[str, list[list[BoxSpec]]]
    scene: SimConfig

    def seed(self, difficulty: str, episode: int) -> int:
        return DIFFICULTIES.index(difficulty) * 1_000_000 + episode

    def build(self, client: BulletClient, difficulty: str, episode: int) -> EvalWorld:
        return build_box_world(client, self.specs[difficulty][episode], self.scene)


STACK_SPACING = 0.2
"""Default distance (m) between neighbouring stack columns of ``stacked_boxes``."""

STACK_GAP = 0.001
"""Vertical gap (m) left between stacked boxes before they settle."""


def stacked_boxes(
    rng: np.random.Generator,
    stacks: int,
    height: int,
    offset: float,
    spacing: float = STACK_SPACING,
) -> list[BoxSpec]:
    """Boxes of the YCB sizes (the ``primitives`` set) lying flat in ``stacks`` columns of ``height`` boxes.

    Columns sit on a square grid ``spacing`` (m) apart around the origin; each box above the
    first is shifted by up to ``offset`` (m) in x and y and yawed at random, so covers
    are partial and some lower boxes show their top face. Ids are 1.. bottom-up, column
    by column. A cheap, controllable clutter family for tests and smoke runs.
    """
    from generators.sim.object_sets import load_object_set

    boxes = {s.category: (s.extent, s.mass) for s in load_object_set("primitives")}
    categories = sorted(boxes)
    side = int(np.ceil(np.sqrt(stacks)))
    specs: list[BoxSpec] = []
    for k in range(stacks):
        base = spacing * (np.array([k % side, k // side]) - (side - 1) / 2.0)
        z = 0.0
        for level in range(height):
            category = categories[int(rng.integers(len(categories)))]
            extent, mass = boxes[category]
            flat = tuple(sorted(extent, reverse=True))  # largest face down
            shift = rng.uniform(-offset, offset, size=2) if level else np.zeros(2)
            yaw = float(rng.uniform(-np.pi, np.pi))
            centre = (float(base[0] + shift[0]), float(base[1] + shift[1]), z + flat[2] / 2.0)
            quat = (0.0, 0.0, float(np.sin(yaw / 2.0)), float(np.cos(yaw / 2.0)))
            specs.append(BoxSpec(len(specs) + 1, centre, flat, quat, mass, category))
            z += flat[2] + STACK_GAP
    return specs
