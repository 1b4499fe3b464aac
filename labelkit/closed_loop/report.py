"""Results tables in the paper's format: Markdown per difficulty, CSV, ``results.json``.

One row per (policy, difficulty); each metric is mean ± sample std over episodes
(``metrics.summarize``). Columns follow the paper's appendix tables (Succ. Num., Fail
Num., RC, OD, SR) plus LD (Table 2) and FPS (Table 1). Units: SR in percent, OD in
centimetres (see ``metrics``), FPS in decisions per second.

Rows are laid out as the paper's Table 1: per difficulty, sections in ``POLICY_GROUPS``
order (``policy_group``), each with a Privilege column (✓ reads ground-truth boxes).
A second table per difficulty, "Why picks fail", gives the failed attempts per episode
by cause group (``CAUSE_GROUPS``; a cause code is ``metrics.attempt_cause``'s), the
commonest causes, and the mean perception errors and staleness of the attempts.
"""

from __future__ import annotations

import csv
import io
import json
import math
import statistics
from dataclasses import dataclass, field

from labelkit.closed_loop.metrics import TABLE_FIELDS, EpisodeMetrics, MetricSummary, summarize
from labelkit.picking.surface import split_refine

EXTRA_FIELDS = ("spill", "left", "attempts", "executed", "refusals", "ld_tail")
"""Per-episode counts reported beside the paper's columns (see ``metrics``)."""

TIMING_FIELDS = frozenset({"seconds_per_episode", "cpu_seconds_per_episode", "fps", "fps_std"})
"""The ``results.json`` fields measured in wall or CPU time: the only ones that differ
between runs of the same config, seeds and scene cache, however the run was split
(kills and resumes, workers, executors). Every other field, and every episode log, is
identical."""

ERROR_FIELDS = ("pose_error_cm", "angle_error_deg", "stale_cm")
"""Per-episode means of the attempts' perception errors (cm, degrees) and staleness (cm);
NaN in an episode where none was measured, skipped by the mean over episodes."""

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

POLICY_GROUPS = {
    "heuristic": "Heuristic pipeline",
    "two-stage": "Two-stage framework",
    "privileged": "Privileged two-stage framework",
    "unified": "Unified framework",
}
"""The paper's Table 1 sections, in its order: group -> section title."""

HEURISTIC_FITS = ("fit:sph", "fit:distance", "fit:random")
"""Non-privileged pipelines with a heuristic order: masks -> fitted boxes -> heuristic."""

GT_POLICIES = ("sph", "random", "distance", "height")

PAPER_NAMES = {"sph": "SPH", "random": "random", "distance": "distance", "height": "height",
               "vlm": "VLM"}  # fmt: skip
"""Order names after ``GT+`` / ``Fit+`` in a display name, as the paper writes them."""

CAUSE_GROUPS = {
    "seal": ("no_seal",),
    "grip": ("seal_lost", "dropped"),
    "aim": ("missed", "no_contact"),
    "ordering": ("contact_other", "collision_at_prepick"),
    "refusal": ("surface_tilt", "out_of_workspace", "not_exposed"),
}
"""Cause group -> the outcome codes it holds (``no_seal:REASON`` goes by ``no_seal``).

seal: the cup found no seal (rim over an edge, face too narrow, tilted or curved);
grip: the seal failed during the lift; aim: the cup touched no object (a stale pose, a
false detection) or nothing at all; ordering: the cup met another object first;
refusal: the target was out of reach before any motion. Any other code is ``other``."""

KNOWN_CAUSES = (
    "no_seal:off_face", "no_seal:narrow_face", "no_seal:tilted", "no_seal:curved",
    "seal_lost:pull", "seal_lost:moment", "seal_lost:shear", "dropped",
    "missed", "no_contact", "contact_other", "collision_at_prepick",
    "surface_tilt", "out_of_workspace", "not_exposed",
)  # fmt: skip
"""Cause codes in display order; unknown codes follow, sorted."""

OTHER_CAUSES = "other"
CAUSE_GROUP_NAMES = (*CAUSE_GROUPS, OTHER_CAUSES)
TOP_CAUSES = 3
"""Causes named in the "Why picks fail" table, commonest first."""


