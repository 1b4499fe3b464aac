"""The paper's order-stability study (Table 2): LD and SR per framework and interval.

    labelkit study replanning configs/eval-replanning.toml --out out/study-replanning

The config is an eval config (``[eval]``, ``labelkit.closed_loop.EvalConfig``) plus an
optional ``[study.replanning]`` table with ``intervals`` (default the paper's 1, 5, 10;
``ReplanningSettings``). It trains no model, so ``[study]``'s shared settings are not used.
Every (policy, interval, difficulty) is one cell: one ``run_eval`` of that policy on that
difficulty at that replanning interval, its run folder under ``DIR/runs/<key>`` and its
``results.json`` row kept as ``DIR/cells/<key>.json``. The key holds a hash of the eval
config's protocol fields, so a rerun with the same config reuses every finished cell
and a changed config (episodes, seeds, pick settings) computes new ones.

Outputs: ``DIR/replanning.md|csv|json`` (rows: interval x policy; LD and SR per
difficulty beside the paper's figures, ``studies.report.PAPER_RESULTS``, which are its
moderate scene; the Markdown and JSON also hold "Why picks fail" per interval, policy and
difficulty) and ``DIR/replanning.png`` (SR over the intervals, one line per policy and
difficulty).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

from labelkit.closed_loop.config import PAPER_INTERVALS, EvalConfig
from labelkit.closed_loop.report import FAILURE_COLUMNS, display_name, privilege_mark
from labelkit.closed_loop.run import policy_slug
from labelkit.config import ConfigError, load_config, load_toml, set_fields_dict
from labelkit.errors import UsageError
from labelkit.evaluation import run_eval
from labelkit.studies.library import RUN_ONLY_EVAL_FIELDS, parse_study_section
from labelkit.studies.report import (
    PAPER_RESULTS,
    Table,
    cached_cell,
    failure_cells,
    paper_key,
    plot_series,
    sr_point,
    write_table,
)

PAPER_DIFFICULTY = "moderate"
"""The scene of the paper's Table 2 (its interval-1 GT+SPH SR, 96.3 %, is the moderate one)."""

_RUN_ONLY = ("policies", "difficulties", "interval", *RUN_ONLY_EVAL_FIELDS)
"""EvalConfig fields that do not change a cell's numbers (or are set per cell)."""


@dataclass
class ReplanningSettings:
    """``[study.replanning]``: the replanning intervals (picks between plans), each a
    positive integer; the table lists each once, in increasing order."""

    intervals: list[int] = field(default_factory=lambda: list(PAPER_INTERVALS))

    def __post_init__(self) -> None:
        k = self.intervals
        if not k or not all(isinstance(i, int) and not isinstance(i, bool) and i > 0 for i in k):
            raise ValueError(f"intervals: expected a list of positive integers, got {k!r}")


SETTINGS = ReplanningSettings


def main(args: argparse.Namespace) -> int:
    if getattr(args, "mode", None):
        raise UsageError(f"study replanning: --mode takes no value here, got {args.mode!r}")
    cfg, intervals = _load(args)
    out = Path(args.out)
    digest = config_digest(cfg)
    cells: dict[tuple[str, int, str], dict] = {}
    for key, sub in _cells(cfg, intervals):
        cells[sub.policies[0], sub.interval, sub.difficulties[0]] = cached_cell(
            out, key, lambda sub=sub, key=key: _run_cell(sub, out / "runs" / key)
        )
    table = replanning_table(cfg, intervals, cells)
    failures = failures_table(cfg, intervals, cells)
    paths = write_table(out, "replanning", table, extra={"config_digest": digest},
                        more=[failures])  # fmt: skip
    series = {
        f"{policy} {d}": [sr_point(cells[policy, k, d]) for k in intervals]
        for policy in cfg.policies
        for d in cfg.difficulties
    }
    plot = plot_series(
        out / "replanning.png", "SR vs replanning interval", "interval", "SR (%)",
        intervals, series,
    )  # fmt: skip
    print(table.markdown())
    print(failures.markdown())
    print("written: " + ", ".join(str(p) for p in [*paths, plot] if p))
    return 0


def _cells(cfg: EvalConfig, intervals: list[int]) -> list[tuple[str, EvalConfig]]:
    """(cell key, its config) of every (interval, policy, difficulty); interval 1 of every
    policy first: the paper's Table 1."""
    digest = config_digest(cfg)
    cells = []
    for interval in intervals:
        for policy in cfg.policies:
            for difficulty in cfg.difficulties:
                key = f"{policy_slug(policy)}-k{interval}-{difficulty}-{digest}"
                sub = dataclasses.replace(
                    cfg, policies=[policy], difficulties=[difficulty], interval=interval
                )
                cells.append((key, sub))
    return cells


