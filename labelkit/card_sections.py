"""The dataset card's body sections drawn from ``CardStats``: the intro, samples per split
and difficulty, objects and fit flags, reach, and the labels with their agreement and
audit. Each returns Markdown lines.
"""

from __future__ import annotations

import math

import numpy as np

from labelkit.audit import agreement_table, audit_summary, audit_table
from labelkit.card_figures import AGREEMENT_FIGURE, FIGURE_DIR, OBJECTS_FIGURE
from labelkit.card_header import BENCHMARK_NAME, ordered_keys
from labelkit.card_stats import CardStats
from schemas.records import DIFFICULTIES, SPLITS


def _fmt(x: float) -> str:
    return "n/a" if math.isnan(x) else f"{x:.3f}"


def _count_table(counts: dict[str, dict[str, int]], what: str) -> list[str]:
    splits = ordered_keys(counts, SPLITS)
    diffs = ordered_keys({d for by in counts.values() for d in by}, DIFFICULTIES)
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


def labellers_sentence(stats: CardStats) -> str:
    """Who ranked the objects, as the labels say: the offline stand-in (simulated), a
    physics labeller, or vision-language models by name."""
    simulated = [x for x in stats.labelers if x.endswith(" simulated")]
    models = [x for x in stats.labelers if not x.endswith(" simulated")]
    parts = []
    if simulated:
        parts.append(
            "the offline labeller, a stand-in that needs no network (rankings drawn around "
            "the spatial-priors heuristic, marked `simulated`: "
            + ", ".join(f"`{x.removesuffix(' simulated')}`" for x in simulated)
            + ")"
        )
    if models:
        parts.append("labellers " + ", ".join(f"`{x}`" for x in models))
    if not parts:
        return "No labeller's ranking is recorded."
    return (
        "The rankings come from "
        + " and ".join(parts)
        + "; several rankings per sample are fused with a Plackett-Luce model into the"
        " consensus `order` (first pick first) with a log-strength score per object"
        " (`order_scores`)."
    )


def intro_section(stats: CardStats) -> list[str]:
    return [
        f"# {BENCHMARK_NAME}",
        "",
        "Cluttered tabletop scenes seen by a top-down RGB-D camera, each object with its",
        "3D box, attributes and spatial priors, and the order in which a suction robot",
        "should pick the objects (the OrderMind paper's benchmark).",
        labellers_sentence(stats),
        "A scene yields several samples: the full scene (step 0) and the states after each",
        "pick. The train/val split is made by scene, so no state of a validation scene is",
        "in training. Each difficulty is a config (`easy`, `moderate`, `hard`; `all` is the",
        "default).",
        "",
        f"- samples: **{stats.num_samples}**"
        + (f" from **{stats.num_scenes}** scenes" if stats.scenes_per_split else ""),
        "- sources: " + (", ".join(f"{k} {v}" for k, v in stats.sources.items()) or "n/a"),
        f"- license: {stats.license or 'not set (`[aggregate] license`)'}",
        f"- schema version: `{stats.schema_version}`; config hash: `{stats.config_hash}`"
        + (f"; labelkit {stats.package_version}" if stats.package_version else ""),
        *rollout_pick_lines(stats.rollout_pick),
        "",
    ]


def rollout_pick_lines(settings: dict) -> list[str]:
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


def counts_section(stats: CardStats) -> list[str]:
    lines = ["## Samples per split and difficulty", ""] + _count_table(stats.samples, "split")
    if stats.scenes_per_split:
        splits = ordered_keys(stats.scenes_per_split, SPLITS)
        lines += [
            "",
            "Scenes per split: "
            + ", ".join(f"{s} {stats.scenes_per_split[s]}" for s in splits)
            + ".",
        ]
    return lines + [""]


def objects_section(stats: CardStats) -> list[str]:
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


def reach_section(stats: CardStats) -> list[str]:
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
    for difficulty in ordered_keys(set(stats.reach), DIFFICULTIES):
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


def labels_section(stats: CardStats) -> list[str]:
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
