"""Study outputs: a table as Markdown, CSV and JSON, a PNG plot, reusable cells, and the
paper's published figures (``PAPER_RESULTS``) that the closed-loop tables print beside ours.

A *cell* is one unit of a study's work (one trained model, one evaluated policy at one
interval) whose result is a small JSON object. ``cached_cell`` runs it once and keeps
``DIR/cells/<key>.json``; a rerun of the study reads the file instead. A cell's file is
written to a temporary name and renamed, so an interrupted cell is simply redone.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

_KEY = re.compile(r"^[A-Za-z0-9_.=+-]+$")


def cached_cell(out_dir: Path, key: str, compute: Callable[[], dict]) -> dict:
    """The JSON result of cell ``key``: read from ``out_dir/cells`` or computed and kept."""
    if not _KEY.match(key):
        raise ValueError(f"cell key {key!r}: use letters, digits and _ . = + - only")
    path = Path(out_dir) / "cells" / f"{key}.json"
    if path.is_file():
        return json.loads(path.read_text())
    result = compute()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)
    return result


SECTION = "Section"
"""The column that holds a row's section title in CSV and JSON (``Table.sections``)."""


@dataclass
class Table:
    """A study table: a title, column names, rows of cells, and notes printed under it.

    Cells are strings or numbers; floats are written with ``digits`` decimals in
    Markdown and CSV, and as numbers in JSON. ``sections``, when given, holds one section
    title per row (rows of a section adjacent): Markdown prints a bold section row where
    the title changes, CSV and JSON a leading ``Section`` column.
    """

    title: str
    columns: list[str]
    rows: list[list[object]]
    notes: list[str] = field(default_factory=list)
    digits: int = 1
    sections: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.sections and len(self.sections) != len(self.rows):
            raise ValueError(
                f"{self.title}: {len(self.sections)} section titles for {len(self.rows)} rows"
            )

    def _fmt(self, v: object) -> str:
        if isinstance(v, float):
            return f"{v:.{self.digits}f}"
        return "" if v is None else str(v)

    def markdown(self) -> str:
        head = "| " + " | ".join(self.columns) + " |"
        rule = "|" + "|".join("---" for _ in self.columns) + "|"
        body = []
        for i, r in enumerate(self.rows):
            if self.sections and (i == 0 or self.sections[i] != self.sections[i - 1]):
                body.append(f"| **{self.sections[i]}** |" + " |" * (len(self.columns) - 1))
            body.append("| " + " | ".join(self._fmt(v) for v in r) + " |")
        notes = [f"\n{n}" for n in self.notes]
        return "\n".join([f"## {self.title}", "", head, rule, *body, *notes]) + "\n"

    def _columns_and_rows(self) -> tuple[list[str], list[list[object]]]:
        if not self.sections:
            return self.columns, self.rows
        rows = [[s, *r] for s, r in zip(self.sections, self.rows, strict=True)]
        return [SECTION, *self.columns], rows

    def csv(self) -> str:
        columns, rows = self._columns_and_rows()
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(columns)
        w.writerows([[self._fmt(v) for v in r] for r in rows])
        return buf.getvalue()

    def records(self) -> list[dict]:
        columns, rows = self._columns_and_rows()
        return [dict(zip(columns, r, strict=True)) for r in rows]

    def payload(self) -> dict:
        return {"title": self.title, "rows": self.records(), "notes": self.notes}


def write_table(
    out_dir: Path,
    name: str,
    table: Table,
    extra: dict | None = None,
    more: Sequence[Table] = (),
) -> list[Path]:
    """Write ``name.md``, ``name.csv`` and ``name.json`` under ``out_dir``; return the paths.

    ``more``: further tables (a breakdown of the same rows) printed after ``table`` in
    the Markdown and kept under ``"more"`` in the JSON; the CSV holds ``table`` alone."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    payload = table.payload()
    if more:
        payload["more"] = [t.payload() for t in more]
    payload.update(extra or {})
    files = {
        f"{name}.md": "\n".join(t.markdown() for t in (table, *more)),
        f"{name}.csv": table.csv(),
        f"{name}.json": json.dumps(payload, indent=2, sort_keys=True) + "\n",
    }
    paths = []
    for fname, text in files.items():
        path = out_dir / fname
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, path)
        paths.append(path)
    return paths


Point = float | tuple[float, float]
"""A plotted value: a mean, or (mean, error); NaN where the cell has no result."""


def sr_point(row: dict | None) -> tuple[float, float]:
    """(SR %, its standard error over episodes) of an eval row (``results.json``: ``sr``,
    ``sr_std``, ``episodes``); the error is NaN for one episode, both NaN for no row."""
    if not row or row.get("sr") is None:
        return math.nan, math.nan
    n = int(row.get("episodes") or 0)
    std = row.get("sr_std")
    err = std / math.sqrt(n) if n > 1 and std is not None else math.nan
    return float(row["sr"]), err


def _numeric(x: Sequence[object]) -> bool:
    return bool(x) and all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in x
    )


def plot_series(
    path: Path,
    title: str,
    x_label: str,
    y_label: str,
    x: Sequence[object],
    series: dict[str, Sequence[Point]],
    percent: bool = True,
    lines: dict[str, tuple[float, str]] | None = None,
) -> Path | None:
    """``series_figure`` written to the PNG ``path`` (a temporary name, then renamed);
    None, and no file, when no value is finite: nothing to draw."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = series_figure(title, x_label, y_label, x, series, percent, lines)
    if fig is None:
        return None
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    fig.savefig(tmp, format="png")
    plt.close(fig)
    os.replace(tmp, path)
    return path


