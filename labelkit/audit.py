"""Label audits of an exported benchmark: agreement by labeller and the physics audit.

Both are accumulated one exported sample at a time (``LabelAudit.add_sample``), written
by the dataset card beside ``README.md`` as ``label_audit.json`` (``AUDIT_FILE``) and
printed by ``labelkit info``.

Agreement by labeller: for each labeller name, the Kendall tau
(``priors.ranking.kendall_tau``) of each of its *valid* rankings to the sample's
consensus ``order``; the mean over the rankings whose tau is defined (two or more ids
in common), with the number of rankings and of defined taus.

Physics audit: the physics labeller tries picks in simulation and writes one label row
per sim sample, recognised by its model ``PHYSICS_MODEL`` (its labeller name is
configurable), whose ``raw_text`` is JSON in the ``PHYSICS_FORMAT`` layout::

    {"format": "labelkit-physics-1", "audit_k": 3, "outcomes": [
        {"id": 7, "depth": 0, "success": true, "disturbing": false, ...}, ...], ...}

Only depth-0 outcomes (picks tried from the sample's own state) are used. A pick is
*bad* when ``success`` is false or ``disturbing`` is true. For every valid non-physics
label of a sim sample with a physics row, and for the consensus order itself (reported
as ``CONSENSUS``), the first ``audit_k`` ids of the ranking are looked up: an id with a
depth-0 outcome is *known* and counted as failed / disturbing / bad. Per labeller:

- rankings: rankings audited;
- mean bad: bad picks among the first k, per ranking (bad / rankings);
- bad, failed, disturbing: fractions of the known picks (a pick may be both failed and
  disturbing; bad is either);
- coverage: known / (k * rankings), the share of the first-k slots with an outcome (a
  ranking shorter than k leaves slots empty).

A sim sample whose physics ``raw_text`` does not parse (not JSON, another format, a
missing or ill-typed field) is counted as ``unparsed`` and audits nothing; a sample
with several physics rows uses the first one that parses. Real samples are skipped.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from priors.ranking import kendall_tau
from schemas.records import Label

PHYSICS_FORMAT = "labelkit-physics-1"
"""``format`` of the physics labeller's ``raw_text`` JSON."""

PHYSICS_MODEL = "physics-sim"
"""``Label.model`` of every physics row."""

CONSENSUS = "consensus"
"""Name the consensus order is reported under in the audit."""

AUDIT_FILE = "label_audit.json"
"""Written beside the dataset card (``labelkit.card.write_card``)."""

AUDIT_FILE_FORMAT = "labelkit-label-audit-1"


# --------------------------------------------------------------------------- physics rows


@dataclass(frozen=True)
class PickOutcome:
    """One depth-0 pick tried in simulation: did it hold, did it disturb the others."""

    id: int
    success: bool
    disturbing: bool

    @property
    def bad(self) -> bool:
        return not self.success or self.disturbing


@dataclass(frozen=True)
class PhysicsRecord:
    """A parsed physics row: ``audit_k`` and object id -> its depth-0 ``PickOutcome``."""

    audit_k: int
    outcomes: dict[int, PickOutcome]


def is_physics_label(label: Label) -> bool:
    return label.model == PHYSICS_MODEL