def plan_cells(args: argparse.Namespace) -> list[tuple[EvalConfig, Path, bool]]:
    """Every eval cell of the study: (config, folder, whether its result is kept)."""
    cfg, intervals = _load(args)
    out = Path(args.out)
    return [
        (sub, out / "runs" / key, (out / "cells" / f"{key}.json").is_file())
        for key, sub in _cells(cfg, intervals)
    ]


def _load(args: argparse.Namespace) -> tuple[EvalConfig, list[int]]:
    overrides = list(getattr(args, "overrides", None) or [])
    if getattr(args, "workers", None):
        overrides.append(f"workers={args.workers}")
    for name in ("executor", "address"):
        if getattr(args, name, None):
            overrides.append(f"{name}={json.dumps(getattr(args, name))}")
    try:
        cfg = load_config(EvalConfig, args.config, section="eval", overrides=overrides)
        data = load_toml(args.config) if args.config else {}
    except (ConfigError, ValueError) as e:
        raise UsageError(f"study replanning: {e}") from None
    if "replanning" in data:
        raise ConfigError(
            f"{args.config}: [replanning] is now [study.replanning] (intervals); rename the section"
        )
    _, own = parse_study_section(data.get("study", {}), str(args.config), args.study_settings)
    settings = own.get("replanning", ReplanningSettings())
    return cfg, sorted(set(settings.intervals))


def config_digest(cfg: EvalConfig) -> str:
    """8 hex digits naming the eval config's protocol (fields that change the numbers)."""
    data = {k: v for k, v in set_fields_dict(cfg).items() if k not in _RUN_ONLY}
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:8]


def _run_cell(cfg: EvalConfig, out: Path) -> dict:
    report = run_eval(cfg, out)
    return report.rows[0].to_json()


def replanning_table(
    cfg: EvalConfig, intervals: list[int], cells: dict[tuple[str, int, str], dict]
) -> Table:
    """Rows interval x policy; per difficulty LD and SR (means over episodes)."""
    columns = ["Interval", "Framework", "Privilege"]
    for d in cfg.difficulties:
        columns += [f"LD {d}", f"LD tail {d}", f"SR {d} (%)"]
    columns += ["Paper LD", "Paper SR (%)"]
    rows = []
    for k in intervals:
        for policy in cfg.policies:
            privileged = bool(cells[policy, k, cfg.difficulties[0]]["privileged"])
            name = display_name(policy, privileged, cfg.pick.refine, cfg.pick.point)
            row: list[object] = [k, name, privilege_mark(privileged)]
            for d in cfg.difficulties:
                cell = cells[policy, k, d]
                row += [cell["ld"], cell.get("ld_tail"), cell["sr"]]
            paper = PAPER_RESULTS.get((paper_key(policy, privileged), k))
            row += [paper.ld, paper.sr.get(PAPER_DIFFICULTY)] if paper else [None, None]
            rows.append(row)
    episodes = cfg.episodes
    notes = [
        "LD: Levenshtein distance between consecutive plans (picks between replans count "
        "as deletions); LD tail: the same with the objects gone since removed from the "
        "previous plan (reshuffling only).",
        f"{episodes} episodes per cell; means over episodes. Success rule "
        f"`{cfg.pick.success_rule}`, approach `{cfg.pick.approach}`.",
        f"Paper LD / SR: the paper's figures for the {PAPER_DIFFICULTY} scene "
        "(labelkit.studies.report.PAPER_RESULTS: Table 2 where it has the row, else Table 1 "
        f"or 3 at interval 1); compare them with the {PAPER_DIFFICULTY} columns here.",
    ]
    return Table("Order stability under replanning intervals", columns, rows, notes, digits=1)


def failures_table(
    cfg: EvalConfig, intervals: list[int], cells: dict[tuple[str, int, str], dict]
) -> Table:
    """Why picks fail per interval, policy and difficulty (``failure_cells``)."""
    columns = ["Interval", "Framework", "Difficulty", *FAILURE_COLUMNS]
    rows = []
    for k in intervals:
        for policy in cfg.policies:
            for d in cfg.difficulties:
                cell = cells[policy, k, d]
                name = display_name(
                    policy, bool(cell["privileged"]), cfg.pick.refine, cfg.pick.point
                )
                rows.append([k, name, d, *failure_cells(cell)])
    notes = ["Failed attempts per episode by cause group (labelkit.closed_loop.report)."]
    return Table("Why picks fail, per replanning interval", columns, rows, notes)
