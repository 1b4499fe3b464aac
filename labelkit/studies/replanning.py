"""The paper's order-stability study (Table 2): LD and SR per framework and interval.

    labelkit study replanning configs/eval-replanning.toml --out out/study-replanning

The config is an eval config (``[eval]``, ``labelkit.closed_loop.EvalConfig``) plus an
optional ``[replanning]`` section with ``intervals`` (default the paper's 1, 5, 10).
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
from pathlib import Path

from labelkit.closed_loop.config import PAPER_INTERVALS, EvalConfig
from labelkit.closed_loop.report import FAILURE_COLUMNS, display_name, privilege_mark
from labelkit.closed_loop.run import policy_slug, run_eval
from labelkit.config import ConfigError, load_config, load_toml, to_dict
from labelkit.errors import UsageError
from labelkit.studies.report import (
    PAPER_RESULTS,
    Table,
    cached_cell,
    failure_cells,
    paper_key,
    plot_series,
    write_table,
)

PAPER_DIFFICULTY = "moderate"
"""The scene of the paper's Table 2 (its interval-1 GT+SPH SR, 96.3 %, is the moderate one)."""

_RUN_ONLY = (
    "policies",
    "difficulties",
    "interval",
    "workers",
    "progress",
    "frames_episodes",
    "record",
)
"""EvalConfig fields that do not change a cell's numbers (or are set per cell)."""


def main(args: argparse.Namespace) -> int:
    if getattr(args, "mode", None):
        raise UsageError(f"study replanning: --mode takes no value here, got {args.mode!r}")
    cfg, intervals = _load(args)
    out = Path(args.out)
    digest = config_digest(cfg)
    cells: dict[tuple[str, int, str], dict] = {}
    for interval in intervals:  # interval 1 of every policy first: the paper's Table 1
        for policy in cfg.policies:
            for difficulty in cfg.difficulties:
                key = f"{policy_slug(policy)}-k{interval}-{difficulty}-{digest}"
                sub = dataclasses.replace(
                    cfg, policies=[policy], difficulties=[difficulty], interval=interval
                )
                cells[policy, interval, difficulty] = cached_cell(
                    out, key, lambda sub=sub, key=key: _run_cell(sub, out / "runs" / key)
                )
    table = replanning_table(cfg, intervals, cells)
    failures = failures_table(cfg, intervals, cells)
    paths = write_table(out, "replanning", table, extra={"config_digest": digest},
                        more=[failures])  # fmt: skip
    series = {
        f"{policy} {d}": [cells[policy, k, d]["sr"] for k in intervals]
        for policy in cfg.policies
        for d in cfg.difficulties
    }
    plot = plot_series(
        out / "replanning.png", "SR vs replanning interval", "interval", "SR (%)",
        intervals, series,
    )  # fmt: skip
    print(table.markdown())
    print(failures.markdown())
    print("written: " + ", ".join(str(p) for p in [*paths, plot]))
    return 0


def _load(args: argparse.Namespace) -> tuple[EvalConfig, list[int]]:
    overrides = list(getattr(args, "overrides", None) or [])
    if getattr(args, "workers", None):
        overrides.append(f"workers={args.workers}")
    try:
        cfg = load_config(EvalConfig, args.config, section="eval", overrides=overrides)
        raw = load_toml(args.config).get("replanning", {}) if args.config else {}
    except (ConfigError, ValueError) as e:
        raise UsageError(f"study replanning: {e}") from None
    unknown = set(raw) - {"intervals"}
    if unknown:
        raise UsageError(f"{args.config} [replanning]: unknown keys {sorted(unknown)}")
    intervals = raw.get("intervals", list(PAPER_INTERVALS))
    if (
        not isinstance(intervals, list)
        or not intervals
        or not all(isinstance(k, int) and not isinstance(k, bool) and k > 0 for k in intervals)
    ):
        raise UsageError(
            f"{args.config} [replanning] intervals: expected a list of positive integers, "
            f"got {intervals!r}"
        )
    return cfg, sorted(set(intervals))


def config_digest(cfg: EvalConfig) -> str:
    """8 hex digits naming the eval config's protocol (fields that change the numbers)."""
    data = {k: v for k, v in to_dict(cfg).items() if k not in _RUN_ONLY}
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
            name = display_name(policy, privileged, cfg.pick.refine)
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
                name = display_name(policy, bool(cell["privileged"]), cfg.pick.refine)
                rows.append([k, name, d, *failure_cells(cell)])
    notes = ["Failed attempts per episode by cause group (labelkit.closed_loop.report)."]
    return Table("Why picks fail, per replanning interval", columns, rows, notes)
