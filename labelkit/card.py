"""The benchmark's dataset card: ``README.md`` plus PNG figures, written by ``aggregate``.

The export stage fills a ``CardStats`` (``CardStatsBuilder`` accumulates it one sample at
a time, so nothing holds the dataset in memory) and calls ``write_card``. The card says
what the benchmark is, its counts per split and difficulty, object and category counts,
the labellers and prompt versions, label agreement statistics and how to load the data
(pyarrow.dataset, labelkit's readers and torch Dataset, Hugging Face ``datasets``,
DuckDB). Its YAML front matter lists the Parquet files per split in the Hugging Face
``configs`` form, so ``datasets.load_dataset(BENCHMARK_DIR)`` finds them, and declares
every column in ``dataset_info`` (``schemas.hf``), with ``rgb``, ``depth`` and
``instances`` as ``Image()`` features so that ``datasets`` and the hub viewer show them
as pictures (16-bit depth and instance PNGs decode to PIL mode ``I;16``, values exact).

Figures go to ``figures/``: the histogram of objects per sample and of label agreement
(matplotlib's Agg canvas when matplotlib imports, else drawn with cv2) and, when given,
an example sample with its pick order drawn (``labelkit.draw.render_order_png``). The
same stats give byte-identical files (no dates or library versions are written).
"""

from __future__ import annotations

import io
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from schemas.arrow import SAMPLE_SCHEMA
from schemas.hf import features_yaml
from schemas.records import DIFFICULTIES, SPLITS, Label

CARD_NAME = "README.md"
FIGURE_DIR = "figures"
EXAMPLE_FIGURE = "example_order.png"
OBJECTS_FIGURE = "objects_per_sample.png"
AGREEMENT_FIGURE = "label_agreement.png"
FIGURE_BACKENDS = ("auto", "matplotlib", "cv2")

AGREEMENT_BINS = 40
"""Histogram bins over Kendall tau in [-1, 1]."""

FIGURE_SIZE_PX = (800, 450)
"""Width, height of the histogram PNGs."""

FIGURE_DPI = 100

TORCH_LOADER = ("schemas.torch_dataset", "BenchmarkDataset", "StreamingBenchmark")
"""Module, map-style and iterable Dataset classes named in the card's loading section."""

BENCHMARK_NAME = "Manipulation Ordering Benchmark"


@dataclass
class CardStats:
    """What the card reports; the export stage fills it.

    counts: ``"split/difficulty"`` -> samples exported.
    objects_per_sample: (S,) int64 objects in each exported sample.
    agreement: (S,) float64 label agreement (mean Kendall tau to the consensus) per
        sample, nan where undefined; aligned with ``objects_per_sample``.
    category_counts: category -> objects over all samples.
    labelers / prompt_versions: one entry per labeller (free text, e.g. ``provider
        (model)``) and per prompt version used.
    scenes_per_split: split -> scenes. flagged / excluded: samples flagged for low
        agreement (kept) and left out. labels_total / labels_invalid: label counts.
    data_globs: split -> glob of its Parquet files relative to the benchmark folder, for
        the Hugging Face ``configs`` block; when empty, ``split_glob`` is filled in for
        every split in ``counts``.
    """

    counts: dict[str, int]
    objects_per_sample: np.ndarray
    agreement: np.ndarray
    category_counts: dict[str, int]
    labelers: list[str]
    prompt_versions: list[str]
    schema_version: str
    config_hash: str = ""
    scenes_per_split: dict[str, int] = field(default_factory=dict)
    flagged: int = 0
    excluded: int = 0
    no_valid_label: int = 0
    labels_total: int = 0
    labels_invalid: int = 0
    sources: dict[str, int] = field(default_factory=dict)
    data_globs: dict[str, str] = field(default_factory=dict)
    split_glob: str = "data/{split}/**/*.parquet"
    default_glob: str = "data/**/*.parquet"
    package_version: str = ""

    def __post_init__(self) -> None:
        self.objects_per_sample = np.asarray(self.objects_per_sample, dtype=np.int64).reshape(-1)
        self.agreement = np.asarray(self.agreement, dtype=np.float64).reshape(-1)
        self.schema_version = str(self.schema_version)
        for key, value in self.counts.items():
            if key.count("/") != 1 or value < 0:
                raise ValueError(
                    f"counts: keys are 'split/difficulty' with counts >= 0, got {key!r}"
                )
        total = self.num_samples
        if self.objects_per_sample.size != total:
            raise ValueError(
                f"objects_per_sample has {self.objects_per_sample.size} entries, "
                f"counts total {total}"
            )
        if self.agreement.size != total:
            raise ValueError(f"agreement has {self.agreement.size} entries, counts total {total}")
        if not 0 <= self.labels_invalid <= max(self.labels_total, 0):
            raise ValueError("labels_invalid must lie in [0, labels_total]")
        if not self.data_globs:
            self.data_globs = {s: self.split_glob.format(split=s) for s in self.samples}
        for split, glob in self.data_globs.items():
            if glob.startswith("/") or ".." in Path(glob).parts:
                raise ValueError(f"data_globs[{split!r}] must be relative to the benchmark dir")

    @property
    def samples(self) -> dict[str, dict[str, int]]:
        """split -> difficulty -> samples (``counts`` unfolded)."""
        out: dict[str, dict[str, int]] = {}
        for key, value in self.counts.items():
            split, difficulty = key.split("/")
            out.setdefault(split, {})[difficulty] = value
        return out

    @property
    def num_samples(self) -> int:
        return sum(self.counts.values())

    @property
    def num_scenes(self) -> int:
        return sum(self.scenes_per_split.values())


