"""What a pick did to the other objects: their displacements and the disturbance OD.

Centres are (3,) float64 m, world; displacements are centre to centre between the
settled scene before and after the pick.
"""

from __future__ import annotations

import numpy as np

CM_PER_M = 100.0

DISTURBANCE_THRESHOLD = 0.005
"""m: displacements below this are settling drift, ignored (settled piles drift
0.3-2.8 mm); the default of the evaluation (``EvalConfig.disturbance_threshold``), the
physics labeller (``PhysicsConfig.disturbance_threshold``) and the generator's pick
rollout."""


def displacements(
    before: dict[int, np.ndarray], after: dict[int, np.ndarray], exclude: int | None
) -> dict[int, float]:
    """Object id -> displacement (m) of each object present before, except ``exclude``.

    ``before``/``after``: id -> (3,) centre (m, world). An object missing from ``after``
    (removed as residual) must be given its last centre in ``after`` by the caller.
    """
    return {
        oid: float(np.linalg.norm(after[oid] - p))
        for oid, p in before.items()
        if oid != exclude and oid in after
    }


def disturbance_cm(moved: dict[int, float], threshold: float = DISTURBANCE_THRESHOLD) -> float:
    """Sum (cm) of the displacements (m) that reach ``threshold`` (m)."""
    return CM_PER_M * sum(d for d in moved.values() if d >= threshold)