def policy_group(spec: str, privileged: bool) -> str:
    """The Table 1 section (a ``POLICY_GROUPS`` key) of policy ``spec``.

    ``fit:sph|distance|random``: heuristic; ``fit:vlm[:...]``: two-stage; GT policies and
    ``vlm[:...]``: privileged; ``model:*``: privileged or unified by its flag; anything
    else by its flag (privileged or heuristic). A refine suffix (``fit:sph+surface``)
    keeps the section of the spec without it."""
    spec = split_refine(spec)[0]
    name = spec.partition(":")[0]
    if spec in HEURISTIC_FITS:
        return "heuristic"
    if spec == "fit:vlm" or spec.startswith("fit:vlm:"):
        return "two-stage"
    if spec in GT_POLICIES or name == "vlm":
        return "privileged"
    if name == "model":
        return "privileged" if privileged else "unified"
    return "privileged" if privileged else "heuristic"


def display_name(spec: str, privileged: bool, refine: str = "none",
                 point: str = "face_centre") -> str:  # fmt: skip
    """The paper-style name of ``spec``: ``GT+SPH``, ``Fit+random``, ``GT+VLM (gemini)``,
    ``OrderMind`` (``OrderMind (GT boxes)`` when privileged); other specs as they are.

    An image policy aimed by the surface pick (the spec's suffix ``+surface``, else
    ``refine``, the run's ``PickConfig.refine``) gets ``SURFACE_PICK`` after its name:
    ``Fit+SPH, surface pick``; a privileged policy never does (it ignores the setting).
    Under ``point = "best_seal"`` (the run's ``PickConfig.point``, which every policy
    follows: on the true shape or on the depth image) every name gets ``BEST_SEAL``, so
    such a row is never read as the paper's face-centre row."""
    base, suffix = split_refine(spec)
    name = _paper_name(base, privileged)
    if not privileged and (suffix or refine) == "surface":
        name += SURFACE_PICK
    if point == "best_seal":
        name += BEST_SEAL
    return name


SURFACE_PICK = ", surface pick"
"""Appended to the display name of an image policy aimed by the surface pick."""

BEST_SEAL = ", best-seal contact"
"""Appended to the display name of a policy whose cup aims at the best-sealing contact
point (``PickConfig.point = "best_seal"``) instead of the face centre."""


def _paper_name(spec: str, privileged: bool) -> str:
    name, _, arg = spec.partition(":")
    if name == "model":
        return "OrderMind (GT boxes)" if privileged else "OrderMind"
    prefix = "GT"
    if name == "fit" and arg:
        prefix = "Fit"
        name, _, arg = arg.partition(":")
    if name not in PAPER_NAMES or (arg and name != "vlm"):
        return spec
    return f"{prefix}+{PAPER_NAMES[name]}" + (f" ({arg})" if arg else "")


def privilege_mark(privileged: bool) -> str:
    return "✓" if privileged else "✗"


def cause_group(cause: str) -> str:
    """The ``CAUSE_GROUPS`` key of a cause code (``OTHER_CAUSES`` when unknown)."""
    code = cause.partition(":")[0]
    for group, codes in CAUSE_GROUPS.items():
        if code in codes:
            return group
    return OTHER_CAUSES


def cause_order(causes) -> list[str]:
    """``causes`` in display order: ``KNOWN_CAUSES`` first, then the others sorted."""
    rank = {c: i for i, c in enumerate(KNOWN_CAUSES)}
    return sorted(causes, key=lambda c: (rank.get(c, len(rank)), c))


def per_episode(failures: dict[str, int], episodes: int) -> dict[str, float]:
    """Cause -> failed attempts per episode (``failures`` summed over ``episodes``)."""
    return {c: failures[c] / episodes for c in cause_order(failures)} if episodes else {}


def group_totals(failures: dict[str, float]) -> dict[str, float]:
    """Cause group -> the sum of ``failures`` (cause -> count or rate) in it, every group."""
    totals = dict.fromkeys(CAUSE_GROUP_NAMES, 0.0)
    for cause, n in failures.items():
        totals[cause_group(cause)] += n
    return totals


