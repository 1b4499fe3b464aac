"""Fusion time per 60-object scene with K = 5 rankings: labelkit's estimators vs choix.

Run: ``.venv/bin/python benchmarks/bench_fusion.py [--scenes 20] [--repeats 5]``.
Rankings are drawn from a known Plackett-Luce model (log-strengths ~ N(0, 1)), the same
inputs for every method. Prints a Markdown table: median and p90 milliseconds per
scene, the ratio to ``choix.ilsr_rankings`` measured in the same run, the largest
|score difference| to the matching choix reference, and the Spearman correlation of
the fitted to the true strengths.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from dataclasses import dataclass

import choix
import numpy as np
from scipy.stats import spearmanr

from labelkit.fusion import FusionConfig, fit_strengths, fuse

NUM_OBJECTS = 60
NUM_RANKINGS = 5
ALPHA = FusionConfig().alpha
STRENGTH_SPREAD = 1.0
"""Standard deviation of the true log-strengths."""


@dataclass
class Scene:
    theta: np.ndarray  # (N,) true log-strengths
    rankings: list[list[int]]  # K rankings of indices 0..N-1


def make_scenes(count: int, rng: np.random.Generator) -> list[Scene]:
    scenes = []
    for _ in range(count):
        theta = rng.normal(0.0, STRENGTH_SPREAD, NUM_OBJECTS)
        rankings = [
            [int(x) for x in np.argsort(-(theta + rng.gumbel(size=NUM_OBJECTS)))]
            for _ in range(NUM_RANKINGS)
        ]
        scenes.append(Scene(theta, rankings))
    return scenes


Method = Callable[[list[list[int]]], np.ndarray]


def _centred(x: np.ndarray) -> np.ndarray:
    return np.asarray(x) - np.mean(x)


def methods() -> dict[str, tuple[Method, str]]:
    """name -> (strengths from rankings, name of the reference it should equal)."""
    n = NUM_OBJECTS
    map_cfg = FusionConfig(estimator="map", alpha=ALPHA)
    ilsr_cfg = FusionConfig(estimator="ilsr", alpha=ALPHA)
    ids = list(range(n))
    return {
        "choix.ilsr_rankings (default tol 1e-8)": (
            lambda r: choix.ilsr_rankings(n, r, alpha=ALPHA),
            "choix.ilsr_rankings (default tol 1e-8)",
        ),
        "choix.ilsr_rankings tol=1e-5": (
            lambda r: choix.ilsr_rankings(n, r, alpha=ALPHA, tol=1e-5),
            "choix.ilsr_rankings (default tol 1e-8)",
        ),
        "choix.lsr_rankings (one spectral step)": (
            lambda r: choix.lsr_rankings(n, r, alpha=ALPHA),
            "choix.ilsr_rankings (default tol 1e-8)",
        ),
        "choix.opt_rankings (Newton-CG)": (
            lambda r: choix.opt_rankings(n, r, alpha=ALPHA, tol=1e-8),
            "choix.opt_rankings (Newton-CG)",
        ),
        "labelkit ilsr (vectorised)": (
            lambda r: fit_strengths(r, n, ilsr_cfg)[0],
            "choix.ilsr_rankings (default tol 1e-8)",
        ),
        "labelkit map (Newton, default)": (
            lambda r: fit_strengths(r, n, map_cfg)[0],
            "choix.opt_rankings (Newton-CG)",
        ),
        "labelkit fuse() end to end (map)": (
            lambda r: fuse(r, ids, map_cfg).scores,
            "choix.opt_rankings (Newton-CG)",
        ),
    }


def time_method(method: Method, scenes: list[Scene], repeats: int) -> tuple[list[float], list]:
    """Per-scene best-of-``repeats`` seconds, and each scene's centred scores."""
    times, scores = [], []
    for scene in scenes:
        best = float("inf")
        for _ in range(repeats):
            start = time.perf_counter()
            out = method(scene.rankings)
            best = min(best, time.perf_counter() - start)
        times.append(best)
        scores.append(_centred(out))
    return times, scores


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    scenes = make_scenes(args.scenes, np.random.default_rng(args.seed))
    results = {}
    for name, (method, _) in methods().items():
        repeats = 1 if "opt_rankings" in name else args.repeats  # ~0.3 s a call
        results[name] = time_method(method, scenes, repeats)
    baseline = float(np.median(results["choix.ilsr_rankings (default tol 1e-8)"][0]))
    print(
        f"Fusion, {NUM_OBJECTS} objects, K = {NUM_RANKINGS} full rankings, alpha = {ALPHA}, "
        f"{args.scenes} scenes, best of {args.repeats} per scene; medians over scenes.\n"
    )
    print(
        "| method | median ms / scene | p90 ms | speed-up vs choix.ilsr_rankings "
        "| max abs d score vs reference (reference) | Spearman vs true |"
    )
    print("|---|---|---|---|---|---|")
    for name, (_, ref_name) in methods().items():
        times, scores = results[name]
        ref_scores = results[ref_name][1]
        delta = max(float(np.max(np.abs(a - b))) for a, b in zip(scores, ref_scores, strict=True))
        rho = np.median(
            [spearmanr(s, sc.theta).statistic for s, sc in zip(scores, scenes, strict=True)]
        )
        med = float(np.median(times))
        ref_label = "self" if ref_name == name else ref_name.split(" (")[0]
        print(
            f"| {name} | {med * 1e3:.2f} | {np.percentile(times, 90) * 1e3:.2f} | "
            f"{baseline / med:.1f}x | {delta:.1e} ({ref_label}) | {rho:.3f} |"
        )


if __name__ == "__main__":
    main()
