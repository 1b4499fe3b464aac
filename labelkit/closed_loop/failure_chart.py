"""``failures.png``: why picks fail, as horizontal stacked bars.

One panel per difficulty (in the order the rows first name them), one bar per policy in
the paper's Table 1 layout (``report.paper_layout``), its segments the failed attempts
per episode of each cause group (``report.CAUSE_GROUPS``, then ``other``).
"""

from __future__ import annotations

import os
from pathlib import Path

from labelkit.closed_loop.report import (
    CAUSE_GROUP_NAMES,
    ResultRow,
    group_totals,
    paper_layout,
)

GROUP_COLOURS = {
    "seal": "#4477aa",
    "grip": "#66ccee",
    "aim": "#228833",
    "ordering": "#ccbb44",
    "refusal": "#ee6677",
    "other": "#bbbbbb",
}
"""Cause group -> bar colour (Paul Tol's colour-blind-safe bright scheme)."""

BAR_HEIGHT_IN = 0.35
"""Figure height (inches) per bar of a panel, so long policy lists stay readable."""

LABEL_CHARS = 36
"""Longest policy label; a longer spec (a checkpoint path) keeps its end, after '…'."""

CHAR_WIDTH_IN = 0.075
"""Inches per label character at the tick font size, added to each panel's width."""


def write_failure_chart(path: str | Path, rows: list[ResultRow]) -> Path:
    """Draw ``rows``' failed attempts per episode by cause group into the PNG ``path``,
    written to a temporary name and renamed; return the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = failure_figure(rows)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    fig.savefig(tmp, format="png", bbox_inches="tight")  # the legend may be wider than the panels
    plt.close(fig)
    os.replace(tmp, path)
    return path


def failure_figure(rows: list[ResultRow]):
    """The matplotlib figure of ``write_failure_chart``: a panel per difficulty, its x axis
    from 0 (counts), "no failed attempts" written in a panel without any."""
    import matplotlib.pyplot as plt

    laid_out = paper_layout(rows)
    difficulties = list(dict.fromkeys(r.difficulty for r in laid_out))
    panels = [[r for r in laid_out if r.difficulty == d] for d in difficulties]
    bars = max((len(p) for p in panels), default=1)
    longest = max((len(_label(r)) for r in laid_out), default=0)
    n = max(len(panels), 1)
    size = (n * (4.0 + CHAR_WIDTH_IN * longest), 1.4 + BAR_HEIGHT_IN * bars)
    fig, axes = plt.subplots(1, n, figsize=size, dpi=120, squeeze=False)
    for ax, difficulty, members in zip(axes[0], difficulties, panels, strict=False):
        _panel(ax, difficulty, members)
    handles = [plt.Rectangle((0, 0), 1, 1, color=GROUP_COLOURS[g]) for g in CAUSE_GROUP_NAMES]
    fig.legend(handles, CAUSE_GROUP_NAMES, loc="lower center", ncol=len(CAUSE_GROUP_NAMES),
               frameon=False)  # fmt: skip
    fig.suptitle("Why picks fail: failed attempts per episode by cause")
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    return fig


def _panel(ax, difficulty: str, rows: list[ResultRow]) -> None:
    labels = [_label(r) for r in rows]
    ys = list(range(len(rows)))
    left = [0.0] * len(rows)
    totals = [group_totals(r.failures_per_episode) for r in rows]
    for g in CAUSE_GROUP_NAMES:
        widths = [t[g] for t in totals]
        ax.barh(ys, widths, left=left, color=GROUP_COLOURS[g], height=0.7)
        left = [a + b for a, b in zip(left, widths, strict=True)]
    ax.set_yticks(ys, labels)
    ax.invert_yaxis()  # the table's first row on top
    peak = max((sum(t.values()) for t in totals), default=0.0)
    ax.set_xlim(0, peak * 1.05 if peak > 0 else 1.0)  # counts: no negative side
    if peak == 0:
        ax.text(0.5, 0.5, "no failed attempts", transform=ax.transAxes, ha="center", va="center")
    ax.set_xlabel("failed attempts per episode")
    ax.set_title(difficulty)
    ax.grid(axis="x", alpha=0.3)


def _label(row: ResultRow) -> str:
    """``Framework (spec)``, the spec cut to its last characters to fit ``LABEL_CHARS``."""
    if row.framework == row.policy:
        return _tail(row.policy, LABEL_CHARS)
    room = max(LABEL_CHARS - len(row.framework) - 3, 8)
    return f"{row.framework} ({_tail(row.policy, room)})"


def _tail(text: str, chars: int) -> str:
    return text if len(text) <= chars else "…" + text[-(chars - 1) :]
