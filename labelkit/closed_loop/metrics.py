"""The paper's closed-loop metrics, in measurable terms (see the package docs).

Per episode (``EpisodeMetrics``), from the attempts of one episode:

- ``sr``: successful picks / attempts, in percent. An attempt is every time the robot
  goes for an object the policy chose: an **executed** attempt (the robot moved) or a
  **refusal** (the target was out of reach before any motion: ``surface_tilt``,
  ``out_of_workspace``, or ``not_exposed`` when that pre-check is on). A refusal counts
  as one failed attempt, once per target pose: the episode does not offer a refused
  target again until it moves (the paper counts every chosen pick, and a robot that
  cannot reach its target has failed that pick; counting it again on every replan of
  an unchanged object would charge one unreachable object many times).
- ``succ``, ``fail``: successful and failed attempts (refusals included in ``fail``).
  ``executed``, ``refusals``: the attempts split by whether the robot moved.
- ``rc``: objects that left the reachable workspace W *because of the robot's actions*
  (counted after the settle that follows each attempt). ``spill``: objects already out of
  W when the scene finished settling, before the first action; never in ``rc``.
  ``left``: objects of the starting set not picked at the end (= ``n0 - succ``), which is
  what the paper's RC column adds up to (its Succ. Num. + RC = the object count).
- ``od``: object disturbance, centimetres: for each executed attempt (one that moved
  the robot, i.e. not refused before moving), the sum over the other objects of their
  displacement between the settled scene before and after the attempt, counting only
  displacements of at least ``disturbance_threshold`` (5 mm by default: settled piles
  drift 0.3-2.8 mm); averaged over the episode's executed attempts.
- ``ld``: mean Levenshtein distance between consecutive plans (id sequences, as the
  policy returned them, so removed objects count as deletions).
- ``ld_tail``: the reshuffling part of LD alone: mean Levenshtein distance between the
  previous plan less the objects gone since (picked or removed, in its order) and the
  new plan. At interval K, ``ld`` is at least about K (K picks are deletions), while
  ``ld_tail`` is 0 for a policy that keeps its order. The paper's Table 2 does not say
  which it reports; its LD of 7.5 at interval 10 is below the ``ld`` floor, so
  ``ld_tail`` may be the closer comparison.
- ``fps``: decisions per second = 1 / median wall time of the policy's ``plan`` call.
- ``failures``: failed attempts per cause: the outcome code, or ``no_seal:REASON`` /
  ``seal_lost:REASON`` for the seal's failures (``labelkit.picking.outcomes``).
- ``pose_error_cm`` / ``angle_error_deg``: mean distance between the believed and the
  true centre (cm), and rotation error up to box symmetry (degrees), over the attempts
  whose believed box could be paired with an object; the truth is taken at planning
  time, so this is the perception error. ``stale_cm``: mean distance (cm) the concerned
  object moved between planning and the attempt (the staleness of a kept plan).
- ``tool_change_s``: robot time (s) the episode spent changing cups (each attempt
  that mounted another cup of the tool costs ``PickConfig.cup_change_s``).
- ``wrong_picks``: wrongly gripped objects carried out of the scene
  (``on_wrong_contact = "bin"``): neither a success nor in ``rc``; they count in
  ``left``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np


def levenshtein(a: Sequence[int], b: Sequence[int]) -> int:
    """Edit distance (insertions, deletions, substitutions; unit costs) between sequences."""
    prev = list(range(len(b) + 1))
    for i, x in enumerate(a, start=1):
        cur = [i] + [0] * len(b)
        for j, y in enumerate(b, start=1):
            cur[j] = min(prev[j] + 1, cur[j - 1] + 1, prev[j - 1] + (x != y))
        prev = cur
    return prev[-1]


@dataclass
class EpisodeMetrics:
    """The metrics of one episode (see the module docs for each definition)."""

    n0: int
    succ: int
    fail: int
    rc: int
    spill: int
    left: int
    od: float
    ld: float
    fps: float
    attempts: int
    end_reason: str
    executed: int = 0
    refusals: int = 0
    ld_tail: float = 0.0
    failures: dict[str, int] = field(default_factory=dict)
    pose_error_cm: float = math.nan
    angle_error_deg: float = math.nan
    stale_cm: float = math.nan
    tool_change_s: float = 0.0
    wrong_picks: int = 0

    @property
    def sr(self) -> float:
        return 100.0 * self.succ / self.attempts if self.attempts else 0.0

    def to_dict(self) -> dict:
        out = asdict(self)
        out["sr"] = self.sr
        return out


def episode_metrics(
    attempts: list[dict],
    plans: list[list[int]],
    plan_seconds: list[float],
    n0: int,
    spill: int,
    end_reason: str,
) -> EpisodeMetrics:
    """Metrics from an episode's attempt records (``outcome``, ``od_cm``, ``executed``,
    ``residuals``), its plans in order, and the wall time (s) of each ``plan`` call."""
    succ = sum(a["outcome"] == "success" for a in attempts)
    executed = [a["od_cm"] for a in attempts if a["executed"]]
    lds = [levenshtein(p, q) for p, q in zip(plans, plans[1:], strict=False)]
    tails = [levenshtein(plan_tail(p, q), q) for p, q in zip(plans, plans[1:], strict=False)]
    median_s = float(np.median(plan_seconds)) if plan_seconds else math.nan
    return EpisodeMetrics(
        n0=n0,
        succ=succ,
        fail=len(attempts) - succ,
        rc=sum(len(a["residuals"]) for a in attempts),
        tool_change_s=sum(a.get("cup_change_s", 0.0) for a in attempts),
        wrong_picks=sum(a.get("binned") is not None for a in attempts),
        spill=spill,
        left=n0 - succ,
        od=float(np.mean(executed)) if executed else 0.0,
        ld=float(np.mean(lds)) if lds else 0.0,
        fps=1.0 / median_s if median_s > 0 else math.inf,
        attempts=len(attempts),
        end_reason=end_reason,
        executed=len(executed),
        refusals=len(attempts) - len(executed),
        ld_tail=float(np.mean(tails)) if tails else 0.0,
        failures=failure_causes(attempts),
        pose_error_cm=_mean_of(attempts, "pose_error_cm"),
        angle_error_deg=_mean_of(attempts, "angle_error_deg"),
        stale_cm=_mean_of(attempts, "stale_cm"),
    )


def attempt_cause(attempt: dict) -> str:
    """An attempt's cause code: its outcome, with the seal's reason when it has one."""
    reason = attempt.get("reason") or ""
    return f"{attempt['outcome']}:{reason}" if reason else attempt["outcome"]


def failure_causes(attempts: list[dict]) -> dict[str, int]:
    """Failed attempts per cause code (sorted by code)."""
    counts: dict[str, int] = {}
    for a in attempts:
        if a["outcome"] != "success":
            cause = attempt_cause(a)
            counts[cause] = counts.get(cause, 0) + 1
    return dict(sorted(counts.items()))


def _mean_of(attempts: list[dict], key: str) -> float:
    values = [a[key] for a in attempts if a.get(key) is not None]
    return float(np.mean(values)) if values else math.nan


def plan_tail(previous: Sequence[int], new: Sequence[int]) -> list[int]:
    """The previous plan's ids still offered in ``new`` (the scene's objects then), in
    the previous plan's order."""
    present = set(new)
    return [oid for oid in previous if oid in present]


