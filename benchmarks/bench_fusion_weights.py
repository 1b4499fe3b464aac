"""Cost of per-labeller fusion weights and of the label audit, per 60-object scene.

Run: ``OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_fusion_weights.py``
(one BLAS thread: on a shared 2-core machine a multi-threaded BLAS makes these
millisecond fits vary 10-100x). K = 5 rankings plus one more, drawn from a known
Plackett-Luce model; the sixth ranking gets weight 5 (``weighted``), is listed 5 times
(``repeated``, the same fit), or weighs 1 (``unweighted``, the same-run baseline).
Prints medians over scenes of the best of ``--repeats``, and the time the label audit
(``LabelAudit.add_sample``) takes per sample with 6 labels and a physics row.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from labelkit.audit import PHYSICS_MODEL, LabelAudit
from labelkit.fusion import FusionConfig, fit_strengths
from schemas.records import Label

NUM_OBJECTS = 60
NUM_RANKINGS = 5
WEIGHT = 5.0


def make_scenes(count: int, rng: np.random.Generator) -> list[list[list[int]]]:
    """``count`` scenes of K + 1 rankings of indices drawn from PL(theta ~ N(0, 1))."""
    scenes = []
    for _ in range(count):
        theta = rng.normal(0.0, 1.0, NUM_OBJECTS)
        scenes.append(
            [
                [int(x) for x in np.argsort(-(theta + rng.gumbel(size=NUM_OBJECTS)))]
                for _ in range(NUM_RANKINGS + 1)
            ]
        )
    return scenes


def median_ms(fit, scenes: list[list[list[int]]], repeats: int) -> float:
    per_scene = []
    for rankings in scenes:
        best = float("inf")
        for _ in range(repeats):
            start = time.perf_counter()
            fit(rankings)
            best = min(best, time.perf_counter() - start)
        per_scene.append(best)
    return 1e3 * float(np.median(per_scene))


def audit_ms(rankings: list[list[int]], calls: int) -> float:
    outcomes = [
        {"id": i, "depth": 0, "success": bool(i % 4), "disturbing": i % 7 == 0}
        for i in range(NUM_OBJECTS)
    ]
    raw = json.dumps({"format": "labelkit-physics-1", "audit_k": 3, "outcomes": outcomes})
    labels = [Label(f"vlm{k}", "m", "p", r, True) for k, r in enumerate(rankings[:-1])]
    labels.append(Label("physics", PHYSICS_MODEL, "", rankings[-1], True, raw_text=raw))
    audit = LabelAudit()
    start = time.perf_counter()
    for _ in range(calls):
        audit.add_sample("sim", labels, rankings[0])
    return 1e3 * (time.perf_counter() - start) / calls


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    scenes = make_scenes(args.scenes, np.random.default_rng(args.seed))
    weights = [1.0] * NUM_RANKINGS + [WEIGHT]
    copies = int(WEIGHT) - 1
    print(f"{NUM_OBJECTS} objects, K = {NUM_RANKINGS} + 1 rankings, {args.scenes} scenes\n")
    print("| estimator | unweighted ms | weighted (w = 5) ms | ratio | repeated 5x ms |")
    print("|---|---|---|---|---|")
    for estimator in ("map", "ilsr"):
        cfg = FusionConfig(estimator=estimator)
        fits = {
            "base": lambda r, cfg=cfg: fit_strengths(r, NUM_OBJECTS, cfg),
            "weighted": lambda r, cfg=cfg: fit_strengths(r, NUM_OBJECTS, cfg, weights),
            "repeated": lambda r, cfg=cfg: fit_strengths(r + [r[-1]] * copies, NUM_OBJECTS, cfg),
        }
        ms = {name: median_ms(fit, scenes, args.repeats) for name, fit in fits.items()}
        print(
            f"| {estimator} | {ms['base']:.2f} | {ms['weighted']:.2f} | "
            f"{ms['weighted'] / ms['base']:.2f} | {ms['repeated']:.2f} |"
        )
    print(f"\nlabel audit: {audit_ms(scenes[0], 200):.2f} ms per sample (6 labels + physics row)")


if __name__ == "__main__":
    main()
