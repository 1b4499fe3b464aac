"""``PriorsConfig``: the thresholds of the spatial priors and the prompt attributes.

The paper fixes the definitions but leaves the thresholds open. The defaults below are
chosen for the five YCB boxes of the benchmark (min-volume oriented boxes, metres):

| object          | edges (m)              | volume (m^3) | faces (m^2)             |
|-----------------|------------------------|--------------|-------------------------|
| cracker_box     | 0.0717 0.1636 0.2138   | 2.51e-3      | 0.0350 0.0153 0.0117    |
| sugar_box       | 0.0452 0.0921 0.1762   | 7.33e-4      | 0.0162 0.0080 0.0042    |
| potted_meat_can | 0.0573 0.0834 0.1015   | 4.85e-4      | 0.0085 0.0058 0.0048    |
| pudding_box     | 0.0383 0.0897 0.1130   | 3.88e-4      | 0.0101 0.0043 0.0034    |
| gelatin_box     | 0.0298 0.0727 0.0894   | 1.94e-4      | 0.0065 0.0027 0.0022    |

- ``size``: *large* when the box volume is at least 6.0e-4 m^3 (0.6 l), which falls in the
  gap between the potted meat can (0.49 l) and the sugar box (0.73 l): cracker and sugar
  boxes are large, the other three small, whatever their pose.
- ``box_area``: *large* when the top face (the face whose normal is closest to world z,
  the face the suction cup seals on) is at least 0.011 m^2. That lies between the
  pudding box's largest face (0.0101) and the cracker box's smallest face (0.0117): a
  cracker box is large in every pose, a sugar box only when lying flat, the rest never.
- ``rotation_degree``: *small* when the tilt (angle between world z and the box axis
  closest to it) is at most 20 degrees. Boxes lying on the table or on a flat stack stay
  well under 10 degrees; boxes leaning on a neighbour exceed 20 degrees. Suction cups
  tolerate a surface tilt of roughly 10-20 degrees.
- ``reachable``: the object's centre lies in the reachable workspace W
  (``priors.workspace.in_workspace``) and its pick face (the most upward face) is tilted
  at most ``reach_max_tilt_deg`` (60 degrees, the closed loop's approach limit). The paper
  starts every scene in reach; objects pushed out of W during picking stay in the scene
  and are ranked last by SPH.
- Isolation threshold tau: the suction-cup radius plus a safety margin (see
  ``ISOLATION_SAFETY_MARGIN``): a neighbour at least tau away from an object's footprint
  leaves room for the cup's rim beside the object's edge and for the object to swing
  slightly while being lifted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

from priors.workspace import MAX_APPROACH_TILT_DEG, SUCTION_CUP_RADIUS

ISOLATION_SAFETY_MARGIN = 0.01
"""Metres added to the suction-cup radius to form the default isolation threshold tau:
about the positioning error of a pick plus the sway of a lifted box."""

DEFAULT_ISOLATION_THRESHOLD = SUCTION_CUP_RADIUS + ISOLATION_SAFETY_MARGIN
"""Default tau in metres (0.015 + 0.01 = 0.025 m)."""

HASH_IF_SET_METADATA = {"labelkit_hash_if_set": True}
"""``labelkit.config.HASH_IF_SET`` spelled here (``priors`` imports nothing above it; a
test checks the two are equal): fields added after builds were made enter the config
hash only once set."""


@dataclass(frozen=True)
class PriorsConfig:
    """Thresholds of the spatial priors and attributes (metres, square/cubic metres, degrees).

    isolation_threshold: tau, metres; ``is_isolated`` when the footprint distance to every
        other object is >= tau. Must be > 0 (so that isolated implies topmost).
    size_large_min_volume: m^3; ``size`` is "large" when the box volume is >= this.
    box_area_large_min: m^2; ``box_area`` is "large" when the top-face area is >= this.
    rotation_small_max_deg: degrees; ``rotation_degree`` is "small" when tilt <= this.
    reach_max_tilt_deg: degrees; ``reachable`` needs the pick face (the most upward face)
        tilted at most this from horizontal, as well as the centre inside the workspace W.
        The default is the closed loop's approach limit (``MAX_APPROACH_TILT_DEG``).
    """

    isolation_threshold: float = DEFAULT_ISOLATION_THRESHOLD
    size_large_min_volume: float = 6.0e-4
    box_area_large_min: float = 0.011
    rotation_small_max_deg: float = 20.0
    reach_max_tilt_deg: float = field(default=MAX_APPROACH_TILT_DEG, metadata=HASH_IF_SET_METADATA)

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"{f.name}: expected a number, got {value!r}")
            if not math.isfinite(value) or value <= 0.0:
                raise ValueError(f"{f.name}: must be finite and > 0, got {value!r}")
        if self.reach_max_tilt_deg > 90.0:
            raise ValueError(
                f"reach_max_tilt_deg: must be <= 90 degrees, got {self.reach_max_tilt_deg!r}"
            )
        if self.rotation_small_max_deg >= 90.0:
            raise ValueError(
                f"rotation_small_max_deg: must be < 90 degrees, got {self.rotation_small_max_deg!r}"
            )
