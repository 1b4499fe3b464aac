"""Real-data path: seconds per 1408 x 1024 frame (inpainting, box fitting) and fitting accuracy.

Run: .venv/bin/python benchmarks/bench_real.py [--repeats 3] [--scenes 4]

Frames are rendered box scenes degraded like a real sensor and SAM
(``tests.fixtures.sensor_scenes``). Baselines measured in the same run: ``nearest`` for
the inpainting methods, the table plane alone (a frame with no objects) for box
fitting, and the clean (not degraded) sensor for accuracy. Medians over repeats.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repo root: tests.fixtures

from generators.real.boxfit import fit_boxes  # noqa: E402
from generators.real.frames import RealConfig  # noqa: E402
from generators.real.inpaint import inpaint_depth  # noqa: E402
from generators.real.metrics import box_errors  # noqa: E402
from priors.workspace import IMAGE_HEIGHT, IMAGE_WIDTH  # noqa: E402
from tests.fixtures.sensor_scenes import (  # noqa: E402
    MaskModel,
    SensorModel,
    degrade,
    render_box_scene,
    upright_truth,
)

MIN_VISIBILITY = 0.8
TARGETS = (
    ("centre error (mm)", "<= 5"),
    ("yaw error (deg)", "<= 3"),
    ("extent error (mm)", "<= 5"),
    ("3D IoU", ">= 0.7"),
)


def _median_seconds(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


DENSE_SCALE = 0.6
"""Box size scale of the 60-object frames (60 full-size boxes do not fit in one layer)."""


def _scene(num_objects: int, seed: int):
    rng = np.random.default_rng(seed)
    scale = DENSE_SCALE if num_objects > 24 else 1.0
    clean = render_box_scene(num_objects, IMAGE_WIDTH, IMAGE_HEIGHT, rng, seed, size_scale=scale)
    return clean, degrade(clean, rng, SensorModel(), MaskModel())


def bench_inpaint(repeats: int) -> list[tuple[str, float]]:
    _, scene = _scene(60, 0)
    s = scene.sample
    rows = []
    for method in ("nearest", "opencv", "colorization"):
        rows.append(
            (method, _median_seconds(lambda m=method: inpaint_depth(s.depth, s.rgb, m), repeats))
        )
    return rows


def bench_fit(repeats: int) -> list[tuple[str, int, float]]:
    cfg = RealConfig(inpaint_method="none")
    rows = []
    for count in (24, 60):
        _, scene = _scene(count, count)
        s = scene.sample
        empty = replace(s, objects=[])
        rows.append(
            (
                "table plane only (baseline)",
                0,
                _median_seconds(lambda e=empty: fit_boxes(e, cfg), repeats),
            )
        )
        rows.append(
            (
                f"{len(s.objects)} objects",
                len(s.objects),
                _median_seconds(lambda x=s: fit_boxes(x, cfg), repeats),
            )
        )
    return rows


def bench_accuracy(num_scenes: int) -> tuple[np.ndarray, np.ndarray, int]:
    cfg = RealConfig()
    degraded_rows, clean_rows = [], []
    for i in range(num_scenes):
        clean, degraded = _scene(24, 100 + i)
        for scene, rows in ((degraded, degraded_rows), (clean, clean_rows)):
            objects, _ = fit_boxes(scene.sample, cfg)
            for fit, gt in zip(objects, scene.truth, strict=True):
                if gt.visibility < MIN_VISIBILITY or fit.fit_quality.reason:
                    continue
                e = box_errors(upright_truth(fit), upright_truth(gt))
                rows.append([e.center_m * 1e3, e.yaw_deg, e.extent_m * 1e3, e.iou])
    return np.array(degraded_rows), np.array(clean_rows), len(degraded_rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--scenes", type=int, default=4)
    args = parser.parse_args()

    inpaint = bench_inpaint(args.repeats)
    base = inpaint[0][1]
    print(f"### Depth inpainting, {IMAGE_WIDTH} x {IMAGE_HEIGHT}, degraded 60-box frame\n")
    print("| method | s / frame (median) | x nearest |\n|---|---|---|")
    for method, sec in inpaint:
        print(f"| {method} | {sec:.3f} | {sec / base:.1f} |")

    print(
        f"\n### Box fitting (no inpainting), {IMAGE_WIDTH} x {IMAGE_HEIGHT}; 60-box frame at {DENSE_SCALE} x size\n"
    )
    print("| frame | s / frame (median) | s / object over baseline |\n|---|---|---|")
    fit = bench_fit(args.repeats)
    for (name0, _, base_s), (name, n, sec) in zip(fit[::2], fit[1::2], strict=True):
        print(f"| {name0} | {base_s:.3f} | |")
        print(f"| {name} | {sec:.3f} | {(sec - base_s) / max(n, 1):.4f} |")

    degraded, clean, count = bench_accuracy(args.scenes)
    print(f"\n### Fitting accuracy, {count} boxes with visibility >= {MIN_VISIBILITY} "
          f"({args.scenes} scenes x 24, colorization inpainting)\n")  # fmt: skip
    print(
        "| measure (median) | degraded sensor + SAM-like masks | clean sensor (baseline) | target |"
    )
    print("|---|---|---|---|")
    for col, (name, target) in enumerate(TARGETS):
        print(
            f"| {name} | {np.median(degraded[:, col]):.2f} | {np.median(clean[:, col]):.2f} | {target} |"
        )


if __name__ == "__main__":
    main()
