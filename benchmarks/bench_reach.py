"""Reach of the generated scenes, and what filling the workspace costs.

    .venv/bin/python benchmarks/bench_reach.py [--scenes 2] [--states 15] [--width 352 --height 256]

For each difficulty, the same scenes (seeds of ``BASE_SEED``) are generated twice in one
run: with ``workspace_fill_rounds = 0`` (the plain drop, the generator's earlier
behaviour) and with the default fill. Rollouts use SPH, as ``configs/ordermind-sim.toml``
does. Reported per difficulty and mode: objects with their centre outside the workspace W
at step 0 (min-max over scenes), samples whose SPH first pick is unreachable (and, in brackets, how many would be
without SPH's reach key, the earlier order), samples
with a background pixel deeper than the table top by more than 1 cm (floor in view), and
process CPU seconds per sample (median over scenes). The machine is shared: compare the
two modes' ratio, not the absolute seconds.
"""

from __future__ import annotations

import os

os.environ.setdefault("LP_NUM_THREADS", "1")  # before pybullet / Mesa load

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from generators.sim.config import SimConfig  # noqa: E402
from generators.sim.generate import GenerationStats, generate_scene_samples, scene_seed  # noqa: E402
from generators.sim.object_sets import load_object_set  # noqa: E402
from labelkit.picking.rollout import picker_for  # noqa: E402
from priors import PriorsConfig, compute_priors, sph_order_from_priors  # noqa: E402
from priors.sph import sph_sort_keys  # noqa: E402
from priors.workspace import CAMERA_HEIGHT, ee_start_pose, in_workspace  # noqa: E402
from schemas.records import DIFFICULTIES, ObjectArrays  # noqa: E402

BASE_SEED = 20250917
FLOOR_TOLERANCE_M = 0.01


def scene_report(cfg: SimConfig, difficulty: str, index: int, specs) -> dict:
    """One scene's states: outside-W count at step 0, unreachable SPH first picks, floor
    samples, CPU seconds per sample."""
    seed = scene_seed(BASE_SEED, difficulty, index)
    ee = ee_start_pose(cfg.width, cfg.height, cfg.fov_y_deg)
    cpu = time.process_time()
    picker = picker_for(cfg)
    stats = GenerationStats()
    samples = list(generate_scene_samples(cfg, difficulty, index, seed, stats, specs, picker))
    cpu = time.process_time() - cpu
    out = {"outside0": 0, "first_unreachable": 0, "old_first_unreachable": 0, "floor": 0}
    out["samples"] = len(samples)
    for s in samples:
        objects = ObjectArrays.from_records(s.objects)
        if s.step == 0:
            out["outside0"] = int((~in_workspace(objects.centers)).sum())
        priors = compute_priors(objects, ee, PriorsConfig())
        first = int(sph_order_from_priors(priors)[0])
        out["first_unreachable"] += int(not priors.reachable[list(priors.ids).index(first)])
        old = np.lexsort(tuple(reversed(sph_sort_keys(priors)[1:])))[0]  # without the reach key
        out["old_first_unreachable"] += int(not priors.reachable[old])
        background = s.depth[s.instances == 0]
        out["floor"] += int(np.any(np.abs(background - CAMERA_HEIGHT) > FLOOR_TOLERANCE_M))
    out["cpu_per_sample"] = cpu / max(len(samples), 1)
    out["picks"] = len(stats.picks)
    out["failed_picks"] = sum(1 for p in stats.picks if not p.success)
    out["disturbance_cm"] = sum(p.disturbance_cm for p in stats.picks)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=2, help="scenes per difficulty")
    ap.add_argument("--states", type=int, default=15)
    ap.add_argument("--width", type=int, default=352)
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--pick", action="store_true", help="also measure rollout_mode = pick")
    args = ap.parse_args()
    specs = load_object_set("primitives")
    base = dict(
        width=args.width,
        height=args.height,
        states_per_scene=args.states,
        rollout_policy="sph",
        renderer="auto",
    )
    modes = {"plain drop": SimConfig(workspace_fill_rounds=0, **base), "filled": SimConfig(**base)}
    if args.pick:
        modes["filled, pick rollouts"] = SimConfig(rollout_mode="pick", **base)
    print(f"{args.scenes} scenes x {args.states} states per difficulty, {args.width}x{args.height}")
    print("| difficulty | mode | outside W at step 0 | SPH first pick unreachable "
          "(without the reach key) | samples with floor | CPU s / sample |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for difficulty in DIFFICULTIES:
        cost = {}
        for mode, cfg in modes.items():
            rows = [scene_report(cfg, difficulty, i, specs) for i in range(args.scenes)]
            n = sum(r["samples"] for r in rows)
            outside = [r["outside0"] for r in rows]
            cost[mode] = statistics.median(r["cpu_per_sample"] for r in rows)
            print(
                f"| {difficulty} | {mode} | {min(outside)}-{max(outside)} | "
                f"{sum(r['first_unreachable'] for r in rows)} / {n} "
                f"({sum(r['old_first_unreachable'] for r in rows)}) | "
                f"{sum(r['floor'] for r in rows)} / {n} | {cost[mode]:.3f} |"
            )
        print(
            f"| {difficulty} | ratio filled / plain | | | | {cost['filled'] / cost['plain drop']:.2f}x |"
        )
        if args.pick:
            ratio = cost["filled, pick rollouts"] / cost["filled"]
            print(f"| {difficulty} | ratio pick / teleport | | | | {ratio:.2f}x |")
            picks = [r for r in rows]  # the last mode's rows: the pick rollouts
            n_picks = sum(r["picks"] for r in picks)
            failed = sum(r["failed_picks"] for r in picks)
            od = sum(r["disturbance_cm"] for r in picks) / max(n_picks, 1)
            print(f"| {difficulty} | pick steps | {n_picks} picks, {failed} failed, "
                  f"{od:.1f} cm disturbance per pick | | | |")  # fmt: skip


if __name__ == "__main__":
    main()