def series_figure(
    title: str,
    x_label: str,
    y_label: str,
    x: Sequence[object],
    series: dict[str, Sequence[Point]],
    percent: bool = True,
    lines: dict[str, tuple[float, str]] | None = None,
):
    """A matplotlib figure of named series over shared x values, or None when no value is
    finite. ``lines``: label -> (y, matplotlib line style) of horizontal reference lines
    across the plot (the perception study's GT+random, dashed); NaN draws none.

    Categorical x (names): grouped bars, one group per x, one bar per series. Numeric x
    (numbers, e.g. noise ratios or loss weights): dots joined by lines at their values
    (a log axis when they span 20x or more). A point given as (mean, error) gets an
    error bar of +-error (``sr_point``: one standard error over episodes); a NaN mean
    draws nothing. ``percent``: the y axis is [0, 100]."""
    points = {
        k: [v if isinstance(v, tuple) else (v, math.nan) for v in vs] for k, vs in series.items()
    }
    if not any(math.isfinite(m) for vs in points.values() for m, _ in vs):
        return None
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4), dpi=120)
    if _numeric(x):
        _dots(ax, [float(v) for v in x], points)
    else:
        _bars(ax, [str(v) for v in x], points)
    for label, (y, style) in (lines or {}).items():
        if math.isfinite(y):
            ax.axhline(y, linestyle=style, color="0.3", linewidth=1, label=label)
    if percent:
        ax.set_ylim(0, 100)
    ax.set_xlabel(x_label)
    ax.set_ylabel(y_label)
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize="small")
    if any(math.isfinite(e) for vs in points.values() for _, e in vs):
        fig.text(0.01, 0.01, "error bars: ± 1 standard error over episodes", fontsize="x-small")
    fig.tight_layout()
    return fig


def _bars(ax, names: list[str], points: dict[str, list[tuple[float, float]]]) -> None:
    """Grouped bars: group i at x = i, its series side by side within 0.8 of the axis."""
    width = 0.8 / max(len(points), 1)
    for k, (label, vs) in enumerate(points.items()):
        kept = [(i, m, e) for i, (m, e) in enumerate(vs) if math.isfinite(m)]  # no bar: no result
        xs = [i - 0.4 + width * (k + 0.5) for i, _, _ in kept]
        ax.bar(xs, [m for _, m, _ in kept], width=width * 0.95, label=label,
               yerr=_errors(e for _, _, e in kept), capsize=3)  # fmt: skip
    tilt = len(names) > 4  # long policy names side by side would overlap
    ax.set_xticks(
        range(len(names)), names, rotation=20 if tilt else 0, ha="right" if tilt else "center"
    )


def _errors(errors) -> list[float] | None:
    """Error bar half-lengths (0 where unknown), or None when none is known (no bars)."""
    errs = list(errors)
    if not any(math.isfinite(e) for e in errs):
        return None
    return [e if math.isfinite(e) else 0.0 for e in errs]


def _dots(ax, xs: list[float], points: dict[str, list[tuple[float, float]]]) -> None:
    """Dots with error bars at their x values, joined by a thin line per series."""
    for label, vs in points.items():
        kept = [(x, m, e) for x, (m, e) in zip(xs, vs, strict=True) if math.isfinite(m)]
        ax.errorbar([x for x, _, _ in kept], [m for _, m, _ in kept], marker="o", capsize=3,
                    yerr=_errors(e for _, _, e in kept), linewidth=1, label=label)  # fmt: skip
    if min(xs) > 0 and max(xs) / min(xs) >= 20:
        ax.set_xscale("log")
    ax.set_xticks(xs, [f"{v:g}" for v in xs])
    ax.minorticks_off()


@dataclass(frozen=True)
class PaperResult:
    """One row of the paper's published closed-loop results.

    framework: the paper's name of the row; source: the table it comes from; sr:
    difficulty -> success rate (%), only the difficulties the paper gives; ld: the
    Levenshtein distance of Table 2 (its moderate column), when it gives one."""

    framework: str
    source: str
    sr: dict[str, float]
    ld: float | None = None


