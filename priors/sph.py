"""The spatial-priors heuristic (SPH): the prompt's three criteria as a deterministic order.

Objects are sorted ascending by this key, compared left to right:

0. ``not reachable``                            out-of-reach objects last, whatever else;
1. ``not (is_isolated and size == "large")``   criterion 1 first;
2. ``not is_local_highest``                     the boolean part of criterion 2;
3. ``rotation_class == "large"``                criterion 3 (small tilt first);
4. ``relative_position_to_robot``               the continuous part of criterion 2, metres;
5. ``id``                                       final tie-break, so the order is a function
                                                of the scene alone (no input-order effects).

Key 0 comes before the prompt's criteria: an object the arm cannot reach (centre outside
the workspace W, or pick face past the approach limit; ``ScenePriorResult.reachable``)
cannot be picked first, however isolated and large it is. Such objects are typically the
boxes that tumbled off the pile, which criterion 1 would otherwise rank first. When no
object is reachable, key 0 is the same for all and the order is the prompt's.

Criterion 2 is split on purpose: a continuous distance ranked above criterion 3 would
make criterion 3 unreachable (two distances are practically never equal), so the
boolean parts rank in the prompt's priority order and distance orders within each class.

First pick. An isolated object is always topmost: with tau > 0 (``PriorsConfig``
requires it) no other footprint meets A_i, so no other box has any point above A_i.
Every scene has a topmost object (the one with the largest z_max), so when every object
is reachable the first SPH pick is always topmost; otherwise it is the best reachable
object (topmost when some reachable object is).
"""

from __future__ import annotations

import numpy as np

from priors.attributes import LARGE
from priors.config import PriorsConfig
from priors.scene import ScenePriorResult, compute_priors
from schemas.records import ObjectArrays


def sph_order(objects: ObjectArrays, ee_pose: np.ndarray, cfg: PriorsConfig) -> np.ndarray:
    """(N,) int32 object ids in SPH pick order, first pick first (a permutation of ids).

    ee_pose: (7,) float64, end-effector start in world, xyz (m) + quaternion xyzw.
    """
    return sph_order_from_priors(compute_priors(objects, ee_pose, cfg))


def sph_order_from_priors(result: ScenePriorResult) -> np.ndarray:
    """(N,) int32 ids sorted by ``sph_sort_keys`` (see the module docstring)."""
    keys = sph_sort_keys(result)
    # np.lexsort sorts by the last key first, so pass the keys in reverse priority order.
    order = np.lexsort(tuple(reversed(keys)))
    return result.ids[order].astype(np.int32)


def sph_sort_keys(result: ScenePriorResult) -> tuple[np.ndarray, ...]:
    """The six (N,) sort keys, highest priority first; ascending is better."""
    criterion_1 = result.is_isolated & (result.size_class == LARGE)
    return (
        ~result.reachable,
        ~criterion_1,
        ~result.is_local_highest,
        result.rotation_class == LARGE,
        result.relative_position_to_robot,
        result.ids,
    )
