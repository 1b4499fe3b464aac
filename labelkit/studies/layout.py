"""Rows and tables in the paper's layout, from the cells of ``labelkit.studies.library``:
``cell_text`` (one metric of a cell as ``mean ± std``), ``failures_table`` (why picks fail,
per framework and difficulty), ``section_of`` and ``laid_out`` (Table 1's sections and
their order) and ``write_sr_plot`` (each cell's SR)."""

from __future__ import annotations

from pathlib import Path

from labelkit.closed_loop.metrics import format_mean_std
from labelkit.closed_loop.report import (
    FAILURE_COLUMNS,
    POLICY_GROUPS,
    policy_group,
)
from labelkit.studies.library import Study
from labelkit.studies.report import (
    Table,
    failure_cells,
    plot_series,
    sr_point,
)


def cell_text(row: dict | None, name: str, digits: int = 1) -> str:
    """``mean ± std`` of metric ``name`` in a ``ResultRow.to_json()`` dict ('' if absent)."""
    if not row:
        return ""
    count = int(row.get("episodes") or -1)
    return format_mean_std(row.get(name), row.get(f"{name}_std"), count, digits)


def failures_table(study: Study, evals: dict[str, dict]) -> Table:
    """Why picks fail, per framework and difficulty: failed attempts per episode by cause
    group, the commonest causes, and the perception errors (``failure_cells``)."""
    eval_cfg = study.eval_config(["sph"])
    rows, sections = [], []
    for name in laid_out(evals):
        per = evals[name]["rows"]
        for d in eval_cfg.difficulties:
            row = per.get(d)
            rows.append([name, d, *failure_cells(row)])
            sections.append(section_of(evals[name]))
    notes = [
        "Failed attempts per episode by cause group: seal (no_seal:*), grip (seal_lost:*, "
        "dropped), aim (missed, no_contact), ordering (contact_other, "
        "collision_at_prepick), refusal (surface_tilt, out_of_workspace, not_exposed); "
        "errors are means over the attempts (cm, degrees), ± std over episodes.",
    ]
    return Table("Why picks fail", ["Framework", "Difficulty", *FAILURE_COLUMNS], rows, notes,
                 sections=sections)  # fmt: skip


def section_of(cell: dict) -> str:
    """The Table 1 section title of an eval cell (``closed_loop.report.policy_group``)."""
    privileged = bool(next(iter(cell["rows"].values()), {}).get("privileged"))
    return POLICY_GROUPS[policy_group(cell["policy"], privileged)]


def laid_out(evals: dict[str, dict]) -> list[str]:
    """The names of ``evals`` by Table 1 section, keeping their order within a section."""
    rank = {title: i for i, title in enumerate(POLICY_GROUPS.values())}
    return sorted(evals, key=lambda name: rank[section_of(evals[name])])


def write_sr_plot(study: Study, name: str, title: str, evals: dict[str, dict]) -> Path:
    """``DIR/<name>.png``: each eval cell's SR (x: the cells, one line per difficulty)."""
    difficulties = study.eval_config(["sph"]).difficulties
    series = {d: [sr_point(c["rows"].get(d)) for c in evals.values()] for d in difficulties}
    return plot_series(study.out / f"{name}.png", title, "policy", "SR (%)", list(evals), series)