TABLE_FIELDS = ("sr", "rc", "od", "succ", "fail", "ld", "fps")
"""The results table's metric columns, in the paper's order plus LD and FPS."""


@dataclass
class MetricSummary:
    """Mean and sample standard deviation (ddof=1; 0 for one episode) over ``count``
    episodes with a finite value (-1: not known)."""

    mean: float
    std: float
    count: int = -1

    def format(self, digits: int = 1) -> str:
        return format_mean_std(self.mean, self.std, self.count, digits)


def format_mean_std(mean: float | None, std: float | None, count: int, digits: int = 1) -> str:
    """``mean ± std``, or ``n/a`` with the reason where a number would mislead: no finite
    value (``n/a (not measured)``), one episode (``± n/a (1 episode)``: no spread)."""
    if mean is None or not math.isfinite(mean):
        return "n/a (not measured)"
    text = f"{mean:.{digits}f}"
    if count == 1:
        return f"{text} ± n/a (1 episode)"
    if std is None or not math.isfinite(std):
        return f"{text} ± n/a"
    return f"{text} ± {std:.{digits}f}"


def summarize(values: Sequence[float]) -> MetricSummary:
    """Mean ± std of finite values; NaN when none are finite."""
    arr = np.array([v for v in values if math.isfinite(v)], dtype=np.float64)
    if arr.size == 0:
        return MetricSummary(math.nan, math.nan, 0)
    std = float(arr.std(ddof=1)) if arr.size > 1 else 0.0
    return MetricSummary(float(arr.mean()), std, int(arr.size))
