"""The ``[label.physics]`` section: how the physics labeller searches, scores and audits.

Every choice the paper leaves open (it has no physics labeller) is a field here, each
documented where it is used (``labelkit.physics.rank`` and ``trial``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from labelkit.picking.config import PickConfig, SimSettings
from labelkit.picking.displacement import DISTURBANCE_THRESHOLD

SEARCHES = ("one_step", "greedy")


@dataclass
class PhysicsConfig:
    """Candidates, search, utility and the closed loop's pick and settle settings.

    search: ``one_step`` (default) tries every candidate from the sample's own state and
        ranks them by utility; ``greedy`` takes the best successful candidate, continues
        from the state it leaves, and repeats ``depth`` times (cost ~ ``depth`` x).
    depth: greedy only: picks chosen by simulation before the rest is ranked.
    top_m / random_m: candidates per state: the first ``top_m`` objects of the SPH order
        plus ``random_m`` others drawn at random (seeded by ``seed`` and the sample id).
    extend: when no candidate succeeds, up to this many more objects are tried, in SPH
        order, until one does (so a sample whose SPH top is out of reach still gets a
        grounded first pick).
    audit_k: the first ``audit_k`` picks of every other labeller's ranking are tried too
        (from the sample's state), so the card can say how often each labeller's first
        picks fail; 0 turns the audit off and tries only the candidates.
    success_weight / disturbance_weight / residual_weight: the utility of an attempt,
        ``success_weight * [success] - disturbance_weight * OD_cm - residual_weight *
        residuals`` (see ``rank.utility``).
    disturbance_threshold: displacements (m) below this are settling drift (the eval's
        default, 5 mm); a pick that moves another object further, or makes one fall or
        leave the workspace, is *disturbing*.
    pick / sim: the closed loop's suction model and settle settings
        (``labelkit.picking.config``), so a label and an evaluation judge a pick alike.
    """

    search: str = "one_step"
    depth: int = 2
    top_m: int = 3
    random_m: int = 2
    extend: int = 3
    audit_k: int = 3
    success_weight: float = 10.0
    disturbance_weight: float = 1.0
    residual_weight: float = 5.0
    disturbance_threshold: float = DISTURBANCE_THRESHOLD
    seed: int = 0
    pick: PickConfig = field(default_factory=PickConfig)
    sim: SimSettings = field(default_factory=SimSettings)

    def __post_init__(self) -> None:
        if isinstance(self.pick, dict):
            self.pick = PickConfig(**self.pick)
        if isinstance(self.sim, dict):
            self.sim = SimSettings(**self.sim)
        if self.search not in SEARCHES:
            raise ValueError(f"search: one of {SEARCHES}, got {self.search!r}")
        for name in ("depth", "top_m", "random_m", "extend", "audit_k"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name}: must be an integer >= 0, got {value!r}")
        if self.depth < 1:
            raise ValueError(f"depth: must be >= 1, got {self.depth}")
        if self.top_m + self.random_m < 1:
            raise ValueError("top_m + random_m: at least one candidate per state")
        for name in ("success_weight", "disturbance_weight", "residual_weight"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: must be a finite number >= 0, got {value!r}")
        if not self.disturbance_threshold > 0:
            raise ValueError(
                f"disturbance_threshold: must be > 0, got {self.disturbance_threshold}"
            )
