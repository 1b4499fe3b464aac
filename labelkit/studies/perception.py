"""``labelkit study perception CONFIG --out DIR``: Fit+SPH against the quality of its masks.

    labelkit study perception configs/study-perception.toml --out out/study-perception

The two-stage baseline ``fit:sph`` (masks -> fitted boxes -> SPH,
``labelkit.closed_loop.perception``) sees the render's instance masks through a stand-in
segmenter. This study runs it at each level of ``[study.perception] levels``: a named
table of ``[eval.perception]`` fields (``grow_px`` erosion < 0 / dilation > 0 in pixels,
``drop_p`` missed instances, ``merge_q`` merged touching pairs, ``fp_blobs``
false-positive masks on the background, ``depth_noise`` the real sensor model's scale)
that replace the config's own ``[eval.perception]`` for that column. The reference
rows, GT+SPH and GT+random (``references``), run on the same scenes. Its plot reads like
the paper's Table 3: where Fit+SPH's SR falls to GT+random's (the dashed line).

The config is an eval config (``[eval]``, ``labelkit.closed_loop.EvalConfig``; its
``policies`` are not used) plus ``[study.perception]`` (``PerceptionSettings``); it
trains nothing. Each (level, difficulty) of ``fit:sph`` and each (reference,
difficulty) is one ``run_eval`` cell (run folder ``DIR/runs/<key>``, its
``results.json`` row kept as ``DIR/cells/<key>.json``); each (level, difficulty) also has
a mask-quality cell (``DIR/cells/quality-<key>.json``). A key holds a hash of the
protocol fields it depends on, so a rerun reuses every finished cell and a changed
setting computes new ones; the reference cells' keys leave ``[eval.perception]`` out.

Mask quality of a level (``mask_quality`` on each episode's first frame, decision 0:
the episode's scene built and settled as the evaluator does, degraded with the
evaluator's seed for that decision):

- **mask IoU**: for every rendered instance visible in the frame, the largest IoU
  (|A ∩ B| / |A ∪ B|, pixels) with any degraded mask; a missed instance counts 0. The
  frame's value is the mean over its rendered instances; the level's the mean over
  frames (1.00 for clean masks; false positives do not lower it);
- **spurious / frame**: degraded masks with IoU < 0.5 to every rendered instance
  (false-positive blobs, masks eroded or merged beyond recognition);
- **depth error (mm)** and **depth holes (%)**: over the rendered instances' pixels, the
  mean |sensed - rendered| depth where both exist, and the share the sensor lost.

Outputs: ``DIR/perception.md|csv|json`` (per difficulty, one column per level then the
reference columns; rows SR ± one standard error, objects picked, attempts, objects left
and how the episodes ended (SR = successes / attempts does not count objects a level's
plans never reach), RC, OD, the mask quality, and "Why picks fail"; the CSV holds the first difficulty's table) and ``DIR/perception.png`` (SR per
level with standard-error bars, y in [0, 100], GT+random dashed and GT+SPH dotted).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from labelkit.closed_loop.config import EvalConfig
from labelkit.closed_loop.perception_config import PerceptionConfig
from labelkit.closed_loop.report import FAILURE_COLUMNS
from labelkit.closed_loop.run import policy_slug
from labelkit.config import (
    ConfigError,
    apply_override,
    check_finite,
    from_dict,
    load_toml,
    set_fields_dict,
    to_dict,
)
from labelkit.errors import EXIT_OK, UsageError
from labelkit.evaluation import run_eval
from labelkit.studies.layout import cell_text
from labelkit.studies.library import RUN_ONLY_EVAL_FIELDS, parse_study_section
from labelkit.studies.report import (
    Table,
    cached_cell,
    failure_cells,
    plot_series,
    sr_point,
    write_table,
)

NAMES = {"fit:sph": "Fit+SPH", "sph": "GT+SPH", "random": "GT+random"}
"""Display names of the study's policies."""

_LEVEL_NAME = re.compile(r"^[A-Za-z0-9_.+-]+$")