@dataclass
class CardStatsBuilder:
    """Accumulates ``CardStats`` one exported sample at a time."""

    counts: dict[str, int] = field(default_factory=dict)
    scene_ids: dict[str, set[str]] = field(default_factory=dict)
    objects: list[int] = field(default_factory=list)
    agreement: list[float] = field(default_factory=list)
    categories: dict[str, int] = field(default_factory=dict)
    labelers: set[str] = field(default_factory=set)
    prompt_versions: set[str] = field(default_factory=set)
    sources: dict[str, int] = field(default_factory=dict)
    labels_total: int = 0
    labels_invalid: int = 0
    flagged: int = 0
    excluded: int = 0

    def add(
        self,
        split: str,
        difficulty: str,
        scene_id: str,
        source: str,
        categories: Iterable[str],
        labels: Sequence[Label],
        agreement: float,
        flagged: bool = False,
    ) -> None:
        """Count one exported sample (its objects' categories, its labels)."""
        key = f"{split}/{difficulty}"
        self.counts[key] = self.counts.get(key, 0) + 1
        self.scene_ids.setdefault(split, set()).add(scene_id)
        cats = list(categories)
        self.objects.append(len(cats))
        for c in cats:
            self.categories[c] = self.categories.get(c, 0) + 1
        self.agreement.append(float(agreement))
        self.sources[source] = self.sources.get(source, 0) + 1
        for lab in labels:
            self.labelers.add(f"{lab.labeler} ({lab.model})" if lab.model else lab.labeler)
            self.prompt_versions.add(lab.prompt_version)
        self.labels_total += len(labels)
        self.labels_invalid += sum(1 for lab in labels if not lab.valid)
        self.flagged += bool(flagged)

    def add_excluded(self, count: int = 1) -> None:
        """Count samples left out for low agreement."""
        self.excluded += count

    def finish(
        self,
        schema_version: str,
        config_hash: str,
        data_globs: dict[str, str] | None = None,
        package_version: str = "",
    ) -> CardStats:
        return CardStats(
            counts=dict(sorted(self.counts.items())),
            scenes_per_split={s: len(v) for s, v in sorted(self.scene_ids.items())},
            objects_per_sample=np.asarray(self.objects, dtype=np.int64),
            agreement=np.asarray(self.agreement, dtype=np.float64),
            category_counts=dict(sorted(self.categories.items())),
            labelers=sorted(self.labelers),
            prompt_versions=sorted(self.prompt_versions),
            schema_version=schema_version,
            config_hash=config_hash,
            labels_total=self.labels_total,
            labels_invalid=self.labels_invalid,
            flagged=self.flagged,
            excluded=self.excluded,
            sources=dict(sorted(self.sources.items())),
            data_globs=data_globs or {},
            package_version=package_version,
        )


# --------------------------------------------------------------------------- figures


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


def _resolve_backend(backend: str) -> str:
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
    if _resolve_backend(backend) == "matplotlib":
        return _matplotlib_png(hist)
    return _cv2_png(hist)


# --------------------------------------------------------------------------- text


def _fmt(x: float) -> str:
    return "n/a" if math.isnan(x) else f"{x:.3f}"


def _ordered_keys(keys: Iterable[str], canonical: Sequence[str]) -> list[str]:
    keys = set(keys)
    return [k for k in canonical if k in keys] + sorted(keys - set(canonical))


