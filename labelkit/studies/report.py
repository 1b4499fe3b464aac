"""Study outputs: a table as Markdown, CSV and JSON, a PNG plot, and reusable cells.

A *cell* is one unit of a study's work (one trained model, one evaluated policy at one
interval) whose result is a small JSON object. ``cached_cell`` runs it once and keeps
``DIR/cells/<key>.json``; a rerun of the study reads the file instead. A cell's file is
written to a temporary name and renamed, so an interrupted cell is simply redone.
"""

from __future__ import annotations

import csv
import io
import json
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


@dataclass
class Table:
    """A study table: a title, column names, rows of cells, and notes printed under it.

    Cells are strings or numbers; floats are written with ``digits`` decimals in
    Markdown and CSV, and as numbers in JSON.
    """

    title: str
    columns: list[str]
    rows: list[list[object]]
    notes: list[str] = field(default_factory=list)
    digits: int = 1

    def _fmt(self, v: object) -> str:
        if isinstance(v, float):
            return f"{v:.{self.digits}f}"
        return "" if v is None else str(v)

    def markdown(self) -> str:
        head = "| " + " | ".join(self.columns) + " |"
        rule = "|" + "|".join("---" for _ in self.columns) + "|"
        body = ["| " + " | ".join(self._fmt(v) for v in r) + " |" for r in self.rows]
        notes = [f"\n{n}" for n in self.notes]
        return "\n".join([f"## {self.title}", "", head, rule, *body, *notes]) + "\n"

    def csv(self) -> str:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(self.columns)
        w.writerows([[self._fmt(v) for v in r] for r in self.rows])
        return buf.getvalue()

    def records(self) -> list[dict]:
        return [dict(zip(self.columns, r, strict=True)) for r in self.rows]


def write_table(out_dir: Path, name: str, table: Table, extra: dict | None = None) -> list[Path]:
    """Write ``name.md``, ``name.csv`` and ``name.json`` under ``out_dir``; return the paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    payload = {"title": table.title, "rows": table.records(), "notes": table.notes}
    payload.update(extra or {})
    files = {
        f"{name}.md": table.markdown(),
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


def plot_series(
    path: Path,
    title: str,
    x_label: str,
    y_label: str,
    x: Sequence[object],
    series: dict[str, Sequence[float]],
) -> Path:
    """A line plot of several named series over shared x values (categorical if not numeric)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    xs = list(range(len(x)))
    for label, ys in series.items():
        ax.plot(xs, list(ys), marker="o", label=label)
    ax.set_xticks(xs, [str(v) for v in x])
    ax.set_xlabel(x_label)
    ax.set_ylabel(y_label)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
