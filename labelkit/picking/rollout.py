"""Rollout states from real picks: the evaluation's pick as a step of the generator's
rollout (``SimConfig.rollout_mode = "pick"``).

``PickRollout(scene, target)`` views the generator's live ``SimScene`` as an
``EvalWorld``, creates the suction cup at the episode's park pose, runs
``attempt.attempt_pick`` on ``target`` (approach, seal, lift; the object leaves the
scene on success), settles with the evaluation's rest test (``SimSettings``, removing
objects that fall off the table), takes the cup out again (so no image shows it), and
brings the ``SimScene`` up to date: a picked object joins ``removed``, a fallen one ``fallen``.
Objects pushed outside the workspace W stay (the evaluation counts them as residuals; a
rollout keeps them as unreachable objects, which SPH ranks last). What the pick did to
the other objects is returned as a ``generators.sim.rollout.RolloutPick``. The pick and
settle settings are the build's ``[generate.pick]`` (``config.RolloutPickConfig``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from generators.sim.config import SimConfig
from generators.sim.rollout import RolloutPick
from generators.sim.scene import SimScene
from labelkit.picking.attempt import attempt_pick
from labelkit.picking.config import PickConfig, RolloutPickConfig, SimSettings
from labelkit.picking.displacement import displacements, disturbance_cm
from labelkit.picking.suction import SuctionCup, start_pose
from labelkit.picking.world import EvalWorld


@dataclass
class PickRollout:
    """The closed-loop pick of one rollout step (``generators.sim.rollout.RolloutPicker``)."""

    pick: PickConfig = field(default_factory=PickConfig)
    sim: SimSettings = field(default_factory=SimSettings)

    def __call__(self, scene: SimScene, target: int) -> RolloutPick:
        world = EvalWorld.of_scene(scene)
        park = start_pose()[:3]
        before = world.positions()
        cup = SuctionCup(scene.client, self.pick, park)
        try:
            result = attempt_pick(world, cup, target, park, self.pick)
            cup.release()
            settle = world.settle(self.sim)
        finally:
            cup.remove()
        after = world.positions()
        after.update(settle.fallen)
        moved = displacements(before, after, exclude=target)
        _sync(scene, world, target if result.success else None)
        return RolloutPick(
            target=target,
            outcome=result.outcome,
            success=result.success,
            moved=moved,
            disturbance_cm=disturbance_cm(moved),
            fallen=sorted(settle.fallen),
            settle_steps=settle.steps,
        )


def _sync(scene: SimScene, world: EvalWorld, picked: int | None) -> None:
    """Drop from ``scene.objects`` the objects the world no longer holds (bodies already
    removed): the picked one into ``removed``, the others (fell off) into ``fallen``."""
    for obj in [o for o in scene.objects if o.object_id not in world.objects]:
        scene.objects.remove(obj)
        (scene.removed if obj.object_id == picked else scene.fallen).append(obj)


def picker_for(cfg: SimConfig, pick: RolloutPickConfig | None = None) -> PickRollout | None:
    """The picker ``cfg`` needs: for ``rollout_mode = "pick"`` a ``PickRollout`` with the
    ``[generate.pick]`` settings ``pick`` (its defaults when None), else None."""
    if cfg.rollout_mode != "pick":
        return None
    pick = pick if pick is not None else RolloutPickConfig()
    return PickRollout(pick, pick.settle)
