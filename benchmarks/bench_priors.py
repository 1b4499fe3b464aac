"""Time ``compute_priors`` (all priors + attributes) and ``sph_order`` per scene.

    .venv/bin/python benchmarks/bench_priors.py [--scenes 20] [--repeats 25]

Scenes: realistic clutter of the five YCB box sizes in the 0.6 m drop area: each box
rests on a random face with a random yaw; about a quarter are stacked on an earlier box
and about a sixth tilted by 10-40 degrees. Baseline, measured in the same run: the
priors oracle of the tests (``tests/fixtures/priors_oracle.py``), which loops over pairs
in Python (exact footprint distance from the 12 x 12 projected box edges, prism test by
sampling a 7^3 grid of the other box).
Prints a Markdown table of medians.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from priors import PriorsConfig, compute_priors, sph_order  # noqa: E402
from priors.geometry import quat_to_matrix  # noqa: E402
from priors.workspace import DROP_HALF_EXTENT, IMAGE_HEIGHT, IMAGE_WIDTH, ee_start_pose  # noqa: E402
from schemas.records import ObjectArrays  # noqa: E402
from tests.fixtures.priors_oracle import YCB_EXTENTS, reference_priors  # noqa: E402

STACK_PROBABILITY = 0.25
TILT_PROBABILITY = 0.15
SIZES = (24, 36, 60)


def yaw_tilt_quat(yaw: float, tilt: float, tilt_axis_angle: float) -> np.ndarray:
    """xyzw: a tilt about a horizontal axis (at ``tilt_axis_angle``) after a yaw."""
    qz = np.array([0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)])
    axis = np.array([np.cos(tilt_axis_angle), np.sin(tilt_axis_angle), 0.0])
    qt = np.r_[axis * np.sin(tilt / 2), np.cos(tilt / 2)]
    x1, y1, z1, w1 = qt
    x2, y2, z2, w2 = qz
    return np.array(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ]
    )


def clutter_scene(rng: np.random.Generator, n: int) -> ObjectArrays:
    """n YCB-sized boxes in the drop area, some stacked, some tilted (not simulated)."""
    extents = np.take_along_axis(
        YCB_EXTENTS[rng.integers(0, 5, n)], rng.permuted(np.tile(np.arange(3), (n, 1)), axis=1), 1
    )
    centers = np.zeros((n, 3))
    quats = np.zeros((n, 4))
    tops = np.zeros(n)
    for i in range(n):
        tilt = (
            rng.uniform(np.radians(10), np.radians(40)) if rng.random() < TILT_PROBABILITY else 0.0
        )
        quats[i] = yaw_tilt_quat(rng.uniform(0, 2 * np.pi), tilt, rng.uniform(0, 2 * np.pi))
        rot = quat_to_matrix(quats[i][None])[0]
        half_height = 0.5 * np.abs(rot[2] * extents[i]).sum()
        if i > 0 and rng.random() < STACK_PROBABILITY:
            below = int(rng.integers(0, i))
            xy = centers[below, :2] + rng.normal(0.0, 0.03, 2)
            base = tops[below]
        else:
            xy = rng.uniform(-DROP_HALF_EXTENT, DROP_HALF_EXTENT, 2)
            base = 0.0
        centers[i] = (xy[0], xy[1], base + half_height)
        tops[i] = base + 2 * half_height
    return ObjectArrays(
        ids=np.arange(1, n + 1, dtype=np.int32), centers=centers, quats=quats, extents=extents
    )


# ------------------------------------------------------------------------ timing


def median_ms(fn, scenes, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        for s in scenes:
            t0 = time.perf_counter()
            fn(s)
            times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=25)
    parser.add_argument("--reference-scenes", type=int, default=3)
    args = parser.parse_args()
    cfg = PriorsConfig()
    ee_pose = ee_start_pose(IMAGE_WIDTH, IMAGE_HEIGHT)
    rng = np.random.default_rng(20240601)
    print(
        "| objects | compute_priors ms | sph_order ms | loop reference ms | speed-up | agreement |"
    )
    print("|---|---|---|---|---|---|")
    for n in SIZES:
        scenes = [clutter_scene(rng, n) for _ in range(args.scenes)]
        fast = median_ms(lambda s: compute_priors(s, ee_pose, cfg), scenes, args.repeats)
        sph = median_ms(lambda s: sph_order(s, ee_pose, cfg), scenes, args.repeats)
        ref_scenes = scenes[: args.reference_scenes]
        slow = median_ms(lambda s: reference_priors(s, cfg.isolation_threshold), ref_scenes, 1)
        agree = np.mean([_agreement(s, ee_pose, cfg) for s in ref_scenes])
        print(f"| {n} | {fast:.2f} | {sph:.2f} | {slow:.0f} | {slow / fast:.0f}x | {agree:.3f} |")


def _agreement(objects: ObjectArrays, ee_pose: np.ndarray, cfg: PriorsConfig) -> float:
    """Fraction of objects whose two flags match the reference (the sampled prism test
    can miss overlaps thinner than its grid, so 1.0 is expected but not guaranteed)."""
    r = compute_priors(objects, ee_pose, cfg)
    isolated, highest = reference_priors(objects, cfg.isolation_threshold)
    return float(np.mean((isolated == r.is_isolated) & (highest == r.is_local_highest)))


if __name__ == "__main__":
    main()
