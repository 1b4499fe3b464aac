"""Validated config of the closed-loop evaluator.

``EvalConfig`` (a plain dataclass that checks itself in ``__post_init__`` and raises
``ValueError`` naming the field): which policies on which difficulties, how many
episodes, the replanning interval, seeds and workers. It holds the pick's settings
(``pick``: ``labelkit.picking.config.PickConfig``) and the settle's (``sim``:
``SimSettings``), and the evaluator's earlier settings for comparison (``LEGACY_*``).

Every motion is capped in simulation steps, never in wall-clock time, so an episode is a
pure function of (config, policy, difficulty, episode index).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from generators.sim.config import SimConfig
from labelkit.closed_loop.cost import EvalCost
from labelkit.closed_loop.perception_config import PerceptionConfig
from labelkit.config import RUN_ONLY
from labelkit.picking.config import PickConfig, SimSettings, check_positive, check_positive_int
from labelkit.picking.displacement import DISTURBANCE_THRESHOLD
from labelkit.viz.config import RecordConfig
from schemas.records import DIFFICULTIES
from vlm_clients.config import LabelConfig

PAPER_INTERVALS = (1, 5, 10)
"""Replanning intervals of the paper's order-stability study (Table 2)."""


LEGACY_PICK = {
    "prepick_clearance": 0.10,
    "approach_travel": 0.13,
    "lift_mode": "full",
    "prepick_fallback_clearance": 0.10,
}
"""``PickConfig`` fields of the evaluator before its speed settings (a 10 cm guarded
approach, every step of the lift simulated): ``--set pick.KEY=VALUE`` each, or
``pick = {...}``, to compare (``benchmarks/bench_eval.py --compare``)."""


LIVE_PICK = {"aim": "live", "seal": "rigid", "lift_accel": 0.0}
"""``PickConfig`` fields of the evaluator before the perception settings: every pick
aimed at the live true pose, a seal that always forms and holds, an instant lift."""

LEGACY_SIM = {"settle_min_steps": 240, "settle_speed": 1e-3}
"""``SimSettings`` fields of the evaluator before its speed settings (every settle at
least 1 s, at rest below 1 mm/s)."""

LEGACY_EVAL = {"scene_cache": False}
"""``EvalConfig`` fields before the speed settings: every episode builds its scene."""


def legacy_config(cfg: EvalConfig) -> EvalConfig:
    """``cfg`` with the evaluator's settings from before its speed work (``LEGACY_*``)
    and its perception work (``LIVE_PICK``)."""
    import dataclasses

    return dataclasses.replace(
        cfg,
        **LEGACY_EVAL,
        pick=dataclasses.replace(cfg.pick, **LEGACY_PICK, **LIVE_PICK),
        sim=dataclasses.replace(cfg.sim, **LEGACY_SIM),
    )


