"""The dataset card's histogram figures: objects per sample and label agreement.

Drawn on matplotlib's Agg canvas when matplotlib imports, else with cv2, at a fixed size
and DPI, so the same counts give byte-identical PNGs.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import cv2
import numpy as np

FIGURE_DIR = "figures"
EXAMPLE_FIGURE = "example_order.png"
OBJECTS_FIGURE = "objects_per_sample.png"
AGREEMENT_FIGURE = "label_agreement.png"
PREVIEW_FIGURE = "depth_instances_preview.png"
"""File names of the card's figures, under ``FIGURE_DIR`` beside the card."""

FIGURE_BACKENDS = ("auto", "matplotlib", "cv2")

AGREEMENT_BINS = 40
"""Histogram bins over Kendall tau in [-1, 1]."""

FIGURE_SIZE_PX = (800, 450)
"""Width, height of the histogram PNGs."""

FIGURE_DPI = 100


@dataclass(frozen=True)
class Histogram:
    """counts: (B,) int64; edges: (B + 1,) float64 bin edges."""

    counts: np.ndarray
    edges: np.ndarray
    title: str
    xlabel: str


def objects_histogram(objects_per_sample: np.ndarray) -> Histogram:
    """One bin per object count, from the fewest to the most objects per sample."""
    values = np.asarray(objects_per_sample, dtype=np.int64)
    lo, hi = (int(values.min()), int(values.max())) if values.size else (0, 0)
    edges = np.arange(lo, hi + 2, dtype=np.float64) - 0.5
    counts, _ = np.histogram(values, bins=edges)
    return Histogram(counts.astype(np.int64), edges, "Objects per sample", "objects")


def agreement_histogram(agreement: np.ndarray) -> Histogram:
    """``AGREEMENT_BINS`` bins over Kendall tau in [-1, 1]; nan values left out."""
    values = np.asarray(agreement, dtype=np.float64)
    edges = np.linspace(-1.0, 1.0, AGREEMENT_BINS + 1)
    counts, _ = np.histogram(values[np.isfinite(values)], bins=edges)
    return Histogram(
        counts.astype(np.int64), edges, "Label agreement", "Kendall tau to the consensus"
    )


def _matplotlib_png(hist: Histogram) -> bytes:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(FIGURE_SIZE_PX[0] / FIGURE_DPI, FIGURE_SIZE_PX[1] / FIGURE_DPI))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    widths = np.diff(hist.edges)
    ax.bar(hist.edges[:-1], hist.counts, width=widths, align="edge", color="#4c72b0")
    ax.set_title(hist.title)
    ax.set_xlabel(hist.xlabel)
    ax.set_ylabel("samples")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=FIGURE_DPI, metadata={"Software": None})
    return buf.getvalue()


def _cv2_png(hist: Histogram) -> bytes:
    """A plain bar chart drawn with cv2 (white background, axis labels)."""
    width, height = FIGURE_SIZE_PX
    left, right, top, bottom = 70, 20, 40, 60
    canvas = np.full((height, width, 3), 255, dtype=np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    dark = (40, 40, 40)
    cv2.putText(canvas, hist.title, (left, 28), font, 0.7, dark, 2, cv2.LINE_AA)
    x0, x1, y0, y1 = left, width - right, height - bottom, top
    cv2.line(canvas, (x0, y0), (x1, y0), dark, 1)
    cv2.line(canvas, (x0, y0), (x0, y1), dark, 1)
    peak = max(int(hist.counts.max()) if hist.counts.size else 0, 1)
    span = hist.edges[-1] - hist.edges[0] or 1.0

    def px(x: float) -> int:
        return int(round(x0 + (x - hist.edges[0]) / span * (x1 - x0)))

    for count, lo, hi in zip(hist.counts, hist.edges[:-1], hist.edges[1:], strict=True):
        top_px = int(round(y0 - count / peak * (y0 - y1)))
        cv2.rectangle(canvas, (px(lo), top_px), (max(px(hi) - 1, px(lo)), y0), (176, 114, 76), -1)
    for x in (hist.edges[0], hist.edges[-1]):
        cv2.putText(canvas, f"{x:g}", (px(x) - 10, y0 + 20), font, 0.45, dark, 1, cv2.LINE_AA)
    cv2.putText(canvas, str(peak), (8, y1 + 5), font, 0.45, dark, 1, cv2.LINE_AA)
    cv2.putText(canvas, hist.xlabel, (left, height - 15), font, 0.5, dark, 1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", canvas)
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def resolve_backend(backend: str) -> str:
    if backend not in FIGURE_BACKENDS:
        raise ValueError(f"figure_backend must be one of {FIGURE_BACKENDS}, got {backend!r}")
    if backend != "auto":
        return backend
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return "cv2"
    return "matplotlib"


def histogram_png(hist: Histogram, backend: str = "auto") -> bytes:
    """PNG bytes of a histogram with matplotlib (Agg) or cv2."""
    if resolve_backend(backend) == "matplotlib":
        return _matplotlib_png(hist)
    return _cv2_png(hist)
