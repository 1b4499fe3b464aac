"""How well the box fitter recovers simulated boxes: centre, up-normal, rotation, extents.

Run: PYTHONPATH=. .venv/bin/python benchmarks/bench_fit_accuracy.py [--scenes 4]
     [--difficulties easy moderate hard] [--cache DIR]

Frames: ``--scenes`` held-out generator scenes per difficulty (``configs/eval-paper.toml``'s
scene and ``fill_rounds``, rendered at 352 x 256, base seed ``BASE_SEED``, which no test
or training config uses), seen from the closed loop's camera. Every object with at least
one visible pixel counts. Two conditions:

- **clean**: the rendered depth and instance masks, fitted with ``SimFitConfig`` (what
  ``fit:ORDER`` uses);
- **sensor**: the depth degraded by ``generators.real.sensor.degrade_depth`` and the
  masks by its ``degrade_masks`` (the sensor and SAM model of the real-frame checks,
  ``benchmarks/bench_real.py``), fitted with the real-data defaults (``FitConfig()``).

The detections are relabelled 1..K (``perception.relabel``: no simulator id reaches the
fitter) and each is paired with the true object its mask overlaps most, if that overlap
is at least ``MIN_PAIR_IOU`` of the union. Errors, per fitted pair:

- centre: |fitted centre - true centre| (mm);
- up-normal: angle between the two boxes' most upward axes (deg), the seal-relevant one;
- rotation: the smallest angle between the fitted and the true rotation over the 24
  relabellings of the box's axes (a box's axes are a set: the fitter names x / y / z by
  the top face, the generator by the mesh);
- extent: mean |fitted - true| edge over the three axes, paired by that relabelling (mm).

Rows: the true lean (angle of the true most upward axis from world z) and the true
visibility (visible pixels / projected silhouette). "bad" is up-normal error > 14°
(``BAD_UP_DEG``, the seal's tolerance); "flagged" the share of bad fits that carry the
``low_confidence`` fit flag. "unfitted" counts paired detections whose fit failed (NaN
box); they are not in the error columns. Fit time: CPU seconds per frame (``fit_boxes``).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repo root: tests.fixtures

from generators.bullet import BulletClient  # noqa: E402
from generators.real.boxfit import fit_boxes  # noqa: E402
from generators.real.fitconfig import FitConfig  # noqa: E402
from generators.real.frames import initial_objects  # noqa: E402
from generators.real.masks import InstanceMasks  # noqa: E402
from labelkit.closed_loop.config import EvalConfig  # noqa: E402
from labelkit.closed_loop.observation import observe, to_sample  # noqa: E402
from labelkit.closed_loop.perception import relabel  # noqa: E402
from labelkit.closed_loop.perception_config import SimFitConfig  # noqa: E402
from labelkit.closed_loop.scenes import GeneratedScenes  # noqa: E402
from labelkit.config import load_config  # noqa: E402
from labelkit.picking.targets import AXIS_MAPS  # noqa: E402
from priors.workspace import ee_start_pose  # noqa: E402
from tests.fixtures.sensor_scenes import MaskModel, SensorModel, degrade_depth, degrade_masks  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "eval-paper.toml"
WIDTH, HEIGHT = 352, 256
BASE_SEED = 960_000
"""Held out: no test, training or evaluation config uses it."""
MIN_PAIR_IOU = 0.5
BAD_UP_DEG = 14.0
LEAN_BINS = ((0, 5), (5, 13), (13, 20), (20, 35), (35, 60), (60, 90))
VIS_BINS = ((0.0, 0.3), (0.3, 0.6), (0.6, 0.8), (0.8, 1.01))
FLAG = "low_confidence"


RELABEL = AXIS_MAPS
"""(24, 3, 3) proper signed permutations: a box's relabellings of its own axes."""