@dataclass
class EvalConfig:
    """One evaluation run: policies x difficulties x episodes.

    ``policies``: registry names (``sph``, ``random``, ``distance``, ``height``, ``vlm``,
    ``vlm:PROVIDER``, ``model:CHECKPOINT``). ``interval``: replan every this many attempts
    (the paper uses 1, 5 and 10). ``base_seed``: held-out scene seeds derive from it, the
    same for every policy. ``scene``: the generator's config (object set, objects per
    difficulty, renderer; its width x height is also the observation and frame size, used
    only by policies that read images and for frames).
    ``max_attempts_factor``: attempt cap = factor x objects in the workspace at the start.
    ``max_consecutive_failures``: the episode ends after this many failed attempts in a row.
    ``disturbance_threshold``: displacements (m) below it are settling drift, ignored.
    ``refusal_move_m`` / ``refusal_turn_deg``: a target refused before any motion is not
    offered again until its centre moved more than this (m) or it turned more than this
    (degrees). ``fill_rounds``: generated scenes drop replacements for objects that left
    the workspace, at most this many rounds, so episodes start with every object in reach.
    ``frames_episodes``: how many episodes per (policy, difficulty) save annotated frames.
    ``vlm``: the labellers the ``vlm`` policy may use (the label stage's config; the
    offline labeller by default); ``vlm_cache``: its SQLite response cache ("" = memory).
    """

    policies: list[str] = field(default_factory=lambda: ["sph", "random", "distance"])
    difficulties: list[str] = field(default_factory=lambda: list(DIFFICULTIES))
    episodes: int = 20
    interval: int = 1
    base_seed: int = 900_000
    max_attempts_factor: float = 3.0
    max_consecutive_failures: int = 10
    disturbance_threshold: float = DISTURBANCE_THRESHOLD
    refusal_move_m: float = 0.005
    refusal_turn_deg: float = 5.0
    fill_rounds: int = 12
    workers: int = field(default=1, metadata=RUN_ONLY)
    executor: str = field(default="local", metadata=RUN_ONLY)
    """Where episodes run (``labelkit.executors``): ``local`` (a process pool of
    ``workers``; in this process for one) or ``ray`` (``address``: a cluster to join,
    "" = a local Ray started for the run)."""
    address: str = field(default="", metadata=RUN_ONLY)
    frames_episodes: int = 0
    progress: bool = field(default=True, metadata=RUN_ONLY)
    pick: PickConfig = field(default_factory=PickConfig)
    sim: SimSettings = field(default_factory=SimSettings)
    scene: SimConfig = field(default_factory=SimConfig)
    vlm: LabelConfig = field(default_factory=LabelConfig)
    vlm_cache: str = ""
    scene_cache: bool = True
    """Keep each built scene as a pose snapshot in ``OUT/scenes`` and start every episode
    of that scene (every policy, interval and rerun) from it
    (``labelkit.closed_loop.scenes``); false: build the scene for every episode."""
    record: RecordConfig = field(default_factory=RecordConfig)
    """``[eval.record]``: Rerun recordings of episodes (``labelkit.viz.episode``)."""
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    """``[eval.perception]``: the ``fit:ORDER`` policies' stand-in segmenter and box fitter
    (``labelkit.closed_loop.perception``)."""
    cost: EvalCost = field(default_factory=EvalCost, metadata=RUN_ONLY)
    """``[eval.cost]``: measured cost per episode, what ``eval --plan`` estimates from
    (``labelkit.closed_loop.cost``)."""

    def __post_init__(self) -> None:
        if isinstance(self.pick, dict):
            self.pick = PickConfig(**self.pick)
        if isinstance(self.sim, dict):
            self.sim = SimSettings(**self.sim)
        if isinstance(self.scene, dict):
            self.scene = SimConfig(**self.scene)
        if isinstance(self.vlm, dict):
            self.vlm = LabelConfig(**self.vlm)
        if isinstance(self.record, dict):
            self.record = RecordConfig(**self.record)
        if isinstance(self.perception, dict):
            self.perception = PerceptionConfig(**self.perception)
        if isinstance(self.cost, dict):
            self.cost = EvalCost(**self.cost)
        if self.executor not in ("local", "ray"):
            raise ValueError(f"executor must be 'local' or 'ray', got {self.executor!r}")
        if not self.policies or not all(isinstance(p, str) and p for p in self.policies):
            raise ValueError(f"policies must be a non-empty list of names, got {self.policies!r}")
        if len(set(self.policies)) != len(self.policies):
            raise ValueError(f"policies must not repeat a name, got {self.policies!r}")
        if not self.difficulties or any(d not in DIFFICULTIES for d in self.difficulties):
            raise ValueError(
                f"difficulties must be among {DIFFICULTIES}, got {self.difficulties!r}"
            )
        check_positive_int("episodes", self.episodes)
        check_positive_int("interval", self.interval)
        check_positive_int("max_consecutive_failures", self.max_consecutive_failures)
        check_positive_int("workers", self.workers)
        check_positive("max_attempts_factor", self.max_attempts_factor)
        check_positive("disturbance_threshold", self.disturbance_threshold)
        check_positive("refusal_move_m", self.refusal_move_m)
        check_positive("refusal_turn_deg", self.refusal_turn_deg)
        if not isinstance(self.fill_rounds, int) or self.fill_rounds < 0:
            raise ValueError(f"fill_rounds must be >= 0, got {self.fill_rounds!r}")
        if not isinstance(self.base_seed, int) or self.base_seed < 0:
            raise ValueError(f"base_seed must be a non-negative integer, got {self.base_seed!r}")
        if not isinstance(self.frames_episodes, int) or self.frames_episodes < 0:
            raise ValueError(f"frames_episodes must be >= 0, got {self.frames_episodes!r}")
