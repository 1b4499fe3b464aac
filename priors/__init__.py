"""Spatial priors, object attributes and the SPH order: pure numpy geometry.

Imports numpy and ``schemas.records`` only: no simulator, network or deep-learning
library. Also the lowest home of what several floors share: ``priors.workspace`` (the
scene and camera constants), ``priors.rotations`` (quaternions, Euler angles, box
corners) and ``priors.ranking`` (Kendall tau). Entry points:

- ``compute_priors(objects, ee_pose, cfg) -> ScenePriorResult``: independence and
  local-optimality priors plus the prompt attributes, vectorised over the scene.
- ``prompt_attributes(result)`` / ``object_attributes(result)``: per-object dicts with the
  prompt template's fields / ``schemas.records.ObjectAttributes``; ``prompt_row(id,
  attrs)`` builds one such dict from a stored ``ObjectAttributes``.
- ``sph_order(objects, ee_pose, cfg)``: the spatial-priors heuristic pick order (ids).
"""

from priors.config import DEFAULT_ISOLATION_THRESHOLD, ISOLATION_SAFETY_MARGIN, PriorsConfig
from priors.scene import (
    ScenePriorResult,
    compute_priors,
    object_attributes,
    prompt_attributes,
    prompt_row,
)
from priors.sph import sph_order, sph_order_from_priors, sph_sort_keys

__all__ = [
    "DEFAULT_ISOLATION_THRESHOLD",
    "ISOLATION_SAFETY_MARGIN",
    "PriorsConfig",
    "ScenePriorResult",
    "compute_priors",
    "object_attributes",
    "prompt_attributes",
    "prompt_row",
    "sph_order",
    "sph_order_from_priors",
    "sph_sort_keys",
]
