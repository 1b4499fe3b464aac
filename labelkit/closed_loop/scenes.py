"""Where episode scenes come from: the generator (held-out seeds) or hand-built boxes.

A scene source is a picklable object with ``build(client, difficulty, episode) ->
EvalWorld`` and ``seed(difficulty, episode) -> int`` (logged). Every policy of a run gets
the same scenes because a scene is a pure function of (source, difficulty, episode).

- ``GeneratedScenes``: ``generators.sim.scene.build_scene`` with the seed
  ``generators.sim.generate.scene_seed(base_seed, difficulty, episode)``. Use a
  ``base_seed`` that no training build uses: these are the held-out evaluation scenes.
- ``BoxScenes``: fixed lists of ``BoxSpec`` (the known-answer tests).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from generators.bullet import BulletClient
from generators.sim.config import SimConfig
from generators.sim.objects import YCB_BOXES
from labelkit.closed_loop.world import BoxSpec, EvalObject, EvalWorld, build_box_world
from schemas.records import DIFFICULTIES


class SceneSource(Protocol):
    def build(self, client: BulletClient, difficulty: str, episode: int) -> EvalWorld: ...

    def seed(self, difficulty: str, episode: int) -> int: ...


@dataclass
class GeneratedScenes:
    """Scenes from the generator; ``scene`` decides object set, counts and physics."""

    scene: SimConfig
    base_seed: int

    def seed(self, difficulty: str, episode: int) -> int:
        from generators.sim.generate import scene_seed

        return int(scene_seed(self.base_seed, difficulty, episode))

    def build(self, client: BulletClient, difficulty: str, episode: int) -> EvalWorld:
        from generators.sim.scene import build_scene

        rng = np.random.default_rng(self.seed(difficulty, episode))
        sim_scene = build_scene(client, self.scene, self.scene.num_objects(difficulty), rng)
        objects = [
            EvalObject(o.body_id, o.object_id, o.category, o.extent, o.mass)
            for o in sim_scene.objects
        ]
        return EvalWorld(client, sim_scene.static_ids[0], objects)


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
    """Boxes of the YCB sizes lying flat in ``stacks`` columns of ``height`` boxes.

    Columns sit on a square grid ``spacing`` (m) apart around the origin; each box above the
    first is shifted by up to ``offset`` (m) in x and y and yawed at random, so covers
    are partial and some lower boxes show their top face. Ids are 1.. bottom-up, column
    by column. A cheap, controllable clutter family for tests and smoke runs.
    """
    categories = sorted(YCB_BOXES)
    side = int(np.ceil(np.sqrt(stacks)))
    specs: list[BoxSpec] = []
    for k in range(stacks):
        base = spacing * (np.array([k % side, k // side]) - (side - 1) / 2.0)
        z = 0.0
        for level in range(height):
            category = categories[int(rng.integers(len(categories)))]
            extent, mass = YCB_BOXES[category]
            flat = tuple(sorted(extent, reverse=True))  # largest face down
            shift = rng.uniform(-offset, offset, size=2) if level else np.zeros(2)
            yaw = float(rng.uniform(-np.pi, np.pi))
            centre = (float(base[0] + shift[0]), float(base[1] + shift[1]), z + flat[2] / 2.0)
            quat = (0.0, 0.0, float(np.sin(yaw / 2.0)), float(np.cos(yaw / 2.0)))
            specs.append(BoxSpec(len(specs) + 1, centre, flat, quat, mass, category))
            z += flat[2] + STACK_GAP
    return specs