_RUN_ONLY = ("policies", "difficulties", *RUN_ONLY_EVAL_FIELDS)
"""``EvalConfig`` fields that do not change a cell's numbers (or are set per cell)."""


def _default_levels() -> dict[str, dict[str, Any]]:
    return {"clean": {}, "degraded": {"grow_px": -1, "drop_p": 0.05, "merge_q": 0.05}}


@dataclass
class PerceptionSettings:
    """``[study.perception]``.

    levels: level name -> ``[eval.perception]`` fields replacing the config's for that
    column (``{}``: the config's own, clean by default), in the order of the columns: put
    them from clean to harshest. Default: clean and ``configs/eval-perception-degraded``'s
    masks. policy: the image policy studied (a ``fit:ORDER``). references: privileged
    policies run beside it on the same scenes (``sph`` and ``random``: GT+SPH, GT+random).
    """

    levels: dict[str, dict[str, Any]] = field(default_factory=_default_levels)
    policy: str = "fit:sph"
    references: list[str] = field(default_factory=lambda: ["sph", "random"])

    def __post_init__(self) -> None:
        if not self.levels:
            raise ValueError("levels must name at least one level")
        for name, fields in self.levels.items():
            if not _LEVEL_NAME.match(name):
                raise ValueError(f"levels: {name!r}: use letters, digits and _ . + - only")
            if not isinstance(fields, dict):
                raise ValueError(f"levels.{name}: expected a table of [eval.perception] fields")
            if "fit" in fields:
                raise ValueError(f"levels.{name}: set the fitter in [eval.perception.fit]")
        if not self.policy.startswith("fit:"):
            raise ValueError(f"policy must be a fit:ORDER policy, got {self.policy!r}")
        if any(r.startswith("fit:") for r in self.references):
            raise ValueError(f"references are GT policies, got {self.references}")


SETTINGS = PerceptionSettings


@dataclass
class PerceptionStudy:
    """The parsed config: the eval protocol, the study's settings and each level's table."""

    cfg: EvalConfig
    settings: PerceptionSettings
    levels: dict[str, PerceptionConfig]
    out: Path
    config_path: Path


def main(args: argparse.Namespace) -> int:
    study = load(args)
    cfg, s = study.cfg, study.settings
    frames: dict[tuple[str, int], Any] = {}  # (difficulty, episode) -> first frame, this run
    fit: dict[tuple[str, str], dict] = {}
    quality: dict[tuple[str, str], dict] = {}
    refs: dict[tuple[str, str], dict] = {}
    for d in cfg.difficulties:  # references first: the plot's scale
        for policy in s.references:
            sub = _cell_config(cfg, policy, d, PerceptionConfig())
            refs[policy, d] = _eval(study, f"{policy_slug(policy)}-{d}", sub)
    for d in cfg.difficulties:
        for name, level in study.levels.items():
            sub = _cell_config(cfg, s.policy, d, level)
            fit[name, d] = _eval(study, f"{policy_slug(s.policy)}-{name}-{d}", sub)
            quality[name, d] = _quality(study, name, d, sub, frames)
    tables = [perception_table(study, d, fit, quality, refs) for d in cfg.difficulties]
    extra = {
        "levels": {n: to_dict(lv) for n, lv in study.levels.items()},
        "cells": {f"{n}-{d}": {"eval": fit[n, d], "quality": quality[n, d]} for n, d in fit},
        "references": {f"{p}-{d}": row for (p, d), row in refs.items()},
    }
    paths = write_table(study.out, "perception", tables[0], extra=extra, more=tables[1:])
    plot = perception_plot(study, fit, quality, refs)
    for t in tables:
        print(t.markdown())
    print("wrote " + ", ".join(str(p) for p in [*paths, plot] if p))
    return EXIT_OK


# ----------------------------------------------------------------------------- config