def _is_int(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def parse_physics(raw_text: str) -> PhysicsRecord | None:
    """The physics row's JSON (``PHYSICS_FORMAT``), or None when it does not parse.

    Only depth-0 outcomes are kept (the first one per id); an outcome without an
    integer ``id`` and ``depth`` and boolean ``success`` and ``disturbing`` makes the
    whole row unparsed, as do a missing ``outcomes`` list or an ``audit_k`` below 1.
    """
    try:
        data = json.loads(raw_text)
    except (TypeError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("format") != PHYSICS_FORMAT:
        return None
    audit_k, outcomes = data.get("audit_k"), data.get("outcomes")
    if not (_is_int(audit_k) and audit_k >= 1 and isinstance(outcomes, list)):
        return None
    found: dict[int, PickOutcome] = {}
    for item in outcomes:
        if not isinstance(item, dict):
            return None
        oid, depth = item.get("id"), item.get("depth")
        success, disturbing = item.get("success"), item.get("disturbing")
        if not (_is_int(oid) and _is_int(depth)):
            return None
        if not (isinstance(success, bool) and isinstance(disturbing, bool)):
            return None
        if depth == 0 and oid not in found:
            found[oid] = PickOutcome(oid, success, disturbing)
    return PhysicsRecord(audit_k=audit_k, outcomes=found)


# --------------------------------------------------------------------------- tallies


def _ratio(num: float, den: float) -> float:
    return num / den if den else math.nan


@dataclass
class AgreementTally:
    """One labeller's valid rankings against the consensus (sum of defined taus)."""

    rankings: int = 0
    defined: int = 0
    tau_sum: float = 0.0

    def add(self, ranking: Sequence[int], order: Sequence[int]) -> None:
        self.rankings += 1
        tau = kendall_tau(_distinct(ranking), order)
        if not math.isnan(tau):
            self.defined += 1
            self.tau_sum += tau

    @property
    def mean_tau(self) -> float:
        return _ratio(self.tau_sum, self.defined)


@dataclass
class AuditTally:
    """One labeller's first-k picks against the physics outcomes (counts; see module)."""

    rankings: int = 0
    slots: int = 0
    known: int = 0
    failed: int = 0
    disturbing: int = 0
    bad: int = 0

    def add(self, ranking: Sequence[int], record: PhysicsRecord) -> None:
        self.rankings += 1
        self.slots += record.audit_k
        for oid in _distinct(ranking)[: record.audit_k]:
            outcome = record.outcomes.get(oid)
            if outcome is None:
                continue
            self.known += 1
            self.failed += int(not outcome.success)
            self.disturbing += int(outcome.disturbing)
            self.bad += int(outcome.bad)

    @property
    def mean_bad(self) -> float:
        """Bad picks among the first k, per audited ranking."""
        return _ratio(self.bad, self.rankings)

    @property
    def bad_fraction(self) -> float:
        return _ratio(self.bad, self.known)

    @property
    def failed_fraction(self) -> float:
        return _ratio(self.failed, self.known)

    @property
    def disturbing_fraction(self) -> float:
        return _ratio(self.disturbing, self.known)

    @property
    def coverage(self) -> float:
        """Known picks / (k * rankings)."""
        return _ratio(self.known, self.slots)


def _distinct(ranking: Sequence[int]) -> list[int]:
    return list(dict.fromkeys(int(x) for x in ranking))


_AUDIT_COUNTS = ("rankings", "slots", "known", "failed", "disturbing", "bad")
_AUDIT_METRICS = ("mean_bad", "bad_fraction", "failed_fraction", "disturbing_fraction", "coverage")
_SAMPLE_COUNTS = ("sim_samples", "physics_samples", "unparsed", "audited_samples")


@dataclass
class LabelAudit:
    """Agreement by labeller and the physics audit, accumulated over exported samples.

    agreement / audit: labeller name -> tally. consensus: the audit of the consensus
    order. sim_samples: sim samples seen; physics_samples: those with a physics row;
    unparsed: of those, the ones whose physics JSON did not parse; audited_samples:
    the rest.
    """

    agreement: dict[str, AgreementTally] = field(default_factory=dict)
    audit: dict[str, AuditTally] = field(default_factory=dict)
    consensus: AuditTally = field(default_factory=AuditTally)
    sim_samples: int = 0
    physics_samples: int = 0
    unparsed: int = 0
    audited_samples: int = 0

    def add_sample(self, source: str, labels: Sequence[Label], order: Sequence[int]) -> None:
        """Count one exported sample: its source, its labels and its consensus order."""
        for lab in labels:
            if lab.valid:
                self.agreement.setdefault(lab.labeler, AgreementTally()).add(lab.ranking, order)
        if source != "sim":
            return
        self.sim_samples += 1
        physics = [lab for lab in labels if is_physics_label(lab)]
        if not physics:
            return
        self.physics_samples += 1
        record = next((r for r in map(parse_physics, (p.raw_text for p in physics)) if r), None)
        if record is None:
            self.unparsed += 1
            return
        self.audited_samples += 1
        for lab in labels:
            if lab.valid and not is_physics_label(lab):
                self.audit.setdefault(lab.labeler, AuditTally()).add(lab.ranking, record)
        self.consensus.add(order, record)

    @property
    def has_physics(self) -> bool:
        return self.physics_samples > 0

    def audit_rows(self) -> list[tuple[str, AuditTally]]:
        """(name, tally) per audited labeller by name, then the consensus."""
        return sorted(self.audit.items()) + [(CONSENSUS, self.consensus)]

    # ----------------------------------------------------------------- JSON

    def to_json(self) -> dict:
        """Plain JSON data (undefined means as null): counts and the derived metrics."""
        agreement = {
            name: {
                "rankings": t.rankings,
                "defined": t.defined,
                "tau_sum": t.tau_sum,
                "mean_tau": _finite_or_none(t.mean_tau),
            }
            for name, t in sorted(self.agreement.items())
        }
        physics = None
        if self.has_physics:
            physics = {k: getattr(self, k) for k in _SAMPLE_COUNTS}
            physics["labellers"] = {name: _audit_json(t) for name, t in sorted(self.audit.items())}
            physics[CONSENSUS] = _audit_json(self.consensus)
        return {"format": AUDIT_FILE_FORMAT, "agreement": agreement, "physics_audit": physics}

    @classmethod
    def from_json(cls, data: dict) -> LabelAudit:
        """Back from ``to_json`` (the counts; the metrics are derived again)."""
        if not isinstance(data, dict) or data.get("format") != AUDIT_FILE_FORMAT:
            raise ValueError(f"not a {AUDIT_FILE_FORMAT} file")
        out = cls()
        for name, t in data["agreement"].items():
            out.agreement[name] = AgreementTally(
                rankings=int(t["rankings"]), defined=int(t["defined"]), tau_sum=float(t["tau_sum"])
            )
        physics = data.get("physics_audit")
        if physics:
            for k in _SAMPLE_COUNTS:
                setattr(out, k, int(physics[k]))
            for name, t in physics["labellers"].items():
                out.audit[name] = _audit_from_json(t)
            out.consensus = _audit_from_json(physics[CONSENSUS])
        return out


def _finite_or_none(x: float) -> float | None:
    return None if math.isnan(x) else x


def _audit_json(tally: AuditTally) -> dict:
    data: dict = {k: getattr(tally, k) for k in _AUDIT_COUNTS}
    data.update({k: _finite_or_none(getattr(tally, k)) for k in _AUDIT_METRICS})
    return data


def _audit_from_json(data: dict) -> AuditTally:
    return AuditTally(**{k: int(data[k]) for k in _AUDIT_COUNTS})


def audit_json_text(audit: LabelAudit) -> str:
    """The ``AUDIT_FILE`` text: sorted keys, so the same audit gives the same bytes."""
    return json.dumps(audit.to_json(), indent=1, sort_keys=True) + "\n"


def read_label_audit(folder: Path | str) -> LabelAudit | None:
    """The audit beside a benchmark's card, or None when the folder has none.

    Raises ValueError (naming the file) when it exists but does not read.
    """
    path = Path(folder) / AUDIT_FILE
    if not path.is_file():
        return None
    try:
        return LabelAudit.from_json(json.loads(path.read_text()))
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: unreadable label audit ({e})") from None


# --------------------------------------------------------------------------- text


def _fmt(x: float, pattern: str = "{:.3f}") -> str:
    return "n/a" if math.isnan(x) else pattern.format(x)


def agreement_table(audit: LabelAudit) -> list[str]:
    """Markdown rows: labeller, valid rankings, defined taus, mean tau to the consensus."""
    lines = ["| labeller | valid rankings | with a defined tau | mean tau |", "|---|---|---|---|"]
    for name, t in sorted(audit.agreement.items()):
        lines.append(f"| {name} | {t.rankings} | {t.defined} | {_fmt(t.mean_tau)} |")
    return lines


def audit_summary(audit: LabelAudit) -> str:
    return (
        f"{audit.sim_samples} sim samples, {audit.physics_samples} with a physics row, "
        f"{audit.unparsed} unparsed, {audit.audited_samples} audited"
    )


def audit_table(audit: LabelAudit) -> list[str]:
    """Markdown rows of the physics audit, one per labeller and the consensus."""
    lines = [
        "| labeller | rankings | mean bad in first k | bad | failed | disturbing | coverage |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, t in audit.audit_rows():
        lines.append(
            f"| {name} | {t.rankings} | {_fmt(t.mean_bad, '{:.2f}')} | "
            f"{_fmt(t.bad_fraction, '{:.1%}')} | {_fmt(t.failed_fraction, '{:.1%}')} | "
            f"{_fmt(t.disturbing_fraction, '{:.1%}')} | {_fmt(t.coverage, '{:.1%}')} |"
        )
    return lines


def format_label_audit(audit: LabelAudit) -> str:
    """Plain-text tables for ``labelkit info`` (indented like its manifest summary)."""
    lines = ["  agreement by labeller (mean Kendall tau of its valid rankings to the consensus)"]
    lines.append(f"    {'labeller':<20} {'rankings':>9} {'defined':>8} {'mean tau':>9}")
    for name, t in sorted(audit.agreement.items()):
        lines.append(f"    {name:<20} {t.rankings:>9} {t.defined:>8} {_fmt(t.mean_tau):>9}")
    if not audit.agreement:
        lines.append("    (no valid labels)")
    if not audit.has_physics:
        return "\n".join(lines)
    lines += [
        "  physics audit (first k picks of each ranking vs depth-0 sim outcomes; "
        "bad = failed or disturbing)",
        f"    {audit_summary(audit)}",
        f"    {'labeller':<20} {'rankings':>9} {'bad/rank':>9} {'bad':>7} {'failed':>7} "
        f"{'disturb':>7} {'coverage':>9}",
    ]
    for name, t in audit.audit_rows():
        lines.append(
            f"    {name:<20} {t.rankings:>9} {_fmt(t.mean_bad, '{:.2f}'):>9} "
            f"{_fmt(t.bad_fraction, '{:.1%}'):>7} {_fmt(t.failed_fraction, '{:.1%}'):>7} "
            f"{_fmt(t.disturbing_fraction, '{:.1%}'):>7} {_fmt(t.coverage, '{:.1%}'):>9}"
        )
    return "\n".join(lines)
