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
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from labelkit.audit import AUDIT_FILE, agreement_table, audit_json_text, audit_summary, audit_table
from labelkit.card_figures import (  # noqa: F401  (figure names are part of the card's API)
    FIGURE_SIZE_PX,
    Histogram,
    agreement_histogram,
    histogram_png,
    objects_histogram,
    resolve_backend,
)
from labelkit.card_stats import CardStats, CardStatsBuilder  # noqa: F401  (re-exported)
from schemas.arrow import SAMPLE_SCHEMA
from schemas.hf import features_yaml
from schemas.records import DIFFICULTIES, SPLITS

CARD_NAME = "README.md"
FIGURE_DIR = "figures"
EXAMPLE_FIGURE = "example_order.png"
OBJECTS_FIGURE = "objects_per_sample.png"
AGREEMENT_FIGURE = "label_agreement.png"

TORCH_LOADER = ("schemas.torch_dataset", "BenchmarkDataset", "StreamingBenchmark")
"""Module, map-style and iterable Dataset classes named in the card's loading section."""

BENCHMARK_NAME = "Manipulation Ordering Benchmark"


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
        *_rollout_pick_lines(stats.rollout_pick),
        "",
    ]


def _rollout_pick_lines(settings: dict) -> list[str]:
    """The header's line on the generator's pick rollout (none for a teleport rollout)."""
    if not settings:
        return []
    flat = {k: v for k, v in settings.items() if not isinstance(v, dict)}
    flat.update(
        {f"{k}.{n}": w for k, v in settings.items() if isinstance(v, dict) for n, w in v.items()}
    )
    return [
        '- states after each pick are simulated suction picks (`rollout_mode = "pick"`), '
        "with the `[generate.pick]` settings: "
        + ", ".join(f"`{k} = {v!r}`" for k, v in sorted(flat.items()))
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
    return lines + _fit_flags_section(stats)


def _fit_flags_section(stats: CardStats) -> list[str]:
    """Real objects whose fitted box carries a fit flag ("" when none do)."""
    if not stats.flagged_objects:
        return []
    lines = [
        "## Fit flags (real frames)",
        "",
        f"{stats.flagged_objects} real objects carry a fit flag (`objects[].fit_flags`; "
        "their notes are in `objects[].fit_quality.note`). Objects flagged `held` are in the "
        "robot's gripper and are not in the order.",
        "",
        "| flag | objects |",
        "|---|---|",
    ]
    lines += [f"| {flag} | {n} |" for flag, n in stats.fit_flags.items()]
    if stats.flagged_examples:
        lines += ["", "Flagged objects (sample:id):", ""]
        lines += [f"- {example}" for example in stats.flagged_examples]
    return lines + [""]


def _reach_section(stats: CardStats) -> list[str]:
    """Per difficulty: the share of objects out of the arm's reach (centre outside the
    workspace W or pick face past the approach limit) and of consensus first picks that
    are; nothing when the export predates the ``reachable`` attribute."""
    if not stats.reach:
        return []
    lines = [
        "## Reach",
        "",
        "Objects out of the arm's reach: centre outside the workspace W (|x|, |y| <= 0.35 m)",
        "or pick face tilted past the approach limit. Scenes start with every object in",
        "reach; objects pushed out during picking stay, and SPH ranks them last.",
        "",
        "| difficulty | objects | unreachable | samples | first pick unreachable |",
        "|---|---|---|---|---|",
    ]
    for difficulty in _ordered_keys(set(stats.reach), DIFFICULTIES):
        r = stats.reach[difficulty]
        share = r.unreachable / r.objects if r.objects else 0.0
        first = r.first_unreachable / r.first_picks if r.first_picks else 0.0
        lines.append(
            f"| {difficulty} | {r.objects} | {r.unreachable} ({share:.1%}) | {r.first_picks} "
            f"| {r.first_unreachable} ({first:.1%}) |"
        )
    return lines + [""]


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
        *_weights_line(stats),
        f"- samples flagged for low agreement (kept, `label_agreement` tells): {stats.flagged}",
        f"- samples excluded for low agreement (not in the files): {stats.excluded}",
        f"- samples excluded for having no valid label (not in the files): {stats.no_valid_label}",
        "",
        f"![label agreement]({FIGURE_DIR}/{AGREEMENT_FIGURE})",
        "",
    ] + _audit_sections(stats)


def _weights_line(stats: CardStats) -> list[str]:
    """The fusion weights, each labeller named that has no valid label marked."""
    if not stats.fusion_weights:
        return []
    seen = stats.label_audit.agreement if stats.label_audit is not None else None
    parts = []
    for name, weight in sorted(stats.fusion_weights.items()):
        unused = seen is not None and name not in seen
        parts.append(f"`{name}` {weight:g}" + (" (no valid label by this name)" if unused else ""))
    return ["- fusion weights (weighted likelihood; other labellers 1): " + ", ".join(parts)]


def _audit_sections(stats: CardStats) -> list[str]:
    audit = stats.label_audit
    if audit is None:
        return []
    lines = [
        "### Agreement by labeller",
        "",
        "Kendall tau of each valid ranking to the sample's consensus `order`, averaged",
        "over the rankings where it is defined (two or more ids in common).",
        "",
        *agreement_table(audit),
        "",
    ]
    if not audit.has_physics:
        return lines
    return lines + [
        "### Physics audit",
        "",
        "The physics labeller tried picks in simulation from each sim sample's own state.",
        "For each labeller's valid rankings and for the consensus, the first `audit_k` picks",
        "(from the physics row) are checked against those outcomes: a pick is bad when it",
        "failed or disturbed the others (moved beyond the threshold, fell, left the",
        "workspace). *mean bad in first k*: bad picks per ranking; *bad / failed /",
        "disturbing*: shares of the picks with an outcome; *coverage*: picks with an outcome",
        "over k per ranking.",
        "",
        f"{audit_summary(audit)}.",
        "",
        *audit_table(audit),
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
    lines += _counts_section(stats) + _objects_section(stats) + _reach_section(stats)
    lines += _labels_section(stats) + _loading_section(stats)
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
    backend = resolve_backend(figure_backend)
    _write_bytes(
        figures / OBJECTS_FIGURE,
        histogram_png(objects_histogram(stats.objects_per_sample), backend),
    )
    _write_bytes(
        figures / AGREEMENT_FIGURE, histogram_png(agreement_histogram(stats.agreement), backend)
    )
    if example_png is not None:
        _write_bytes(figures / EXAMPLE_FIGURE, example_png)
    if stats.label_audit is not None:
        _write_bytes(out / AUDIT_FILE, audit_json_text(stats.label_audit).encode("utf-8"))
    card = out / CARD_NAME
    _write_bytes(card, render_card(stats, example_png is not None).encode("utf-8"))
    return card


def _write_bytes(path: Path, data: bytes) -> None:
    """Write to a temporary name, then rename (no half-written file is left)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(path)