def load(args: argparse.Namespace) -> PerceptionStudy:
    """The study of ``args.config`` with ``args.overrides`` (``--set eval.episodes=2``,
    ``--set study.perception.policy=...``); ``UsageError`` / ``ConfigError`` when unusable."""
    if args.config is None:
        raise UsageError("study perception: a CONFIG is needed (configs/study-perception.toml)")
    data = load_toml(args.config)
    for item in getattr(args, "overrides", None) or []:
        apply_override(data, item)
    unknown = sorted(set(data) - {"eval", "study"})
    if unknown:
        raise ConfigError(f"{args.config}: unknown section [{unknown[0]}]; expected eval, study")
    check_finite(data, str(args.config))
    eval_data = json.loads(json.dumps(data.get("eval", {})))
    if getattr(args, "workers", None):
        eval_data["workers"] = args.workers
    cfg = from_dict(EvalConfig, eval_data, where=f"{args.config} [eval]")
    _, own = parse_study_section(data.get("study", {}), str(args.config), args.study_settings)
    settings = own.get("perception", PerceptionSettings())
    base = to_dict(cfg.perception)
    levels = {}
    for name, fields in settings.levels.items():
        merged = {**base, **json.loads(json.dumps(fields))}
        where = f"{args.config} [study.perception] levels.{name}"
        levels[name] = from_dict(PerceptionConfig, merged, where=where)
    return PerceptionStudy(cfg, settings, levels, Path(args.out), Path(args.config))


def _cell_config(cfg: EvalConfig, policy: str, difficulty: str, level: PerceptionConfig):
    return dataclasses.replace(cfg, policies=[policy], difficulties=[difficulty], perception=level)


def _digest(data: object) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:8]


def protocol_digest(cfg: EvalConfig) -> str:
    """8 hex digits naming a cell's protocol (the fields that change its numbers)."""
    return _digest({k: v for k, v in set_fields_dict(cfg).items() if k not in _RUN_ONLY})


# ----------------------------------------------------------------------------- cells


def _eval(study: PerceptionStudy, key: str, cfg: EvalConfig) -> dict:
    """The ``results.json`` row of one policy on one difficulty, run once."""
    key = f"{key}-{protocol_digest(cfg)}"

    def compute() -> dict:
        report = run_eval(cfg, study.out / "runs" / key, scene_source(cfg, study.out))
        return report.rows[0].to_json()

    return cached_cell(study.out, key, compute)


def _quality(
    study: PerceptionStudy, name: str, difficulty: str, cfg: EvalConfig, frames: dict
) -> dict:
    """Mask quality of level ``name`` on the first frame of each of the cell's episodes."""
    scene = {k: to_dict(getattr(cfg, k)) for k in ("scene", "sim", "pick")}
    key = f"quality-{name}-{difficulty}-" + _digest(
        [scene, cfg.base_seed, cfg.fill_rounds, cfg.episodes, set_fields_dict(cfg.perception)]
    )

    def compute() -> dict:
        rows = [
            frame_quality(first_frame(cfg, difficulty, e, study.out, frames), cfg.perception)
            for e in range(cfg.episodes)
        ]
        return summarize_quality(rows)

    return cached_cell(study.out, key, compute)


def scene_source(cfg: EvalConfig, out: Path):
    """The scenes of every cell: ``run_eval``'s own source, its snapshots kept once for the
    whole study in ``out/scenes`` (``scene_cache``), so each scene is built once."""
    from labelkit.closed_loop.scenes import GeneratedScenes

    cache = str(out / "scenes") if cfg.scene_cache else ""
    return GeneratedScenes(cfg.scene, cfg.base_seed, cfg.fill_rounds, cache)