def _up_axis(rot: np.ndarray) -> np.ndarray:
    """The box's most upward axis (3,), world frame, pointing up."""
    i = int(np.argmax(np.abs(rot[2])))
    return rot[:, i] * np.sign(rot[2, i])


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip(a @ b, -1.0, 1.0))))


def pair_errors(fit, truth) -> dict:
    """Errors of one fitted record against its true record (see the module docstring)."""
    r_fit = Rotation.from_quat(fit.quat_world).as_matrix()
    r_true = Rotation.from_quat(truth.quat_world).as_matrix()
    e_fit, e_true = np.asarray(fit.extent), np.asarray(truth.extent)
    # fitted axes relabelled: r_fit @ P.T; P maps fitted axis j to true axis i where P[i, j] != 0
    deltas = np.einsum("ij,kjl->kil", r_true.T @ r_fit, np.transpose(RELABEL, (0, 2, 1)))
    traces = np.trace(deltas, axis1=1, axis2=2)
    best = int(np.argmax(traces))
    rot_err = math.degrees(math.acos(float(np.clip((traces[best] - 1) / 2, -1.0, 1.0))))
    ext_fit = np.abs(RELABEL[best]) @ e_fit
    return {
        "centre_mm": 1e3 * float(np.linalg.norm(np.subtract(fit.center_world, truth.center_world))),
        "up_deg": _angle(_up_axis(r_fit), _up_axis(r_true)),
        "rot_deg": rot_err,
        "extent_mm": 1e3 * float(np.mean(np.abs(ext_fit - e_true))),
        "lean_deg": _angle(_up_axis(r_true), np.array([0.0, 0.0, 1.0])),
        "visibility": float(truth.visibility),
        "flagged": FLAG in fit.fit_flags,
    }


def _fit_frame(sample, truth_ids: np.ndarray, truth, cfg: FitConfig):
    """Fit ``sample`` (instances = the true map or a degraded one) and pair detections with
    truth by mask overlap; returns (rows, unfitted pairs as (lean, visibility), CPU s)."""
    dets = relabel(sample.instances)
    ids = tuple(range(1, int(dets.max()) + 1))
    records = initial_objects(InstanceMasks(dets, ids), sample.depth, {})
    fsample = dataclasses.replace(sample, instances=dets, objects=records)
    start = time.process_time()
    fitted, _ = fit_boxes(fsample, cfg)
    seconds = time.process_time() - start
    by_true = {o.id: o for o in truth}
    rows, unfitted = [], []
    for rec in fitted:
        det = dets == rec.id
        under = truth_ids[det]
        under = under[under > 0]
        if under.size == 0:
            continue
        tid = int(np.bincount(under).argmax())
        inter = int((under == tid).sum())
        union = int(det.sum() + (truth_ids == tid).sum() - inter)
        if tid not in by_true or inter / union < MIN_PAIR_IOU:
            continue
        values = (*rec.center_world, *rec.quat_world, *rec.extent)
        if not all(math.isfinite(v) for v in values):
            t = by_true[tid]
            lean = _angle(_up_axis(Rotation.from_quat(t.quat_world).as_matrix()), np.eye(3)[2])
            unfitted.append((lean, t.visibility))
            continue
        rows.append(pair_errors(rec, by_true[tid]))
    return rows, unfitted, seconds


def _frames(cfg: EvalConfig, difficulty: str, scenes: int, cache: str):
    scene_cfg = dataclasses.replace(cfg.scene, width=WIDTH, height=HEIGHT)
    source = GeneratedScenes(scene_cfg, BASE_SEED, cfg.fill_rounds, cache)
    for episode in range(scenes):
        with BulletClient(scene_cfg.renderer) as client:
            world = source.build(client, difficulty, episode)
            ee = ee_start_pose(WIDTH, HEIGHT, scene_cfg.fov_y_deg)
            obs = observe(world, f"{difficulty}-e{episode}", 0, ee, (WIDTH, HEIGHT),
                          scene_cfg.fov_y_deg, with_image=True, privileged=True)  # fmt: skip
        sample = to_sample(obs, obs.objects, f"fitacc-{difficulty}-{episode}")
        truth = [o for o in sample.objects if o.visible_px > 0]
        yield episode, sample, truth


