"""Reach acceptance of a built benchmark, read from its records.

    .venv/bin/python benchmarks/reach_check.py out/reach300/benchmark

Per difficulty: scenes, samples, objects whose centre lies outside the workspace W at
step 0 (each scene's first state), samples whose consensus first pick is unreachable (the
record's ``reachable`` attribute) or has no ``reachable`` at all, and samples with a
background pixel whose depth differs from the table top's (the camera height) by more
than 1 cm: the floor, or anything else past the table, in view. Exit 1 when any count
that should be 0 is not.
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from priors.workspace import CAMERA_HEIGHT, in_workspace  # noqa: E402
from schemas.io import iter_samples  # noqa: E402
from schemas.records import DIFFICULTIES, ObjectArrays  # noqa: E402

FLOOR_TOLERANCE_M = 0.01


def check(bench: Path) -> dict[str, dict[str, int]]:
    """difficulty -> counts (see the module docstring)."""
    rows: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    scenes: dict[str, set[str]] = defaultdict(set)
    for s in iter_samples(bench):
        r = rows[s.difficulty]
        r["samples"] += 1
        scenes[s.difficulty].add(s.scene_id)
        if s.step == 0:
            centres = ObjectArrays.from_records(s.objects).centers
            r["outside_w_step0"] += int((~in_workspace(centres)).sum())
        reach = {o.id: o.attributes.reachable for o in s.objects}
        if s.order:
            first = reach.get(int(s.order[0]))
            r["first_unknown"] += int(first is None)
            r["first_unreachable"] += int(first is False)
        else:
            r["no_order"] += 1
        background = s.depth[(s.instances == 0) & (s.depth > 0)]
        r["floor_samples"] += int(np.any(np.abs(background - CAMERA_HEIGHT) > FLOOR_TOLERANCE_M))
        r["objects"] += len(s.objects)
        r["unreachable_objects"] += sum(1 for v in reach.values() if v is False)
    for d, r in rows.items():
        r["scenes"] = len(scenes[d])
    return {d: dict(rows[d]) for d in DIFFICULTIES if d in rows}


SHOULD_BE_ZERO = ("outside_w_step0", "first_unreachable", "first_unknown", "no_order",
                  "floor_samples")  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("benchmark", type=Path, help="a benchmark folder (the aggregate stage's)")
    args = ap.parse_args()
    rows = check(args.benchmark)
    print(
        "| difficulty | scenes | samples | objects outside W at step 0 | consensus first "
        "pick unreachable (unknown) | samples with a floor pixel | unreachable objects |"
    )
    print("|---|---|---|---|---|---|---|")
    for d, r in rows.items():
        share = r["unreachable_objects"] / max(r["objects"], 1)
        print(
            f"| {d} | {r['scenes']} | {r['samples']} | {r['outside_w_step0']} | "
            f"{r['first_unreachable']} ({r['first_unknown']}) | {r['floor_samples']} | "
            f"{r['unreachable_objects']} of {r['objects']} ({share:.1%}) |"
        )
    bad = [f"{d} {k} = {r[k]}" for d, r in rows.items() for k in SHOULD_BE_ZERO if r.get(k)]
    print("all checks pass" if not bad else "FAILED: " + ", ".join(bad))
    return 0 if not bad else 1


if __name__ == "__main__":
    raise SystemExit(main())