def first_frame(cfg: EvalConfig, difficulty: str, episode: int, out: Path, frames: dict):
    """The observation of an episode's first decision, as ``run_one`` and ``run_episode``
    make it (the scene from ``scene_source``, the cup at its start, the
    initial settle, objects outside the workspace removed); kept in ``frames``."""
    if (difficulty, episode) in frames:
        return frames[difficulty, episode]
    from generators.bullet import BulletClient
    from labelkit.closed_loop.episode import _initial_settle  # the evaluator's own settle
    from labelkit.closed_loop.observation import observe
    from labelkit.picking.suction import SuctionCup, start_pose

    scenes = scene_source(cfg, out)
    with BulletClient(cfg.scene.renderer) as client:
        world = scenes.build(client, difficulty, episode)
        pose = start_pose()
        SuctionCup(world.client, cfg.pick, pose[:3])
        _initial_settle(world, cfg)
        obs = observe(world, f"{difficulty}-e{episode:05d}", 0, pose,
                      (cfg.scene.width, cfg.scene.height), cfg.scene.fov_y_deg,
                      with_image=True, privileged=False)  # fmt: skip
    frames[difficulty, episode] = obs
    return obs


def frame_quality(obs, level: PerceptionConfig) -> dict:
    """One frame's mask IoU, spurious masks, depth error (mm) and depth holes (share) at
    ``level``, drawn as ``perception.detect`` draws them for that decision."""
    from labelkit.closed_loop.perception import (
        degrade_masks,
        mask_quality,
        perception_rng,
        sensed_depth,
    )

    rendered = obs.frame.instances
    rng = perception_rng(level, obs.scene_key, obs.decision)
    q = mask_quality(rendered, degrade_masks(rendered, level, rng))
    depth = sensed_depth(obs, level, rng)
    on_objects = (rendered > 0) & (obs.frame.depth > 0)
    both = on_objects & (depth > 0)
    err = np.abs(depth[both].astype(np.float64) - obs.frame.depth[both])
    return {
        "iou": q.iou,
        "spurious": q.spurious,
        "depth_err_mm": float(err.mean() * 1000.0) if err.size else math.nan,
        "depth_holes": float(1.0 - both.sum() / max(int(on_objects.sum()), 1)),
    }


def summarize_quality(rows: list[dict]) -> dict:
    """Means over frames (``iou_std``: the IoU's std over frames) and the frame count."""
    out: dict[str, float | int | None] = {"frames": len(rows)}
    for name in ("iou", "spurious", "depth_err_mm", "depth_holes"):
        values = np.array([r[name] for r in rows], dtype=np.float64)
        values = values[np.isfinite(values)]
        out[name] = float(values.mean()) if values.size else None
    ious = np.array([r["iou"] for r in rows], dtype=np.float64)
    out["iou_std"] = float(ious.std()) if ious.size else None
    return out


# ----------------------------------------------------------------------------- table, plot


def level_text(level: PerceptionConfig) -> str:
    """A level's degradations in a few words ('clean' when none is set)."""
    parts = []
    if level.grow_px < 0:
        parts.append(f"erode {-level.grow_px} px")
    elif level.grow_px > 0:
        parts.append(f"dilate {level.grow_px} px")
    for name, label in (("drop_p", "drop"), ("merge_q", "merge"), ("fp_blobs", "FP"),
                        ("depth_noise", "depth ×")):  # fmt: skip
        value = getattr(level, name)
        if value:
            parts.append(f"{label} {value:g}" if label != "depth ×" else f"depth ×{value:g}")
    return ", ".join(parts) or "clean"


def _sr_text(row: dict | None) -> str:
    mean, se = sr_point(row)
    if not math.isfinite(mean):
        return ""
    return f"{mean:.1f}" + (f" ± {se:.1f}" if math.isfinite(se) else "")


def _ends_text(row: dict | None) -> str:
    """How the episodes ended, e.g. ``cleared 18, plan_exhausted 2``."""
    ends = (row or {}).get("end_reasons") or {}
    return ", ".join(f"{k} {v}" for k, v in sorted(ends.items(), key=lambda kv: -kv[1]))


def _num(value: float | None, digits: int, scale: float = 1.0) -> str:
    return "" if value is None or not math.isfinite(value) else f"{value * scale:.{digits}f}"


