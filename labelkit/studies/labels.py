"""``labelkit study labels CONFIG --out DIR``: what physics-verified labels teach a model.

The config's ``[label]`` names an offline (or VLM) labeller and a ``provider =
"physics"`` labeller, so one build labels the same scenes both ways
(``configs/study-labels.toml``). Then, for each entry of ``[study.labels] label_sets``
(default: ``offline`` = the offline labels alone, ``physics`` = the physics labels
alone, ``fused`` = all of them, with ``[aggregate.fusion]`` weights):

1. the aggregate stage makes a benchmark of those labels from the build's label folder
   (``DIR/bench/<set>-<hash>``; ``[aggregate] labelers``), same scenes, same split;
2. the first model variant of ``[study] variants`` is trained on it;
3. it is evaluated in closed loop, beside GT+SPH and GT+random.

Writes ``DIR/labels.{md,csv,json,png}``: RC, OD and SR per difficulty, with each model's
val Kendall tau and top-1 against its own benchmark's consensus. Every step reuses its
finished output on rerun.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path

from labelkit.config import from_dict
from labelkit.errors import EXIT_OK, StepFailed, UsageError
from labelkit.studies.layout import cell_text, write_sr_plot
from labelkit.studies.library import (
    Study,
    build_benchmark,
    eval_cell,
    load_study,
    settings_hash,
    train_cell,
)
from labelkit.studies.report import Table, write_table

BASELINES = {"sph": "GT+SPH", "random": "GT+random"}

LABEL_SETS = {"offline": ["offline"], "physics": ["physics"], "fused": []}
"""The default label sets: benchmark name -> the ``[label]`` labellers whose labels it
keeps (empty: all of them, fused with ``[aggregate.fusion]`` weights)."""


@dataclass
class LabelsSettings:
    """``[study.labels]``: ``label_sets``, benchmark name -> the ``[label]`` labellers whose
    labels it keeps (empty: all of them, fused); one model is trained on each."""

    label_sets: dict[str, list[str]] = field(
        default_factory=lambda: json.loads(json.dumps(LABEL_SETS))
    )


SETTINGS = LabelsSettings


def label_benchmark(study: Study, name: str, labelers: list[str]) -> Path:
    """The benchmark of the build's scenes with only ``labelers``' labels (all if empty)."""
    from labelkit.manifest import manifest_input
    from labelkit.runner import run_one
    from labelkit.stages.aggregate import AggregateConfig

    labels = manifest_input(study.benchmark, "labels")
    data = json.loads(json.dumps(study.data.get("aggregate", {})))
    data["labelers"] = list(labelers)
    weights = data.get("fusion", {}).get("weights")
    if labelers and weights:  # weights of labellers left out change nothing: not in the key
        data["fusion"]["weights"] = {k: v for k, v in weights.items() if k in labelers}
    cfg = from_dict(AggregateConfig, data, where=f"{study.config_path} [aggregate]")
    lineage = json.loads((Path(labels) / "manifest.json").read_text()).get("lineage_hash", "")
    out = study.out / "bench" / f"{name}-{settings_hash(data, lineage)}"
    report = run_one("aggregate", cfg, out, {"labels": Path(labels)}, workers=study.workers or 1)
    if report.failures:
        print(report.format())
        raise StepFailed(f"aggregate into {out} failed; rerun the study to resume it")
    return out


def check_labelers(study: Study) -> None:
    """Every label set of the study's settings (``label_sets``) names labellers of
    ``[label]``; the build has a physics labeller."""
    from labelkit.stages.label import LabelStageConfig

    where = f"{study.config_path} [label]"
    label = from_dict(LabelStageConfig, study.data.get("label", {}), where=where)
    names = [lab.name for lab in label.labelers]
    if not any(lab.physical for lab in label.labelers):
        raise UsageError(
            f'{study.config_path}: study labels needs a [[label.labelers]] with provider = "physics"'
        )
    for set_name, members in study.own.label_sets.items():
        unknown = [m for m in members if m not in names]
        if unknown:
            raise UsageError(
                f"{study.config_path}: [study.{study.name}] label_sets.{set_name} names "
                f"{unknown[0]!r}, "
                f"which is not a labeller of [label] ({', '.join(names)})"
            )


def main(args: argparse.Namespace) -> int:
    study = load_study(args)
    check_labelers(study)
    build_benchmark(study)
    variant = study.settings.variants[0]
    trained: dict[str, dict] = {}
    evals = {label: eval_cell(study, policy, policy) for policy, label in BASELINES.items()}
    for name, members in study.own.label_sets.items():
        bench = label_benchmark(study, name, members)
        cell = train_cell(study, f"labels-{name}-{variant}", study.train_config(variant), bench)
        label = f"OrderMind ({name} labels)"
        trained[label] = cell
        evals[label] = eval_cell(study, f"model-labels-{name}", f"model:{cell['checkpoint']}")
    table = labels_table(study, evals, trained)
    paths = write_table(study.out, "labels", table, extra={"train": trained, "eval": evals})
    plot = write_sr_plot(study, "labels", "closed-loop SR by training labels", evals)
    print(table.markdown())
    print("wrote " + ", ".join(str(p) for p in [*paths, plot] if p))
    return EXIT_OK


def labels_table(study: Study, evals: dict[str, dict], trained: dict[str, dict]) -> Table:
    eval_cfg = study.eval_config(["sph"])
    columns = ["Policy"]
    for d in eval_cfg.difficulties:
        columns += [f"{d} RC ↓", f"{d} OD (cm) ↓", f"{d} SR (%) ↑"]
    columns += ["val tau", "val top-1"]
    rows = []
    for name, cell in evals.items():
        row: list[object] = [name]
        for d in eval_cfg.difficulties:
            row += [cell_text(cell["rows"].get(d), m) for m in ("rc", "od", "sr")]
        model = trained.get(name) or {}
        for key in ("val_kendall_tau", "val_top1"):
            v = model.get(key)
            row.append("" if v is None else f"{v:.3f}")
        rows.append(row)
    notes = [
        f"{eval_cfg.episodes} episodes per difficulty, replanning every {eval_cfg.interval} "
        "pick(s); mean ± std over episodes. Models: the same scenes and split, labelled by "
        "the offline labeller, the physics labeller, or both fused; val tau / top-1 are "
        "against each model's own benchmark consensus.",
        f"config: {study.config_path}",
    ]
    return Table("Order labels: offline vs physics vs fused", columns, rows, notes)