def _table(rows: list[dict], unfitted: list, key: str, bins, fmt) -> list[str]:
    out = [
        "| bin | n | unfitted | centre mm (median) | up-normal ° (median) | share up < 14° "
        "| rotation ° (median) | extent mm (median) | bad | flagged / bad |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    idx = 0 if key == "lean_deg" else 1
    for lo, hi in (*bins, (None, None)):
        if lo is None:
            sel, name, miss = rows, "all", len(unfitted)
        else:
            sel = [r for r in rows if lo <= r[key] < hi]
            name = fmt(lo, hi)
            miss = sum(1 for u in unfitted if lo <= u[idx] < hi)
        if not sel:
            out.append(f"| {name} | 0 | {miss} | | | | | | | |")
            continue
        up = np.array([r["up_deg"] for r in sel])
        bad = up > BAD_UP_DEG
        flagged = sum(1 for r, b in zip(sel, bad, strict=True) if b and r["flagged"])
        med = {
            k: float(np.median([r[k] for r in sel])) for k in ("centre_mm", "rot_deg", "extent_mm")
        }
        share = f"{flagged / bad.sum():.2f}" if bad.any() else "–"
        out.append(
            f"| {name} | {len(sel)} | {miss} | {med['centre_mm']:.1f} | {np.median(up):.2f} "
            f"| {np.mean(~bad):.3f} | {med['rot_deg']:.2f} | {med['extent_mm']:.1f} "
            f"| {int(bad.sum())} | {flagged} / {int(bad.sum())} ({share}) |"
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=4, help="scenes per difficulty")
    parser.add_argument("--difficulties", nargs="+", default=["easy", "moderate", "hard"])
    parser.add_argument("--cache", default="", help="scene snapshot folder (reused on rerun)")
    args = parser.parse_args()
    cfg = load_config(EvalConfig, CONFIG, "eval")
    conditions = {"clean": SimFitConfig(), "sensor": FitConfig()}
    results = {c: ([], [], {}) for c in conditions}
    for difficulty in args.difficulties:
        for episode, sample, truth in _frames(cfg, difficulty, args.scenes, args.cache):
            rng = np.random.default_rng([BASE_SEED, episode, len(difficulty)])
            noisy = dataclasses.replace(
                sample,
                depth=degrade_depth(
                    sample.depth, sample.rgb, sample.intrinsics, rng, SensorModel()
                ),
                instances=degrade_masks(sample.instances, rng, MaskModel()),
            )
            for name, frame in (("clean", sample), ("sensor", noisy)):
                rows, unfitted, seconds = _fit_frame(
                    frame, sample.instances, truth, conditions[name]
                )
                results[name][0].extend(rows)
                results[name][1].extend(unfitted)
                results[name][2].setdefault(difficulty, []).append(seconds)
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"{args.scenes} scenes per difficulty ({', '.join(args.difficulties)}), {WIDTH} x {HEIGHT}, "
          f"base seed {BASE_SEED}; load average at the end {load}\n")  # fmt: skip
    for name, (rows, unfitted, seconds) in results.items():
        print(f"### {name}: by true lean\n")
        print("\n".join(_table(rows, unfitted, "lean_deg", LEAN_BINS, lambda a, b: f"{a}–{b}°")))
        print(f"\n### {name}: by true visibility\n")
        print("\n".join(_table(rows, unfitted, "visibility", VIS_BINS,
                               lambda a, b: f"{a:.1f}–{min(b, 1.0):.1f}")))  # fmt: skip
        times = ", ".join(f"{d} {np.median(s):.2f} (max {max(s):.2f})" for d, s in seconds.items())
        print(f"\n{name}: fit CPU s per frame, median: {times}\n")


if __name__ == "__main__":
    main()
