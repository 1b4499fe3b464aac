"""Pick-rollout policies: which object a rollout removes next.

A policy takes the scene, the end-effector start pose (7,) (xyz metres + quaternion
xyzw, world) and the rollout's own ``np.random.Generator``, and returns the object_id to
remove. Registered in ``ROLLOUT_POLICIES``; ``sph`` uses ``priors.sph_order`` (imported
when first used, so the simulator never depends on it otherwise).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from generators.sim.scene import SimScene
from priors.rotations import box_corners

RolloutPolicy = Callable[[SimScene, np.ndarray, np.random.Generator], int]


@dataclass
class RolloutPick:
    """What one ``pick`` rollout step did.

    target: the object id picked at. outcome: the suction pick's code (``success``,
    ``no_contact``, ...). success: the object left the scene with the cup. moved: every
    other object present before the pick -> its displacement (m, world centre) once the
    scene settled again (objects that fell off: to their last centre). disturbance_cm:
    the sum (cm) of the displacements at or above the evaluation's 5 mm threshold.
    fallen: ids of the objects that fell off the table. settle_steps: steps of the settle.
    """

    target: int
    outcome: str
    success: bool
    moved: dict[int, float] = field(default_factory=dict)
    disturbance_cm: float = 0.0
    fallen: list[int] = field(default_factory=list)
    settle_steps: int = 0


class RolloutPicker(Protocol):
    """Picks object ``target`` of a live scene and settles it (``rollout_mode = "pick"``)."""

    def __call__(self, scene: SimScene, target: int) -> RolloutPick: ...


def sph_reachable_order(scene: SimScene, ee_pose: np.ndarray) -> list[int]:
    """The SPH order of the scene's reachable objects (``priors``), first pick first."""
    from priors import PriorsConfig, compute_priors, sph_order_from_priors

    result = compute_priors(scene.object_arrays(), ee_pose, PriorsConfig())
    reachable = {int(i) for i, r in zip(result.ids, result.reachable, strict=True) if r}
    return [int(i) for i in sph_order_from_priors(result) if int(i) in reachable]


def topmost(scene: SimScene, ee_pose: np.ndarray, rng: np.random.Generator) -> int:
    """The object whose box reaches highest (max world z over its 8 corners); ties: lowest id."""
    centres, quats = scene.poses()
    extents = np.array([o.extent for o in scene.objects], dtype=np.float64).reshape(-1, 3)
    tops = box_corners(centres, quats, extents)[:, :, 2].max(axis=1)  # (N,) m
    return scene.objects[int(np.argmax(tops))].object_id


def random_pick(scene: SimScene, ee_pose: np.ndarray, rng: np.random.Generator) -> int:
    """A uniformly random present object."""
    return scene.objects[int(rng.integers(len(scene.objects)))].object_id


def sph(scene: SimScene, ee_pose: np.ndarray, rng: np.random.Generator) -> int:
    """The first object of the spatial-priors heuristic order (``priors.sph_order``)."""
    try:
        from priors import sph_order  # lazy: priors is optional for the simulator
    except ImportError as e:
        raise RuntimeError(
            "rollout_policy 'sph' needs priors.sph_order, which is not available; "
            "use rollout_policy 'topmost' or 'random'"
        ) from e
    order = sph_order(scene.object_arrays(), ee_pose, _priors_config())
    return int(order[0])


def _priors_config():
    """The priors' default config when the package defines one (``priors.PriorsConfig``)."""
    import priors

    make = getattr(priors, "PriorsConfig", None)
    return None if make is None else make()


ROLLOUT_POLICIES: dict[str, RolloutPolicy] = {
    "topmost": topmost,
    "random": random_pick,
    "sph": sph,
}