def top_causes(failures: dict[str, float], digits: int = 1) -> str:
    """The ``TOP_CAUSES`` commonest causes with their rates: ``no_seal:off_face 1.2, ...``."""
    ranked = sorted(cause_order(failures), key=lambda c: -failures[c])[:TOP_CAUSES]
    return ", ".join(f"{c} {failures[c]:.{digits}f}" for c in ranked if failures[c] > 0)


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
    failures: dict[str, int] = field(default_factory=dict)
    """Failed attempts per cause code, summed over the row's episodes (display order)."""
    pose_error_cm: MetricSummary = field(default_factory=lambda: summarize(()))
    """Mean ± std over episodes of the episode's mean centre error (cm)."""
    angle_error_deg: MetricSummary = field(default_factory=lambda: summarize(()))
    """Mean ± std over episodes of the episode's mean rotation error (degrees)."""
    stale_cm: MetricSummary = field(default_factory=lambda: summarize(()))
    """Mean ± std over episodes of how far targets moved between plan and attempt (cm)."""

    @property
    def group(self) -> str:
        """The Table 1 section of the row (``policy_group``)."""
        return policy_group(self.policy, self.privileged)

    @property
    def framework(self) -> str:
        """The paper-style name of the policy (``display_name``)."""
        p = self.protocol
        return display_name(self.policy, self.privileged, p.get("refine", "none"),
                            p.get("point", "face_centre"))  # fmt: skip

    @property
    def failures_per_episode(self) -> dict[str, float]:
        return per_episode(self.failures, self.episodes)

    def errors(self) -> dict[str, MetricSummary]:
        return {name: getattr(self, name) for name in ERROR_FIELDS}

    def to_json(self) -> dict:
        out: dict = {"policy": self.policy, "difficulty": self.difficulty}
        for name, s in {**self.values, **self.errors()}.items():
            out[name] = _finite(s.mean)
            out[f"{name}_std"] = _finite(s.std)
        rates = self.failures_per_episode
        out.update(
            episodes=self.episodes,
            privileged=self.privileged,
            group=self.group,
            framework=self.framework,
            seconds_per_episode=_finite(self.seconds_per_episode),
            cpu_seconds_per_episode=_finite(self.cpu_seconds_per_episode),
            end_reasons=self.end_reasons,
            failures=self.failures,
            failures_per_episode=rates,
            failure_groups_per_episode=group_totals(rates),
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
    kept); failure causes are summed over the episodes."""
    values = {
        name: summarize([float(getattr(m, name)) for m in metrics])
        for name in TABLE_FIELDS + EXTRA_FIELDS
    }
    reasons: dict[str, int] = {}
    failures: dict[str, int] = {}
    for m in metrics:
        reasons[m.end_reason] = reasons.get(m.end_reason, 0) + 1
        for cause, n in m.failures.items():
            failures[cause] = failures.get(cause, 0) + n
    median_s = statistics.median(seconds) if seconds else math.nan
    cpu = statistics.median(cpu_seconds) if cpu_seconds else math.nan
    errors = {name: summarize([float(getattr(m, name)) for m in metrics]) for name in ERROR_FIELDS}
    return ResultRow(
        policy, difficulty, len(metrics), privileged, median_s, values, reasons,
        cpu_seconds_per_episode=cpu,
        failures={c: failures[c] for c in cause_order(failures)},
        **errors,
    )  # fmt: skip


def paper_layout(rows: list[ResultRow]) -> list[ResultRow]:
    """``rows`` per difficulty (in the order the rows first name them), each difficulty's
    rows by ``POLICY_GROUPS`` section, keeping their order within a section."""
    rank = {g: i for i, g in enumerate(POLICY_GROUPS)}
    order = {d: i for i, d in enumerate(dict.fromkeys(r.difficulty for r in rows))}
    return sorted(rows, key=lambda r: (order[r.difficulty], rank[r.group]))


def markdown(rows: list[ResultRow]) -> str:
    """Per difficulty (in the order the rows first name them) the Table 1 layout and a
    "Why picks fail" table, under a line saying how the numbers were made."""
    out = []
    if rows and rows[0].protocol:
        p = rows[0].protocol
        out.append(
            f"success rule: {p.get('success_rule')}, approach: {p.get('approach')}, "
            f"replanning interval: {p.get('interval')}, "
            f"image policies' pick refine: {p.get('refine', 'none')}, "
            f"contact point: {p.get('point', 'face_centre')}\n"
        )
    laid_out = paper_layout(rows)
    for difficulty in dict.fromkeys(r.difficulty for r in laid_out):
        mine = [r for r in laid_out if r.difficulty == difficulty]
        out.append(f"### {difficulty}\n")
        out += _results_table(mine)
        out.append(f"#### Why picks fail ({difficulty}): failed attempts per episode\n")
        out += _failures_table(mine)
    return "\n".join(out)


def _results_table(rows: list[ResultRow]) -> list[str]:
    header = ["Framework", "Privilege", *(title for _, title in _MD_COLUMNS), "Episodes"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for group, members in _sections(rows):
        lines.append(_section_line(group, len(header)))
        for r in members:
            cells = [f"{r.framework} (`{r.policy}`)", privilege_mark(r.privileged)]
            cells += [r.values[name].format(_digits(name)) for name, _ in _MD_COLUMNS]
            cells.append(str(r.episodes))
            lines.append("| " + " | ".join(cells) + " |")
    return [*lines, ""]


FAILURE_COLUMNS = (
    "Failed / ep.", *(g.capitalize() for g in CAUSE_GROUP_NAMES), "Top causes",
    "Pose err. (cm)", "Angle err. (°)", "Stale (cm)",
)  # fmt: skip
"""The "Why picks fail" columns after Framework and Privilege (``failure_cells``)."""


def failure_cells(
    failures_per_episode: dict[str, float], errors: dict[str, MetricSummary]
) -> list[str]:
    """The ``FAILURE_COLUMNS`` cells from cause -> failed attempts per episode and the
    ``ERROR_FIELDS`` summaries (mean ± std; '' where not measured)."""
    groups = group_totals(failures_per_episode)
    cells = [f"{sum(groups.values()):.2f}", *(f"{groups[g]:.2f}" for g in CAUSE_GROUP_NAMES)]
    cells.append(top_causes(failures_per_episode, 2))
    for name in ERROR_FIELDS:
        s = errors[name]
        cells.append(s.format(1) if math.isfinite(s.mean) else "")
    return cells


def _failures_table(rows: list[ResultRow]) -> list[str]:
    header = ["Framework", "Privilege", *FAILURE_COLUMNS]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for group, members in _sections(rows):
        lines.append(_section_line(group, len(header)))
        for r in members:
            cells = [f"{r.framework} (`{r.policy}`)", privilege_mark(r.privileged)]
            cells += failure_cells(r.failures_per_episode, r.errors())
            lines.append("| " + " | ".join(cells) + " |")
    return [*lines, ""]


def _sections(rows: list[ResultRow]) -> list[tuple[str, list[ResultRow]]]:
    """(group, its rows) for each non-empty group of ``rows`` (already laid out)."""
    return [(g, m) for g in POLICY_GROUPS if (m := [r for r in rows if r.group == g])]


def _section_line(group: str, width: int) -> str:
    return f"| **{POLICY_GROUPS[group]}** |" + " |" * (width - 1)


def _digits(name: str) -> int:
    return 2 if name == "ld" else 1


def csv_text(rows: list[ResultRow]) -> str:
    """CSV, one row per (policy, difficulty): policy, difficulty, framework, group,
    privileged, mean and std of every metric and error, episodes, s/episode, failed
    attempts per episode by cause group, and ``failures`` as ``cause=count;...`` totals."""
    names = TABLE_FIELDS + EXTRA_FIELDS + ERROR_FIELDS
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(
        [
            "policy",
            "difficulty",
            "framework",
            "group",
            "privileged",
            *[f"{n}{s}" for n in names for s in ("", "_std")],
            "episodes",
            "seconds_per_episode",
            *[f"failures_{g}_per_episode" for g in CAUSE_GROUP_NAMES],
            "failures",
        ]  # fmt: skip
    )
    for r in rows:
        summaries = {**r.values, **r.errors()}
        stats = [v for n in names for v in (summaries[n].mean, summaries[n].std)]
        groups = group_totals(r.failures_per_episode)
        causes = ";".join(f"{c}={n}" for c, n in r.failures.items())
        writer.writerow(
            [r.policy, r.difficulty, r.framework, r.group, r.privileged, *stats, r.episodes,
             r.seconds_per_episode, *(groups[g] for g in CAUSE_GROUP_NAMES), causes]
        )  # fmt: skip
    return buf.getvalue()


def results_json(rows: list[ResultRow]) -> str:
    """``results.json``: a list with one object per row (``policy``, ``difficulty``, ``sr``,
    ``rc``, ``od``, ``succ``, ``fail``, ``ld``, ``fps`` as means, ``<name>_std`` beside;
    ``group``, ``framework``, ``failures`` and the errors), in the paper's layout: per
    difficulty by section, ``layout_index`` the row's place in its difficulty's table.
    Strict JSON: a NaN or infinity is null."""
    out = []
    index: dict[str, int] = {}
    for r in paper_layout(rows):
        item = r.to_json()
        item["layout_index"] = index.get(r.difficulty, 0)
        index[r.difficulty] = item["layout_index"] + 1
        out.append(item)
    return json.dumps(out, indent=1, allow_nan=False) + "\n"


def _finite(value: float) -> float | None:
    """JSON has no NaN or infinity: those become null."""
    return value if math.isfinite(value) else None