def _count_table(counts: dict[str, dict[str, int]], what: str) -> list[str]:
    splits = _ordered_keys(counts, SPLITS)
    diffs = _ordered_keys({d for by in counts.values() for d in by}, DIFFICULTIES)
    lines = [
        f"| {what} | " + " | ".join(diffs) + " | total |",
        "|---" * (len(diffs) + 2) + "|",
    ]
    for split in splits:
        row = [counts[split].get(d, 0) for d in diffs]
        lines.append(f"| {split} | " + " | ".join(str(v) for v in row) + f" | {sum(row)} |")
    col = [sum(counts[s].get(d, 0) for s in splits) for d in diffs]
    lines.append("| total | " + " | ".join(str(v) for v in col) + f" | {sum(col)} |")
    return lines


def _front_matter(stats: CardStats) -> list[str]:
    lines = ["---", f"pretty_name: {BENCHMARK_NAME}", "tags:", "- robotics", "- manipulation"]
    if stats.data_globs:
        lines += ["configs:", "- config_name: default", "  data_files:"]
        for split in _ordered_keys(stats.data_globs, SPLITS):
            lines += [f"  - split: {split}", f'    path: "{stats.data_globs[split]}"']
    lines += features_yaml(SAMPLE_SCHEMA)
    return lines + ["---", ""]


def _intro(stats: CardStats) -> list[str]:
    return [
        f"# {BENCHMARK_NAME}",
        "",
        "Cluttered tabletop scenes seen by a top-down RGB-D camera, each object with its",
        "3D box, attributes and spatial priors, and the order in which a suction robot",
        "should pick the objects (the OrderMind paper's benchmark). Several vision-language",
        "model rankings per sample are fused with a Plackett-Luce model into the consensus",
        "`order` (first pick first) with a log-strength score per object (`order_scores`).",
        "A scene yields several samples: the full scene (step 0) and the states after each",
        "pick. The train/val split is made by scene, so no state of a validation scene is",
        "in training.",
        "",
        f"- samples: **{stats.num_samples}**"
        + (f" from **{stats.num_scenes}** scenes" if stats.scenes_per_split else ""),
        "- sources: " + (", ".join(f"{k} {v}" for k, v in stats.sources.items()) or "n/a"),
        f"- schema version: `{stats.schema_version}`; config hash: `{stats.config_hash}`"
        + (f"; labelkit {stats.package_version}" if stats.package_version else ""),
        "",
    ]


def _counts_section(stats: CardStats) -> list[str]:
    lines = ["## Samples per split and difficulty", ""] + _count_table(stats.samples, "split")
    if stats.scenes_per_split:
        splits = _ordered_keys(stats.scenes_per_split, SPLITS)
        lines += [
            "",
            "Scenes per split: "
            + ", ".join(f"{s} {stats.scenes_per_split[s]}" for s in splits)
            + ".",
        ]
    return lines + [""]


def _objects_section(stats: CardStats) -> list[str]:
    per = stats.objects_per_sample
    total = int(per.sum())
    lines = ["## Objects", ""]
    if per.size:
        lines.append(
            f"{total} object instances; per sample: mean {per.mean():.2f}, median "
            f"{float(np.median(per)):g}, min {int(per.min())}, max {int(per.max())}."
        )
    lines += ["", "| category | objects | share |", "|---|---|---|"]
    cat_total = sum(stats.category_counts.values()) or 1
    for cat, count in sorted(stats.category_counts.items(), key=lambda kv: (-kv[1], kv[0])):
        lines.append(f"| {cat} | {count} | {count / cat_total:.1%} |")
    lines += ["", f"![objects per sample]({FIGURE_DIR}/{OBJECTS_FIGURE})", ""]
    return lines


def agreement_summary(agreement: np.ndarray) -> dict[str, float]:
    """mean, median, p10, p90 of the finite agreement values, and how many are finite."""
    finite = agreement[np.isfinite(agreement)]
    if not finite.size:
        nan = float("nan")
        return {"mean": nan, "median": nan, "p10": nan, "p90": nan, "defined": 0.0}
    return {
        "mean": float(finite.mean()),
        "median": float(np.median(finite)),
        "p10": float(np.percentile(finite, 10)),
        "p90": float(np.percentile(finite, 90)),
        "defined": float(finite.size),
    }


def _labels_section(stats: CardStats) -> list[str]:
    summary = agreement_summary(stats.agreement)
    invalid = stats.labels_invalid / stats.labels_total if stats.labels_total else 0.0
    return [
        "## Labels",
        "",
        "- labellers: " + (", ".join(f"`{x}`" for x in stats.labelers) or "none"),
        "- prompt versions: " + (", ".join(f"`{x}`" for x in stats.prompt_versions) or "none"),
        (
            f"- labels: {stats.labels_total}, invalid: {stats.labels_invalid} ({invalid:.1%})"
            if stats.labels_total
            else "- labels: not counted"
        ),
        f"- label agreement (mean Kendall tau of each label to the consensus) over "
        f"{int(summary['defined'])} samples: mean {_fmt(summary['mean'])}, median "
        f"{_fmt(summary['median'])}, p10 {_fmt(summary['p10'])}, p90 {_fmt(summary['p90'])}",
        f"- samples flagged for low agreement (kept, `label_agreement` tells): {stats.flagged}",
        f"- samples excluded for low agreement (not in the files): {stats.excluded}",
        f"- samples excluded for having no valid label (not in the files): {stats.no_valid_label}",
        "",
        f"![label agreement]({FIGURE_DIR}/{AGREEMENT_FIGURE})",
        "",
    ]