PAPER_RESULTS: dict[tuple[str, int], PaperResult] = {
    ("sph", 1): PaperResult("GT+SPH", "Table 2", {"moderate": 96.3}, ld=1.5),
    ("sph", 5): PaperResult("GT+SPH", "Table 2", {"moderate": 85.5}, ld=5.2),
    ("sph", 10): PaperResult("GT+SPH", "Table 2", {"moderate": 85.5}, ld=7.5),
    ("random", 1): PaperResult(
        "GT+random", "Table 3", {"easy": 75.50, "moderate": 75.58, "hard": 68.88}
    ),
    ("fit:sph", 1): PaperResult(
        "YOLOv11-seg+SPH", "Table 1 (LD: Table 2)",
        {"easy": 75.1, "moderate": 77.5, "hard": 76.4}, ld=3.6,
    ),
    ("fit:sph", 5): PaperResult("YOLO11-seg+SPH", "Table 2", {"moderate": 75.3}, ld=6.6),
    ("fit:sph", 10): PaperResult("YOLO11-seg+SPH", "Table 2", {"moderate": 70.6}, ld=9.3),
    ("ordermind-mini", 1): PaperResult(
        "OrderMind-Mini", "Table 1", {"easy": 94.2, "moderate": 89.6, "hard": 90.4}
    ),
    ("ordermind-full", 1): PaperResult(
        "OrderMind", "Table 1", {"easy": 96.5, "moderate": 95.3, "hard": 95.4}
    ),
    ("ordermind", 1): PaperResult("OrderMind", "Table 2", {"moderate": 89.6}, ld=1.7),
    ("ordermind", 5): PaperResult("OrderMind", "Table 2", {"moderate": 82.3}, ld=3.5),
    ("ordermind", 10): PaperResult("OrderMind", "Table 2", {"moderate": 80.5}, ld=4.7),
}  # fmt: skip
"""(``paper_key``, replanning interval) -> the paper's figures, from ordermind-paper.tex.

Table 1 (``tab:order_result``) gives no GT+SPH or GT+random row: GT+SPH's SR is Table
2's (its interval-1 SR, 96.3, is the moderate scene; the generalization table's GT+SPH
is another environment and is left out), GT+random's is Table 3's (``tab:noise``).
``fit:sph`` (masks -> fitted boxes -> SPH) is the paper's YOLO-seg+SPH. The vision model
is OrderMind-Mini or OrderMind by its ``size`` preset (Table 1); Table 2's "OrderMind"
row (``ordermind``: a vision model of unknown size; its interval-1 SR equals
OrderMind-Mini's moderate 89.6) is used where the size is not known. The paper has no
figure for a privileged OrderMind, GT+distance or GT+height."""


PAPER_GENERALISATION: dict[str, PaperResult] = {
    "sph": PaperResult("GT+SPH", "Table 10", {"easy": 89.5, "moderate": 86.8, "hard": 90.9}),
    "fit:sph": PaperResult(
        "YOLO11-seg+SPH", "Table 10", {"easy": 59.0, "moderate": 66.9, "hard": 69.0}
    ),
    "ordermind": PaperResult("Ours", "Table 10", {"easy": 85.3, "moderate": 83.2, "hard": 83.7}),
}  # fmt: skip
"""``paper_key`` -> the paper's SR in its generalisation scenes (``tab:generalization``: a
deep-sided tray, five new objects scaled by U(0.8, 1.2); replanning after every pick).
"ordermind" is its vision model ("Ours"); it has no GT+random or privileged-model row."""


def paper_key(policy: str, privileged: bool, size: str | None = None) -> str:
    """The ``PAPER_RESULTS`` key of a policy spec: a vision ``model:*`` is
    ``ordermind-<size>`` (``ordermind`` when ``size`` is None); other specs are their own."""
    if policy.partition(":")[0] == "model" and not privileged:
        return f"ordermind-{size}" if size else "ordermind"
    return policy


def paper_sr(key: str, interval: int, difficulty: str) -> float | None:
    """The paper's SR (%) for ``key`` at ``interval`` on ``difficulty``, None if it has none."""
    result = PAPER_RESULTS.get((key, interval))
    return result.sr.get(difficulty) if result else None


def failure_cells(row: dict | None) -> list[str]:
    """The "Why picks fail" cells (``closed_loop.report.FAILURE_COLUMNS``) of a
    ``ResultRow.to_json()`` dict; blanks for a row made before causes were recorded."""
    from labelkit.closed_loop.metrics import MetricSummary
    from labelkit.closed_loop.report import ERROR_FIELDS, FAILURE_COLUMNS
    from labelkit.closed_loop.report import failure_cells as cells_of

    if not row or "failures_per_episode" not in row:
        return [""] * len(FAILURE_COLUMNS)
    errors = {n: MetricSummary(_nan(row.get(n)), _nan(row.get(f"{n}_std"))) for n in ERROR_FIELDS}
    return cells_of(row["failures_per_episode"], errors)


def _nan(x: float | None) -> float:
    return math.nan if x is None else float(x)
