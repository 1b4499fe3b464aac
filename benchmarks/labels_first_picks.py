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
        ranking = next((lab.ranking for lab in s.labels if lab.labeler == labeler and lab.valid),
                       None)  # fmt: skip
        if not ranking:
            continue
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
    return {d: dict(rows[d]) for d in DIFFICULTIES if d in rows}, moved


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
    if moved:
        print(
            "\nSPH's first pick where they differ, by category: "
            + ", ".join(f"{c} {n}" for c, n in moved.most_common())
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
