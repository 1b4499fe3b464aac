"""Results tables in the paper's format: Markdown per difficulty, CSV, ``results.json``.

One row per (policy, difficulty); each metric is mean ± sample std over episodes
(``metrics.summarize``). Columns follow the paper's appendix tables (Succ. Num., Fail
Num., RC, OD, SR) plus LD (Table 2) and FPS (Table 1). Units: SR in percent, OD in
centimetres (see ``metrics``), FPS in decisions per second.
"""

from __future__ import annotations

import csv
import io
import json
import math
import statistics
from dataclasses import dataclass, field

from labelkit.closed_loop.metrics import TABLE_FIELDS, EpisodeMetrics, MetricSummary, summarize

EXTRA_FIELDS = ("spill", "left", "attempts", "executed", "refusals", "ld_tail")
"""Per-episode counts reported beside the paper's columns (see ``metrics``)."""

_MD_COLUMNS = (
    ("succ", "Succ. Num. ↑"),
    ("fail", "Fail Num. ↓"),
    ("rc", "RC ↓"),
    ("od", "OD (cm) ↓"),
    ("sr", "SR (%) ↑"),
    ("ld", "LD ↓"),
    ("fps", "FPS ↑"),
    ("refusals", "Refusals"),
    ("left", "Left"),
    ("spill", "Spill"),
)


@dataclass
class ResultRow:
    """Aggregated metrics of one policy on one difficulty."""

    policy: str
    difficulty: str
    episodes: int
    privileged: bool
    seconds_per_episode: float
    values: dict[str, MetricSummary] = field(default_factory=dict)
    end_reasons: dict[str, int] = field(default_factory=dict)
    protocol: dict = field(default_factory=dict)
    """How the numbers were made: ``success_rule``, ``approach``, ``interval``."""
    cpu_seconds_per_episode: float = math.nan
    """Median CPU seconds of one episode's process (scene build included)."""

    def to_json(self) -> dict:
        out: dict = {"policy": self.policy, "difficulty": self.difficulty}
        for name, s in self.values.items():
            out[name] = _finite(s.mean)
            out[f"{name}_std"] = _finite(s.std)
        out.update(
            episodes=self.episodes,
            privileged=self.privileged,
            seconds_per_episode=_finite(self.seconds_per_episode),
            cpu_seconds_per_episode=_finite(self.cpu_seconds_per_episode),
            end_reasons=self.end_reasons,
        )
        out.update(self.protocol)
        return out


def aggregate(
    policy: str,
    difficulty: str,
    privileged: bool,
    metrics: list[EpisodeMetrics],
    seconds: list[float],
    cpu_seconds: list[float] | None = None,
) -> ResultRow:
    """One row from the episodes' metrics and wall (and CPU) seconds per episode (medians
    kept)."""
    values = {
        name: summarize([float(getattr(m, name)) for m in metrics])
        for name in TABLE_FIELDS + EXTRA_FIELDS
    }
    reasons: dict[str, int] = {}
    for m in metrics:
        reasons[m.end_reason] = reasons.get(m.end_reason, 0) + 1
    median_s = statistics.median(seconds) if seconds else math.nan
    cpu = statistics.median(cpu_seconds) if cpu_seconds else math.nan
    row = ResultRow(policy, difficulty, len(metrics), privileged, median_s, values, reasons)
    row.cpu_seconds_per_episode = cpu
    return row


def markdown(rows: list[ResultRow]) -> str:
    """One Markdown table per difficulty, in the order the rows first name them, under a
    line saying how the numbers were made (success rule, approach, interval)."""
    out = []
    if rows and rows[0].protocol:
        p = rows[0].protocol
        out.append(
            f"success rule: {p.get('success_rule')}, approach: {p.get('approach')}, "
            f"replanning interval: {p.get('interval')}\n"
        )
    for difficulty in dict.fromkeys(r.difficulty for r in rows):
        out.append(f"### {difficulty}\n")
        header = ["Policy", "Privilege", *(title for _, title in _MD_COLUMNS), "Episodes"]
        out.append("| " + " | ".join(header) + " |")
        out.append("|" + "---|" * len(header))
        for r in (r for r in rows if r.difficulty == difficulty):
            cells = [r.policy, "yes" if r.privileged else "no"]
            cells += [r.values[name].format(_digits(name)) for name, _ in _MD_COLUMNS]
            cells.append(str(r.episodes))
            out.append("| " + " | ".join(cells) + " |")
        out.append("")
    return "\n".join(out)


def _digits(name: str) -> int:
    return 2 if name == "ld" else 1


def csv_text(rows: list[ResultRow]) -> str:
    """CSV: policy, difficulty, then mean and std of every metric, episodes, s/episode."""
    names = TABLE_FIELDS + EXTRA_FIELDS
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(
        [
            "policy",
            "difficulty",
            *[f"{n}{s}" for n in names for s in ("", "_std")],
            "episodes",
            "seconds_per_episode",
        ]  # fmt: skip
    )
    for r in rows:
        stats = [v for n in names for v in (r.values[n].mean, r.values[n].std)]
        writer.writerow([r.policy, r.difficulty, *stats, r.episodes, r.seconds_per_episode])
    return buf.getvalue()


def results_json(rows: list[ResultRow]) -> str:
    """``results.json``: a list with one object per row (``policy``, ``difficulty``, ``sr``,
    ``rc``, ``od``, ``succ``, ``fail``, ``ld``, ``fps`` as means, ``<name>_std`` beside)."""
    return json.dumps([r.to_json() for r in rows], indent=1, allow_nan=False) + "\n"


def _finite(value: float) -> float | None:
    """JSON has no NaN or infinity: those become null."""
    return value if math.isfinite(value) else None
