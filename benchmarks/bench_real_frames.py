"""Real M2T2 frames: every fitted box graded against its own mask's depth points.

Run: .venv/bin/python benchmarks/bench_real_frames.py [--root DIR] [--seeds 10]

Frames are imported as a user would (``layout = "m2t2"``, the default fit options:
colorization inpainting) and fitted with ``generators.real.boxfit.annotate_sample``;
each box is graded by ``generators.real.fitcheck.check_fit`` (good / doubtful / bad).
With ``--seeds N`` the fit is repeated for RANSAC seeds 0 .. N-1 and the largest change
of any box's centre, extent or top over the seeds is printed.
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import numpy as np

from generators.real.boxfit import annotate_sample
from generators.real.fitcheck import box_corners, check_fit
from generators.real.frames import RealConfig, import_frames

ROOT = Path(__file__).resolve().parents[2] / "shared" / "assets" / "real" / "m2t2-published"


def grade_frames(root: Path, seed: int = 0):
    """[(frame sample, fitted objects, info, {id: FitCheck})] for every frame under ``root``."""
    cfg = RealConfig(layout="m2t2", seed=seed)
    out = []
    for sample in import_frames(root, cfg):
        fitted, info = annotate_sample(sample, cfg)
        checks = {
            o.id: check_fit(
                sample, o, info.table_normal_cam, info.table_offset_m, info.cam_to_world
            )
            for o in fitted.objects
        }
        out.append((sample, fitted.objects, info, checks))
    return out


def seed_spread(root: Path, seeds: int) -> float:
    """Largest change (m) of any box corner over RANSAC seeds 0 .. seeds-1."""
    corners: dict[tuple[str, int], list[np.ndarray]] = {}
    for seed in range(seeds):
        for sample, objects, _, _ in grade_frames(root, seed):
            for o in objects:
                if np.all(np.isfinite(o.center_world)):
                    key = (sample.sample_id, o.id)
                    corners.setdefault(key, []).append(np.sort(box_corners(o), axis=0))
    spread = 0.0
    for stack in corners.values():
        arr = np.stack(stack)  # (S, 8, 3) sorted corner coordinates
        spread = max(spread, float(np.max(arr.max(axis=0) - arr.min(axis=0))))
    return spread


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=ROOT)
    parser.add_argument("--seeds", type=int, default=0)
    args = parser.parse_args()
    grades: Counter = Counter()
    print("| frame | id | category | grade | inside | top error (cm) | height (cm) | flags |")
    print("|---|---|---|---|---|---|---|---|")
    for sample, objects, _, checks in grade_frames(args.root):
        for o in objects:
            c = checks[o.id]
            grades[c.grade] += 1
            flags = ", ".join(getattr(o, "fit_flags", ()) or ())
            print(
                f"| {sample.sample_id.rsplit('-', 1)[-1]} | {o.id} | {o.category} | {c.grade} "
                f"| {c.inside:.2f} | {c.top_error_m * 100:+.1f} | {o.extent[2] * 100:.1f} | {flags} |"
            )
    print(f"\ngood {grades['good']}, doubtful {grades['doubtful']}, bad {grades['bad']}")
    if args.seeds:
        print(
            f"largest corner change over {args.seeds} seeds: {seed_spread(args.root, args.seeds) * 1e3:.1f} mm"
        )


if __name__ == "__main__":
    main()
