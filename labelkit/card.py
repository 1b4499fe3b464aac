"""The benchmark's dataset card: ``README.md`` plus PNG figures, written by ``aggregate``.

The export stage fills a ``CardStats`` (``CardStatsBuilder`` accumulates it one sample at
a time, so nothing holds the dataset in memory) and calls ``write_card``. The card says
what the benchmark is, its counts per split and difficulty, object and category counts,
the labellers and prompt versions, label agreement statistics (overall and by
labeller), the physics audit when a physics labeller ran, and how to load the data
(pyarrow.dataset, labelkit's readers and torch Dataset, Hugging Face ``datasets``,
DuckDB). Its YAML front matter lists the Parquet files per split in the Hugging Face
``configs`` form, so ``datasets.load_dataset(BENCHMARK_DIR)`` finds them, and declares
every column in ``dataset_info`` (``schemas.hf``), with ``rgb``, ``depth`` and
``instances`` as ``Image()`` features so that ``datasets`` and the hub viewer show them
as pictures (16-bit depth and instance PNGs decode to PIL mode ``I;16``, values exact).

Figures go to ``figures/``: the histogram of objects per sample and of label agreement
(matplotlib's Agg canvas when matplotlib imports, else drawn with cv2) and, when given,
an example sample with its pick order drawn (``labelkit.draw.render_order_png``). The
agreement by labeller and the physics audit (``labelkit.audit``) are also written as
``label_audit.json`` beside the card, which ``labelkit info`` reads. The same stats give
byte-identical files (no dates or library versions are written).

The pieces: ``card_header`` (the YAML header, hub card data), ``card_sections`` (the
body sections from the stats), ``card_usage`` (loading, limitations, citation),
``card_stats`` and ``card_figures``; this module renders and writes the card.
"""

from __future__ import annotations

from pathlib import Path

from labelkit.audit import AUDIT_FILE, audit_json_text
from labelkit.card_figures import (  # noqa: F401  (figure names are part of the card's API)
    AGREEMENT_FIGURE,
    EXAMPLE_FIGURE,
    FIGURE_DIR,
    FIGURE_SIZE_PX,
    OBJECTS_FIGURE,
    PREVIEW_FIGURE,
    Histogram,
    agreement_histogram,
    histogram_png,
    objects_histogram,
    resolve_backend,
)
from labelkit.card_header import front_matter
from labelkit.card_sections import (
    counts_section,
    intro_section,
    labels_section,
    objects_section,
    reach_section,
)
from labelkit.card_stats import CardStats, CardStatsBuilder  # noqa: F401  (re-exported)
from labelkit.card_usage import limitations_section, loading_section

CARD_NAME = "README.md"


def render_card(
    stats: CardStats, has_example: bool, has_previews: bool = False, out_dir: Path | str = "."
) -> str:
    """The card's Markdown text (``out_dir``: the benchmark folder, for the split sizes)."""
    lines = front_matter(stats, out_dir) + intro_section(stats)
    if has_example:
        lines += [
            f"![a sample with its pick order drawn]({FIGURE_DIR}/{EXAMPLE_FIGURE})",
            "",
            "Numbers are the consensus pick order (1 = first); arrows go from each pick",
            "to the next; colour runs from green (early) to red (late).",
            "",
        ]
    if has_previews:
        lines += [
            f"![depth and instances of that sample, colourised]({FIGURE_DIR}/{PREVIEW_FIGURE})",
            "",
            "`depth` and `instances` are 16-bit PNGs (depth in units of `depth_scale` metres,",
            "instances as object ids), which image viewers, the hub's included, show almost",
            "black. The picture above colourises them for one sample (depth: near is bright;",
            "instances: one colour per id); the columns themselves keep the exact values.",
            "",
        ]
    lines += counts_section(stats) + objects_section(stats) + reach_section(stats)
    lines += labels_section(stats) + loading_section(stats) + limitations_section(stats)
    return "\n".join(lines)


def write_card(
    out_dir: Path | str,
    stats: CardStats,
    example_png: bytes | None = None,
    figure_backend: str = "auto",
    preview_png: bytes | None = None,
) -> Path:
    """Write ``README.md`` and ``figures/*.png`` into ``out_dir``; returns the card path.

    example_png: PNG bytes of a sample with its order drawn (``render_order_png``), or
    None to leave the example out. preview_png: that sample's depth and instances,
    colourised (``labelkit.draw.render_preview_png``), or None. figure_backend: ``auto``
    (matplotlib if importable, else cv2), ``matplotlib`` or ``cv2``.

    All or nothing: every file is written under a temporary name first, and only when
    all are complete are they renamed, the card last. A failed write (a full disk)
    removes the temporary files and leaves the previous card and figures as they were
    (``UsageError``, exit 2); the same command then writes the same bytes.
    """
    out = Path(out_dir)
    figures = out / FIGURE_DIR
    backend = resolve_backend(figure_backend)
    files = [
        (
            figures / OBJECTS_FIGURE,
            histogram_png(objects_histogram(stats.objects_per_sample), backend),
        ),
        (figures / AGREEMENT_FIGURE, histogram_png(agreement_histogram(stats.agreement), backend)),
    ]
    if example_png is not None:
        files.append((figures / EXAMPLE_FIGURE, example_png))
    if preview_png is not None:
        files.append((figures / PREVIEW_FIGURE, preview_png))
    if stats.label_audit is not None:
        files.append((out / AUDIT_FILE, audit_json_text(stats.label_audit).encode("utf-8")))
    card = out / CARD_NAME
    text = render_card(stats, example_png is not None, preview_png is not None, out)
    files.append((card, text.encode("utf-8")))
    _write_all(files, out)
    return card


def _write_all(files: list[tuple[Path, bytes]], out: Path) -> None:
    """Write every (path, bytes) under ``path.tmp``, then rename them in order; on an
    ``OSError`` nothing is renamed and the temporary files are removed."""
    from labelkit.errors import UsageError

    tmps = [path.with_name(path.name + ".tmp") for path, _ in files]
    try:
        for (path, data), tmp in zip(files, tmps, strict=True):
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
    except OSError as e:
        for tmp in tmps:
            tmp.unlink(missing_ok=True)
        raise UsageError(
            f"{out}: the dataset card could not be written ({e.strerror or e}); the previous "
            "card is unchanged: free space and rerun the same command to finish it"
        ) from None
    for (path, _), tmp in zip(files, tmps, strict=True):
        tmp.replace(path)