def _loading_section(stats: CardStats) -> list[str]:
    module, map_style, iterable = TORCH_LOADER
    glob = stats.default_glob
    hf_split = next(iter(_ordered_keys(stats.data_globs, SPLITS)), "train")
    return [
        "## Loading",
        "",
        "Paths are relative to this folder. pyarrow (non-image columns, filtered):",
        "",
        "```python",
        "import pyarrow.dataset as ds",
        f'data = ds.dataset("{glob.split("/")[0]}", format="parquet")',
        'val = data.to_table(columns=["sample_id", "order", "label_agreement"],',
        '                    filter=ds.field("split") == "val")',
        "```",
        "",
        "labelkit's readers (decoded images) and torch Dataset (lazy decoding, sharded",
        "across DataLoader workers):",
        "",
        "```python",
        "from schemas.io import iter_samples",
        f"from {module} import {map_style}, {iterable}",
        'sample = next(iter_samples("."))  # a decoded Sample: rgb, depth, instances, order',
        f'train = {map_style}("data/train")  # or {iterable}("data/train") to stream',
        "```",
        "",
        "For training, `labelkit cache . --scale 0.5 --out CACHE` writes the images decoded",
        f"and resized (memory-mapped lz4 Arrow files); `{map_style}(CACHE)` reads them with",
        "no PNG decoding, several times faster.",
        "",
        "Hugging Face `datasets` (the splits come from this card's `configs` block; `rgb`,",
        "`depth` and `instances` are `Image()` features, decoded to PIL images; depth is",
        "16-bit, metres = value * `depth_scale`):",
        "",
        "```python",
        "import numpy as np",
        "from datasets import load_dataset",
        'bench = load_dataset("path/to/this/folder")',
        f'row = bench["{hf_split}"][0]',
        'rgb = row["rgb"]  # PIL RGB image, width x height',
        'depth_m = np.asarray(row["depth"], dtype=np.float32) * row["depth_scale"]',
        "```",
        "",
        "DuckDB (or pandas / polars on the same files):",
        "",
        "```sql",
        "SELECT difficulty, count(*), avg(label_agreement)",
        f"FROM read_parquet('{glob}') GROUP BY difficulty;",
        "```",
        "",
    ]


def render_card(stats: CardStats, has_example: bool) -> str:
    """The card's Markdown text."""
    lines = _front_matter(stats) + _intro(stats)
    if has_example:
        lines += [
            f"![a sample with its pick order drawn]({FIGURE_DIR}/{EXAMPLE_FIGURE})",
            "",
            "Numbers are the consensus pick order (1 = first); arrows go from each pick",
            "to the next; colour runs from green (early) to red (late).",
            "",
        ]
    lines += _counts_section(stats) + _objects_section(stats) + _labels_section(stats)
    lines += _loading_section(stats)
    return "\n".join(lines)


def write_card(
    out_dir: Path | str,
    stats: CardStats,
    example_png: bytes | None = None,
    figure_backend: str = "auto",
) -> Path:
    """Write ``README.md`` and ``figures/*.png`` into ``out_dir``; returns the card path.

    example_png: PNG bytes of a sample with its order drawn (``render_order_png``), or
    None to leave the example out. figure_backend: ``auto`` (matplotlib if importable,
    else cv2), ``matplotlib`` or ``cv2``.
    """
    out = Path(out_dir)
    figures = out / FIGURE_DIR
    figures.mkdir(parents=True, exist_ok=True)
    backend = _resolve_backend(figure_backend)
    _write_bytes(
        figures / OBJECTS_FIGURE,
        histogram_png(objects_histogram(stats.objects_per_sample), backend),
    )
    _write_bytes(
        figures / AGREEMENT_FIGURE, histogram_png(agreement_histogram(stats.agreement), backend)
    )
    if example_png is not None:
        _write_bytes(figures / EXAMPLE_FIGURE, example_png)
    card = out / CARD_NAME
    _write_bytes(card, render_card(stats, example_png is not None).encode("utf-8"))
    return card


def _write_bytes(path: Path, data: bytes) -> None:
    """Write to a temporary name, then rename (no half-written file is left)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(path)
