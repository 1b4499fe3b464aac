"""Pick-rollout policies: which object a rollout removes next.

A policy takes the scene, the end-effector start pose (7,) (xyz metres + quaternion
xyzw, world) and the rollout's own ``np.random.Generator``, and returns the object_id to
remove. Registered in ``ROLLOUT_POLICIES``; ``sph`` uses ``priors.sph_order`` (imported
when first used, so the simulator never depends on it otherwise).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from generators.sim.objects import box_corners
from generators.sim.scene import SimScene

RolloutPolicy = Callable[[SimScene, np.ndarray, np.random.Generator], int]


def topmost(scene: SimScene, ee_pose: np.ndarray, rng: np.random.Generator) -> int:
    """The object whose box reaches highest (max world z over its 8 corners); ties: lowest id."""
    centres, quats = scene.poses()
    tops = [
        float(np.max(Rotation.from_quat(q).apply(box_corners(o.extent))[:, 2]) + c[2])
        for o, c, q in zip(scene.objects, centres, quats, strict=True)
    ]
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