def perception_table(
    study: PerceptionStudy, difficulty: str, fit: dict, quality: dict, refs: dict
) -> Table:
    """One difficulty: a column per level, then the reference columns; rows as the module
    docstring says."""
    s = study.settings
    names = list(study.levels)
    ref_names = [NAMES.get(r, r) for r in s.references]
    columns = ["", *names, *ref_names]
    evals = [fit[n, difficulty] for n in names] + [refs[r, difficulty] for r in s.references]
    qs = [quality[n, difficulty] for n in names]
    blank = [""] * len(s.references)
    rows: list[list[object]] = [
        [
            "degradation",
            *(level_text(study.levels[n]) for n in names),
            *(["GT boxes"] * len(blank)),
        ],
        ["SR (%) ↑", *(_sr_text(e) for e in evals)],
        ["picked / ep.", *(cell_text(e, "succ") for e in evals)],
        ["attempts / ep.", *(cell_text(e, "attempts") for e in evals)],
        ["left / ep.", *(cell_text(e, "left") for e in evals)],
        ["episodes ended", *(_ends_text(e) for e in evals)],
        ["RC ↓", *(cell_text(e, "rc") for e in evals)],
        ["OD (cm) ↓", *(cell_text(e, "od", 2) for e in evals)],
        ["mask IoU", *(_num(q.get("iou"), 3) for q in qs), *blank],
        ["spurious / frame", *(_num(q.get("spurious"), 2) for q in qs), *blank],
        ["depth error (mm)", *(_num(q.get("depth_err_mm"), 2) for q in qs), *blank],
        ["depth holes (%)", *(_num(q.get("depth_holes"), 1, 100.0) for q in qs), *blank],
    ]
    cells = [failure_cells(e) for e in evals]
    for i, label in enumerate(FAILURE_COLUMNS):
        rows.append([label, *(c[i] for c in cells)])
    cfg = study.cfg
    notes = [
        f"{NAMES.get(s.policy, s.policy)} on {difficulty}, {cfg.episodes} episodes per column "
        f"(base seed {cfg.base_seed}, {cfg.scene.width} × {cfg.scene.height}, replanning every "
        f"{cfg.interval} pick(s)); SR ± one standard error over episodes; the other rows "
        "mean ± std. SR is successes / attempts: a level whose detections cannot be fitted "
        "ends its episodes early (plan_exhausted) with objects left, which SR does not count; "
        "read it with picked and left.",
        "mask IoU: per rendered instance of each episode's first frame, its best IoU with "
        "any degraded mask (missed: 0), averaged; spurious: degraded masks with IoU < 0.5 to "
        "every instance; depth error and holes over the instances' pixels.",
        "Failure rows: failed attempts per episode by cause group (labelkit.closed_loop.report).",
        f"config: {study.config_path}",
    ]
    return Table(f"Perception study ({difficulty}): SR against mask quality", columns, rows,
                 notes)  # fmt: skip


def perception_plot(study: PerceptionStudy, fit: dict, quality: dict, refs: dict) -> Path | None:
    """``DIR/perception.png``: SR per level (bars, standard-error bars), one series per
    difficulty; GT+random dashed, GT+SPH dotted."""
    cfg, s = study.cfg, study.settings
    names = list(study.levels)
    first = cfg.difficulties[0]
    x = []
    for n in names:
        iou = quality[n, first].get("iou")
        x.append(n if iou is None else f"{n}\nIoU {iou:.2f}")
    series = {
        f"{NAMES.get(s.policy, s.policy)} {d}": [sr_point(fit[n, d]) for n in names]
        for d in cfg.difficulties
    }
    styles = {"random": "--", "sph": ":"}
    lines = {
        f"{NAMES.get(r, r)} {d}": (sr_point(refs[r, d])[0], styles.get(r, "-."))
        for r in s.references
        for d in cfg.difficulties
    }
    return plot_series(study.out / "perception.png", "SR against perception quality",
                       f"mask degradation (IoU on {first})", "SR (%)", x, series,
                       lines=lines)  # fmt: skip
