"""Where the physics labeller's first pick leaves SPH's, read from a benchmark's records.

    .venv/bin/python benchmarks/labels_first_picks.py out/study-labels/bench/fused-*/ [--labeler physics]

Per difficulty: samples with a valid ranking by the labeller, those whose first pick
differs from SPH's (the spatial-priors order of the sample's own boxes, default
``PriorsConfig``, as the annotate stage computes it), and among those the samples where
SPH's first pick is unreachable (``ScenePriorResult.reachable``) and where it is a
category that the labeller's first pick is not (what the labeller prefers instead).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter, defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from priors import PriorsConfig, compute_priors, sph_order_from_priors  # noqa: E402
from schemas.io import iter_samples  # noqa: E402
from schemas.records import DIFFICULTIES, ObjectArrays  # noqa: E402


def first_picks(bench: Path, labeler: str) -> tuple[dict, Counter]:
    """difficulty -> {samples, differ, sph_unreachable}, and (SPH's first category ->
    count) over the samples that differ."""
    rows: dict[str, Counter] = defaultdict(Counter)
    moved: Counter = Counter()
    cfg = PriorsConfig()
    for s in iter_samples(bench, images=False):
        label = next((lab for lab in s.labels if lab.labeler == labeler and lab.valid), None)
        if label is None or not label.ranking:
            continue
        ranking = label.ranking
        objects = ObjectArrays.from_records(s.objects)
        priors = compute_priors(objects, s.ee_pose, cfg)
        sph_first = int(sph_order_from_priors(priors)[0])
        r = rows[s.difficulty]
        r["samples"] += 1
        if int(ranking[0]) == sph_first:
            continue
        r["differ"] += 1
        index = list(int(i) for i in priors.ids).index(sph_first)
        r["sph_unreachable"] += int(not priors.reachable[index])
        moved[objects.categories[list(objects.ids).index(sph_first)]] += 1
        r[f"sph_{_outcome(label.raw_text, sph_first)}"] += 1
    return {d: dict(rows[d]) for d in DIFFICULTIES if d in rows}, moved


def _outcome(raw_text: str, object_id: int) -> str:
    """What the physics labeller's trial of ``object_id`` found (its ``raw_text`` JSON):
    ``disturbs`` (a success that moved another object past the threshold), the failure's
    outcome (and reason), ``fine``, or ``untried``."""
    try:
        outcomes = json.loads(raw_text).get("outcomes", [])
    except (json.JSONDecodeError, AttributeError):
        return "untried"
    trial = next((o for o in outcomes if o.get("id") == object_id and o.get("depth", 0) == 0),
                 None)  # fmt: skip
    if trial is None:
        return "untried"
    if not trial.get("success"):
        reason = trial.get("reason") or ""
        return trial.get("outcome", "failed") + (f":{reason}" if reason else "")
    return "disturbs" if trial.get("disturbing") else "fine"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("benchmark", type=Path)
    ap.add_argument("--labeler", default="physics")
    args = ap.parse_args()
    rows, moved = first_picks(args.benchmark, args.labeler)
    print(
        f"| difficulty | samples | {args.labeler} first pick ≠ SPH's | of which SPH's is "
        "unreachable |"
    )
    print("|---|---|---|---|")
    total = Counter()
    for d, r in rows.items():
        total.update(r)
        print(
            f"| {d} | {r.get('samples', 0)} | {r.get('differ', 0)} | "
            f"{r.get('sph_unreachable', 0)} |"
        )
    print(f"| all | {total['samples']} | {total['differ']} | {total['sph_unreachable']} |")
    why = Counter()
    for r in rows.values():
        why.update(
            {k[4:]: v for k, v in r.items() if k.startswith("sph_") and k != "sph_unreachable"}
        )
    if why:
        print(
            f"\nSPH's first pick where they differ, by what the {args.labeler} trial found: "
            + ", ".join(f"{k} {n}" for k, n in why.most_common())
        )
    if moved:
        print(
            "\nSPH's first pick where they differ, by category: "
            + ", ".join(f"{c} {n}" for c, n in moved.most_common())
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
