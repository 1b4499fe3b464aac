"""``labelkit study generalisation CONFIG --out DIR``: the paper's Table 10 in a tray.

The paper's generalisation study replaces the table with a deep-sided metal tray and the
YCB boxes with five new objects (a handled bottle, a thin pen, a cube, a cylindrical
bottle, a book), each scaled by U(0.8, 1.2) (``configs/generalisation.toml``). Box-based
priors know nothing of a pen narrower than the suction seal or of a cylinder that rolls
once its neighbour leaves; the physics labeller, which tries picks in the tray with the
closed loop's seal model, does. This study measures whether that shows in a robot:

1. build the tray benchmark with an offline and a physics labeller (``[label]``; as the
   labels study, ``labelkit.studies.labels``);
2. for each entry of ``[study.generalisation] label_sets`` (default: ``offline``, ``physics``,
   ``fused``), aggregate a benchmark of those labels and train the first model variant
   of ``[study] variants`` on it;
3. evaluate in the tray's closed loop: GT+SPH, GT+random, the two-stage Fit+SPH and each
   model; and GT+SPH once more on ``[study.generalisation] reference_scene`` (the table
   set), the row the tray's GT+SPH is compared with; and GT+SPH with ideal suction
   (``[study.generalisation] ideal_suction``, the rigid seal: the paper's protocol) as a
   comparison.

Writes ``DIR/generalisation.{md,csv,json,png}``: the paper's Table 10 layout (RC, OD, SR
per difficulty, the paper's SR beside ours, FPS), "Why picks fail" per row, and each
model's SR gap to GT+SPH in the tray. Every step reuses its finished output on rerun.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from typing import Any

from labelkit.closed_loop.report import privilege_mark
from labelkit.errors import EXIT_OK
from labelkit.studies.labels import LABEL_SETS, check_labelers, label_benchmark
from labelkit.studies.layout import cell_text, failures_table, laid_out, section_of, write_sr_plot
from labelkit.studies.library import Study, build_benchmark, eval_cell, load_study, train_cell
from labelkit.studies.report import (
    PAPER_GENERALISATION,
    Table,
    paper_key,
    write_table,
)

BASELINES = {"sph": "GT+SPH", "random": "GT+random", "fit:sph": "Fit+SPH"}
"""The tray's baseline policies (``[study.generalisation] baselines`` picks from them) and
their names."""

REFERENCE = "GT+SPH (reference scene)"
"""The row of GT+SPH on ``[study.generalisation] reference_scene`` (the table set)."""


@dataclass
class GeneralisationSettings:
    """``[study.generalisation]``.

    label_sets: as the labels study's (``labels.LABEL_SETS`` by default), one model each.
    reference_scene: the whole ``[eval.scene]`` of the reference row, GT+SPH on another
    scene (keys left out take ``SimConfig``'s defaults; empty: no reference row).
    baselines: the baseline policies of ``BASELINES`` (``sph`` among them; ``fit:sph``
    is the slowest row).
    ideal_suction: add GT+SPH with ideal suction (``seal = "rigid"``: seals on any contact,
    holds any load), the paper's protocol, as a labelled comparison row beside the tray's
    tool.
    """

    label_sets: dict[str, list[str]] = field(
        default_factory=lambda: json.loads(json.dumps(LABEL_SETS))
    )
    reference_scene: dict[str, Any] = field(default_factory=dict)
    baselines: list[str] = field(default_factory=lambda: ["sph", "random", "fit:sph"])
    ideal_suction: bool = True

    def __post_init__(self) -> None:
        unknown = [b for b in self.baselines if b not in BASELINES]
        if unknown or "sph" not in self.baselines:
            raise ValueError(
                f"baselines must name sph and only {', '.join(BASELINES)}; "
                f"got {', '.join(self.baselines) or 'none'}"
            )

    def check(self, study: Study) -> None:
        """The reference scene is a valid ``[eval.scene]`` (checked before the build)."""
        if self.reference_scene:
            study.eval_config(["sph"], scene=self.reference_scene)


SETTINGS = GeneralisationSettings

IDEAL = "GT+SPH (ideal suction)"
"""The row of GT+SPH in the tray with ideal suction (``seal = "rigid"``), the paper's
protocol, a comparison beside the tray's tool (``[study.generalisation] ideal_suction``)."""


def main(args: argparse.Namespace) -> int:
    study = load_study(args)
    check_labelers(study)
    chosen = study.own.baselines
    build_benchmark(study)
    variant = study.settings.variants[0]
    # Computed in the order the comparisons need them (GT+SPH, the models, the reference,
    # then the other baselines), shown in the table's order.
    done = {"GT+SPH": eval_cell(study, "sph", "sph")}
    trained: dict[str, dict] = {}
    for name, members in study.own.label_sets.items():
        bench = label_benchmark(study, name, members)
        cell = train_cell(study, f"generalisation-{name}-{variant}", study.train_config(variant),
                          bench)  # fmt: skip
        label = f"OrderMind ({name} labels)"
        trained[label] = cell
        done[label] = eval_cell(study, f"model-labels-{name}", f"model:{cell['checkpoint']}")
    if study.own.reference_scene:
        done[REFERENCE] = eval_cell(study, "reference-sph", "sph",
                                    scene=study.own.reference_scene)  # fmt: skip
    if study.own.ideal_suction:
        done[IDEAL] = eval_cell(study, "ideal-sph", "sph", pick={"seal": "rigid"})
    for policy in chosen:
        if BASELINES[policy] not in done:
            done[BASELINES[policy]] = eval_cell(study, policy.replace(":", "-"), policy)
    evals = {BASELINES[p]: done[BASELINES[p]] for p in chosen}
    evals.update((label, cell) for label, cell in done.items() if label not in evals)
    table = generalisation_table(study, evals, trained)
    gaps = gap_table(study, evals)
    failures = failures_table(study, evals)
    paths = write_table(study.out, "generalisation", table,
                        extra={"train": trained, "eval": evals, "gaps": gaps.records()},
                        more=[gaps, failures])  # fmt: skip
    plot = write_sr_plot(study, "generalisation", "closed-loop SR in the tray", evals)
    print(table.markdown())
    print(gaps.markdown())
    print(failures.markdown())
    print("wrote " + ", ".join(str(p) for p in [*paths, plot] if p))
    return EXIT_OK


def generalisation_table(study: Study, evals: dict[str, dict], trained: dict[str, dict]) -> Table:
    """Table 10's layout: Framework, Policy, Privilege, per difficulty RC / OD / SR and the
    paper's SR (``PAPER_GENERALISATION``), then FPS and each model's val tau / top-1."""
    difficulties = study.eval_config(["sph"]).difficulties
    columns = ["Framework", "Policy", "Privilege"]
    for d in difficulties:
        columns += [f"{d} RC ↓", f"{d} OD (cm) ↓", f"{d} SR (%) ↑", f"{d} paper SR (%)"]
    columns += ["FPS", "val tau", "val top-1"]
    rows, names = [], laid_out(evals)
    for name in names:
        cell = evals[name]
        per = cell["rows"]
        first = next(iter(per.values()), {})
        privileged = bool(first.get("privileged"))
        paper = None if name in (REFERENCE, IDEAL) else PAPER_GENERALISATION.get(
            paper_key(cell["policy"], privileged)
        )  # fmt: skip
        row: list[object] = [name, _policy_text(cell["policy"]), privilege_mark(privileged)]
        for d in difficulties:
            row += [cell_text(per.get(d), m) for m in ("rc", "od", "sr")]
            row.append(paper.sr.get(d) if paper else None)
        fps = first.get("fps")
        model = trained.get(name) or {}
        row.append("" if fps is None else f"{fps:.1f}")
        for key in ("val_kendall_tau", "val_top1"):
            v = model.get(key)
            row.append("" if v is None else f"{v:.3f}")
        rows.append(row)
    cfg = study.eval_config(["sph"])
    notes = [
        f"{cfg.episodes} episodes per difficulty (object set "
        f"{cfg.scene.object_set}, support {cfg.scene.support}), replanning every "
        f"{cfg.interval} pick(s); mean ± std over episodes. GT+ rows plan on ground-truth "
        "boxes; the models are privileged OrderMinds trained on the study benchmark's "
        "offline, physics or fused labels (val tau / top-1 against each one's own consensus).",
        "paper SR: the paper's Table 10 (its GT+SPH, YOLO11-seg+SPH, and its vision model "
        "'Ours' beside our vision rows); it has no GT+random or privileged-model row.",
    ]
    if REFERENCE in evals:
        ref = study.own.reference_scene
        notes.append(
            f"{REFERENCE}: GT+SPH with [eval.scene] = {_inline(ref)}, the same seeds and "
            "protocol: the scene the tray's GT+SPH is compared with."
        )
    if IDEAL in evals:
        notes.append(f"{IDEAL}: GT+SPH in the tray with a seal that forms on any contact and "
                     "holds any load (pick.seal = \"rigid\"), the paper's protocol; a "
                     "comparison, not the tray's tool ([eval.pick] tool).")  # fmt: skip
    notes.append(f"config: {study.config_path}")
    return Table("Table 10: generalisation to a tray of new objects", columns, rows, notes,
                 sections=[section_of(evals[n]) for n in names])  # fmt: skip


def gap_table(study: Study, evals: dict[str, dict]) -> Table:
    """Each trained model's SR minus GT+SPH's in the tray, and GT+SPH's tray SR minus its
    reference-scene SR, per difficulty (percentage points)."""
    difficulties = study.eval_config(["sph"]).difficulties
    sph = evals[BASELINES["sph"]]["rows"]
    rows = []
    for name, cell in evals.items():
        if name.startswith("OrderMind"):
            rows.append([f"{name} − GT+SPH", *(_diff(cell["rows"], sph, d) for d in difficulties)])
    if IDEAL in evals:
        rows.append([f"{IDEAL} − GT+SPH",
                     *(_diff(evals[IDEAL]["rows"], sph, d) for d in difficulties)])  # fmt: skip
    if REFERENCE in evals:
        rows.append([f"GT+SPH − {REFERENCE}",
                     *(_diff(sph, evals[REFERENCE]["rows"], d) for d in difficulties)])  # fmt: skip
    notes = ["Differences of mean SR over the same episodes' seeds (percentage points)."]
    return Table("SR gaps (points)", ["Comparison", *difficulties], rows, notes)


def _diff(a: dict, b: dict, difficulty: str) -> float | None:
    x, y = (a.get(difficulty) or {}).get("sr"), (b.get(difficulty) or {}).get("sr")
    return None if x is None or y is None else float(x) - float(y)


def _policy_text(spec: str) -> str:
    """A model spec as ``model`` (its checkpoint is in the JSON); others as they are."""
    return "model" if spec.startswith("model:") else spec


def _inline(table: dict) -> str:
    return "{" + ", ".join(f"{k} = {json.dumps(v)}" for k, v in table.items()) + "}"
