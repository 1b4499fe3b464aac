"""``labelkit study main CONFIG --out DIR``: build, train, closed loop; the paper's Table 1.

One config holds everything (``configs/study-cpu.toml``, ``configs/vision-cpu.toml``):
the build sections (``[generate]`` .. ``[build]``, handed to ``labelkit build`` as they
are), ``[train]`` (``TrainConfig``), ``[eval]`` (``EvalConfig``), ``[study]``
(``StudySettings``, the settings every study shares) and ``[study.main]``
(``MainSettings``: the model rows, each a trained variant with its own ``[train]`` and
``[eval.pick]`` changes, e.g. "OrderMind (vision), surface pick").

Steps, each reusing its finished output on rerun (``labelkit.studies.library``):

1. build the benchmark into ``DIR/build`` (``labelkit.build.run_build``; finished shards
   are skipped);
2. train the model of each row (``model_rows``) into ``DIR/runs/<variant>-<hash>``
   (cell ``train-<variant>-<hash>``; rows with the same training share it; an
   interrupted run resumes from its ``last.pt``);
3. evaluate GT+SPH, GT+random, distance, the two-stage Fit+SPH and every model row in
   closed loop into ``DIR/eval/<name>`` (cells ``eval-<name>``);
4. write ``DIR/table1.{md,csv,json}`` and ``DIR/table1.png`` (SR per difficulty), with
   the failure causes and pose errors per row ("Why picks fail") and each trained
   model's val mAP, Kendall tau and pick-face errors.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from labelkit.closed_loop.report import privilege_mark
from labelkit.config import ConfigError
from labelkit.errors import EXIT_OK
from labelkit.studies.layout import cell_text, failures_table, laid_out, section_of, write_sr_plot
from labelkit.studies.library import Study, build_benchmark, eval_cell, load_study, train_cell
from labelkit.studies.report import Table, paper_key, paper_sr, write_table


@dataclass
class ModelRow:
    """One OrderMind row of Table 1: ``label`` (its Framework name), the ``variant``
    trained (``privileged`` or ``vision``; vision with ``[study] vision_train``), then
    ``train``: more ``[train]`` keys replaced (dotted, e.g. ``"data.scale"``), and
    ``pick``: ``[eval.pick]`` keys replaced for this row's closed loop only (e.g.
    ``{ refine = "surface" }``: the same weights, another pick). Rows with the same
    training share one trained model."""

    label: str
    variant: str = "vision"
    train: dict[str, Any] = field(default_factory=dict)
    pick: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.variant not in ("privileged", "vision"):
            raise ValueError(f"variant: expected 'privileged' or 'vision', got {self.variant!r}")
        if not self.label.strip():
            raise ValueError("label: expected a Framework name, got ''")

    @property
    def key(self) -> str:
        """The row's eval cell and folder name: ``model-<variant>`` for a plain row, else
        ``model-<label as a slug>``."""
        if not self.train and not self.pick and self.label == default_label(self.variant):
            return f"model-{self.variant}"
        return "model-" + re.sub(r"[^a-z0-9]+", "-", self.label.lower()).strip("-")


def default_label(variant: str) -> str:
    return f"OrderMind ({variant})"


@dataclass
class MainSettings:
    """``[study.main]``: the model rows of Table 1 (``ModelRow`` tables,
    ``[[study.main.models]]``). Empty (the default): one plain row per ``[study]
    variants``. ``[eval.pick]`` keys a row names must exist in this build's
    ``PickConfig``: a config naming one that does not is refused when loaded."""

    models: list[ModelRow] = field(default_factory=list)

    def __post_init__(self) -> None:
        labels = [m.label for m in self.models]
        twice = sorted({x for x in labels if labels.count(x) > 1})
        if twice:
            raise ValueError(f"models: the label {twice[0]!r} names two rows")

    def rows(self, variants: list[str]) -> list[ModelRow]:
        """The rows to train and evaluate: ``models``, or one per variant."""
        return list(self.models) or [ModelRow(default_label(v), v) for v in variants]

    def check(self, study) -> None:
        """Each row's ``[train]`` and ``[eval.pick]`` changes make a valid config."""
        for row in self.rows(study.settings.variants):
            study.train_config(row.variant, **row.train)
            pick = study.eval_config(["sph"]).pick
            try:  # as eval_cell applies it
                dataclasses.replace(pick, **row.pick)
            except (TypeError, ValueError) as e:
                raise ConfigError(
                    f"{study.config_path} [study.main] models {row.label!r}: pick: {e}"
                ) from None
            if not re.fullmatch(r"model-[a-z0-9-]+", row.key):
                raise ConfigError(
                    f"{study.config_path} [study.main] models: the label {row.label!r} has no "
                    "letter or digit to name its cell"
                )


SETTINGS = MainSettings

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
    columns += ["#Param.", "FPS", "val tau", "val top-1", "val mAP@50", *pick_columns()]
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
        row += pick_cells(model.get("val_pick") if model else None)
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


def pick_columns() -> list[str]:
    """Table 1's pick-face columns (``ordermind.scoring``): the share of matched val
    detections whose pick-face centre lies within the seal's tolerance, the median face
    centre error, and the share whose up-normal does."""
    from labelkit.ordermind.scoring import PICK_CENTRE_TOLERANCE, PICK_NORMAL_TOLERANCE_DEG

    return [f"val face ≤{100 * PICK_CENTRE_TOLERANCE:g} cm (%)", "val face (cm)",
            f"val normal ≤{PICK_NORMAL_TOLERANCE_DEG:g}° (%)"]  # fmt: skip


def pick_cells(pick: dict | None) -> list[str]:
    """The ``pick_columns`` cells of a train cell's ``val_pick`` (blank: none)."""
    if not pick or not pick.get("matched"):
        return ["", "", ""]

    def share(x):
        return "" if x is None else f"{100 * x:.0f}"

    median = pick.get("centre_median")
    return [share(pick.get("centre_within")), "" if median is None else f"{100 * median:.2f}",
            share(pick.get("normal_within"))]  # fmt: skip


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
    rows = study.own.rows(study.settings.variants)
    for row in rows:
        cfg = study.train_config(row.variant, **row.train)
        cell = train_cell(study, row.variant, cfg, bench)
        trained[row.label] = cell
        names[row.label] = f"model:{cell['checkpoint']}"
        sizes[row.label] = cfg.size
    evals = {
        label: eval_cell(study, policy.replace(":", "-"), policy)
        for policy, label in BASELINES.items()
    }
    for row in rows:
        evals[row.label] = eval_cell(study, row.key, names[row.label], pick=row.pick or None)
    table = table1(study, evals, trained, sizes)
    failures = failures_table(study, evals)
    paths = write_table(study.out, "table1", table, extra={"train": trained, "eval": evals},
                        more=[failures])  # fmt: skip
    plot = write_sr_plot(study, "table1", "closed-loop success rate", evals)
    print(table.markdown())
    print(failures.markdown())
    print("wrote " + ", ".join(str(p) for p in [*paths, plot] if p))
    return EXIT_OK
