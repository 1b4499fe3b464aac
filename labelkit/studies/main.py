"""``labelkit study main CONFIG --out DIR``: build, train, closed loop; the paper's Table 1.

One config holds everything (``configs/study-cpu.toml``): the build sections
(``[generate]`` .. ``[build]``, handed to ``labelkit build`` as they are), ``[train]``
(``TrainConfig``), ``[eval]`` (``EvalConfig``) and ``[study]`` (``StudySettings``, the
settings every study shares; the main study has none of its own).

Steps, each reusing its finished output on rerun (``labelkit.studies.library``):

1. build the benchmark into ``DIR/build`` (``labelkit.build.run_build``; finished shards
   are skipped);
2. train each variant of ``[study] variants`` into ``DIR/runs/<variant>`` (cell
   ``train-<variant>``; an interrupted run resumes from its ``last.pt``);
3. evaluate GT+SPH, GT+random, distance, the two-stage Fit+SPH and every trained model
   in closed loop into
   ``DIR/eval/<name>`` (cells ``eval-<name>``);
4. write ``DIR/table1.{md,csv,json}`` and ``DIR/table1.png`` (SR per difficulty).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from labelkit.closed_loop.report import privilege_mark
from labelkit.errors import EXIT_OK
from labelkit.studies.library import (
    Study,
    build_benchmark,
    cell_text,
    eval_cell,
    failures_table,
    laid_out,
    load_study,
    section_of,
    train_cell,
    write_sr_plot,
)
from labelkit.studies.report import Table, paper_key, paper_sr, write_table

SETTINGS = None
"""The main study has no ``[study.main]`` settings: it reads the shared ``[study]``."""

BASELINES = {
    "sph": "GT+SPH",
    "random": "GT+random",
    "distance": "GT+distance",
    "fit:sph": "Fit+SPH",
}
"""Closed-loop baseline policies and their names in the paper's tables (``fit:sph``: the
two-stage masks -> fitted boxes -> SPH row, the paper's YOLO + RANSAC + SPH)."""


def table1(
    study: Study,
    evals: dict[str, dict],
    trained: dict[str, dict],
    sizes: dict[str, str] | None = None,
) -> Table:
    """The paper's Table 1 layout: rows in its sections (``closed_loop.report.policy_group``)
    with a Privilege column; per difficulty RC, OD, SR and the paper's SR
    (``PAPER_RESULTS``), then #Param. and FPS. sizes: framework name -> its model's
    ``size`` preset (which of the paper's OrderMind rows it compares with)."""
    eval_cfg = study.eval_config(["sph"])
    difficulties = eval_cfg.difficulties
    columns = ["Framework", "Policy", "Privilege"]
    for d in difficulties:
        columns += [f"{d} RC ↓", f"{d} OD (cm) ↓", f"{d} SR (%) ↑", f"{d} paper SR (%)"]
    columns += ["#Param.", "FPS", "val tau", "val top-1", "val mAP@50"]
    rows = []
    for name in laid_out(evals):
        cell = evals[name]
        per = cell["rows"]
        first = next(iter(per.values()), {})
        privileged = bool(first.get("privileged"))
        model = trained.get(name)
        size = (sizes or {}).get(name)
        key = paper_key(cell["policy"], privileged, size)
        row: list[object] = [name, _short_spec(cell["policy"], study.out),
                             privilege_mark(privileged)]  # fmt: skip
        for d in difficulties:
            row += [cell_text(per.get(d), m) for m in ("rc", "od", "sr")]
            row.append(paper_sr(key, eval_cfg.interval, d))
        params = f"{model['parameters'] / 1e6:.2f}M" if model else ""
        fps = first.get("fps")
        tau = model.get("val_kendall_tau") if model else None
        top1 = model.get("val_top1") if model else None
        map50 = model.get("val_map50") if model else None
        row += [params, "" if fps is None else f"{fps:.1f}",
                "" if tau is None else f"{tau:.3f}", "" if top1 is None else f"{top1:.3f}",
                "" if map50 is None else f"{map50:.3f}"]  # fmt: skip
        rows.append(row)
    notes = [
        f"{eval_cfg.episodes} episodes per difficulty, replanning every {eval_cfg.interval} "
        f"pick(s); mean ± std over episodes. GT+ rows plan on ground-truth boxes.",
        "paper SR: the paper's figure for the same kind of policy where it has one "
        "(labelkit.studies.report.PAPER_RESULTS: GT+SPH is Table 2's moderate scene, "
        "GT+random Table 3's); its models are full scale, trained on its own data.",
        f"config: {study.config_path}",
    ]
    sections = [section_of(evals[name]) for name in laid_out(evals)]
    return Table("Table 1: manipulation performance in simulation", columns, rows, notes,
                 sections=sections)  # fmt: skip


def _short_spec(spec: str, root: Path) -> str:
    """``spec`` with a checkpoint path under ``root`` written relative to it."""
    name, sep, arg = spec.partition(":")
    if name != "model" or not sep:
        return spec
    path, base = Path(arg).resolve(), root.resolve()
    return f"model:{path.relative_to(base)}" if path.is_relative_to(base) else spec


def main(args: argparse.Namespace) -> int:
    study = load_study(args)
    bench = build_benchmark(study)
    trained: dict[str, dict] = {}
    names: dict[str, str] = {}
    sizes: dict[str, str] = {}
    for variant in study.settings.variants:
        cfg = study.train_config(variant)
        cell = train_cell(study, variant, cfg, bench)
        trained[f"OrderMind ({variant})"] = cell
        names[f"OrderMind ({variant})"] = f"model:{cell['checkpoint']}"
        sizes[f"OrderMind ({variant})"] = cfg.size
    evals = {
        label: eval_cell(study, policy.replace(":", "-"), policy)
        for policy, label in BASELINES.items()
    }
    for label, policy in names.items():
        evals[label] = eval_cell(study, "model-" + label.split("(")[1].rstrip(")"), policy)
    table = table1(study, evals, trained, sizes)
    failures = failures_table(study, evals)
    paths = write_table(study.out, "table1", table, extra={"train": trained, "eval": evals},
                        more=[failures])  # fmt: skip
    plot = write_sr_plot(study, "table1", "closed-loop success rate", evals)
    print(table.markdown())
    print(failures.markdown())
    print("wrote " + ", ".join(str(p) for p in [*paths, plot] if p))
    return EXIT_OK
