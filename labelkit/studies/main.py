"""``labelkit study main CONFIG --out DIR``: build, train, closed loop; the paper's Table 1.

One config holds everything (``configs/study-cpu.toml``): the build sections
(``[generate]`` .. ``[build]``, handed to ``labelkit build`` as they are), ``[train]``
(``TrainConfig``), ``[eval]`` (``EvalConfig``) and ``[study]`` (``StudySettings``).

Steps, each reusing its finished output on rerun:

1. build the benchmark into ``DIR/build`` (``labelkit.build.run_build``; finished shards
   are skipped);
2. train each variant of ``[study] variants`` into ``DIR/runs/<variant>`` (cell
   ``train-<variant>``; an interrupted run resumes from its ``last.pt``);
3. evaluate GT+SPH, GT+random, distance, the two-stage Fit+SPH and every trained model
   in closed loop into
   ``DIR/eval/<name>`` (cells ``eval-<name>``);
4. write ``DIR/table1.{md,csv,json}`` and ``DIR/table1.png`` (SR per difficulty).

The helpers here (config loading, build, train and eval cells, row formatting) are
shared by the other model studies (noise, loss-weight, ablation).
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from labelkit.closed_loop.report import (
    FAILURE_COLUMNS,
    POLICY_GROUPS,
    policy_group,
    privilege_mark,
)
from labelkit.config import (
    ConfigError,
    apply_override,
    check_finite,
    from_dict,
    load_toml,
    set_value,
    to_dict,
)
from labelkit.errors import EXIT_OK, StepFailed, UsageError
from labelkit.studies.report import (
    Table,
    cached_cell,
    failure_cells,
    paper_key,
    paper_sr,
    plot_series,
    write_table,
)


def known_sections() -> list[str]:
    """The sections a study config may hold: the build's (``labelkit.build.build_sections``,
    from the stage registry), then ``train``, ``eval`` and ``study``."""
    from labelkit.build import build_sections

    return [*build_sections(), "train", "eval", "study"]


BASELINES = {
    "sph": "GT+SPH",
    "random": "GT+random",
    "distance": "GT+distance",
    "fit:sph": "Fit+SPH",
}
"""Closed-loop baseline policies and their names in the paper's tables (``fit:sph``: the
two-stage masks -> fitted boxes -> SPH row, the paper's YOLO + RANSAC + SPH)."""


@dataclass
class StudySettings:
    """The ``[study]`` section.

    variants: models of the main study, ``privileged`` and / or ``vision``.
    vision_train: ``[train]`` keys replaced for the vision variant (its own scale,
    batch size, epochs). max_steps: cap on each training run's optimizer steps
    (0 = the full schedule of ``[train]``). device: torch device for training.
    noise_ratios / noise_mode / noise_target / noise_seed: the noise study (Table 3);
    mode ``randomize`` (default) re-draws each chosen pair, ``flip`` reverses it
    (``labelkit.noise``). loss_weights: the loss-weight study (Table 11).
    ablation_difficulty: the difficulty of Tables 5 and 11 (the paper: moderate).
    label_sets: the labels study: benchmark name -> the ``[label]`` labellers whose labels
    it keeps (empty: all of them, fused).
    reference_scene: the generalisation study: the whole ``[eval.scene]`` of its reference
    row, GT+SPH on another scene (keys left out take ``SimConfig``'s defaults; empty: no
    reference row). baselines: the generalisation study's baseline policies (``sph``
    first; ``fit:sph`` is the slowest row).
    """

    variants: list[str] = field(default_factory=lambda: ["privileged"])
    vision_train: dict[str, Any] = field(default_factory=dict)
    max_steps: int = 0
    device: str = "cpu"
    noise_ratios: list[float] = field(default_factory=lambda: [0.0, 0.1, 0.2, 0.5, 0.7])
    noise_mode: str = "randomize"
    noise_target: str = "labels"
    noise_seed: int = 0
    loss_weights: list[float] = field(default_factory=lambda: [3.0, 5.0, 7.0, 10.0])
    ablation_difficulty: str = "moderate"
    label_sets: dict[str, list[str]] = field(
        default_factory=lambda: {"offline": ["offline"], "physics": ["physics"], "fused": []}
    )
    reference_scene: dict[str, Any] = field(default_factory=dict)
    baselines: list[str] = field(default_factory=lambda: ["sph", "random", "fit:sph"])

    def __post_init__(self) -> None:
        bad = [v for v in self.variants if v not in ("privileged", "vision")]
        if bad or not self.variants:
            raise ValueError(f"variants: expected 'privileged' and / or 'vision', got {bad}")
        if self.max_steps < 0:
            raise ValueError(f"max_steps must be >= 0, got {self.max_steps}")
        if self.noise_mode not in ("randomize", "flip"):
            raise ValueError(f"noise_mode must be 'randomize' or 'flip', got {self.noise_mode!r}")
        from labelkit.noise import NoiseConfig
        from schemas.records import DIFFICULTIES

        for i, ratio in enumerate(self.noise_ratios):  # checked now, not after a build
            try:
                NoiseConfig(ratio=ratio, seed=self.noise_seed, mode=self.noise_mode,
                            target=self.noise_target)  # fmt: skip
            except ValueError as e:
                raise ValueError(f"noise_ratios[{i}] = {ratio}: {e}") from None
        if not self.noise_ratios:
            raise ValueError("noise_ratios must name at least one ratio")
        bad_w = [w for w in self.loss_weights if not w > 0]
        if bad_w or not self.loss_weights:
            raise ValueError(f"loss_weights must be > 0 (at least one), got {self.loss_weights}")
        if self.ablation_difficulty not in DIFFICULTIES:
            raise ValueError(
                f"ablation_difficulty must be one of {DIFFICULTIES}, got {self.ablation_difficulty!r}"
            )


@dataclass
class Study:
    """One study run: its folder, the raw config tables and the parsed sections."""

    out: Path
    config_path: Path
    data: dict
    settings: StudySettings
    workers: int | None

    def train_config(self, variant: str = "privileged", **changes):
        """``[train]`` for ``variant`` (vision: with ``vision_train``), plus ``changes``."""
        from labelkit.ordermind.train import TrainConfig

        data = json.loads(json.dumps(self.data.get("train", {})))  # deep copy
        data["variant"] = variant
        if variant == "vision":
            for key, value in self.settings.vision_train.items():
                set_value(data, key, copy.deepcopy(value), what=f"[study] vision_train {key}")
        for key, value in changes.items():
            set_value(data, key, value)
        return from_dict(TrainConfig, data, where=f"{self.config_path} [train]")

    def eval_config(
        self,
        policies: list[str],
        difficulties: list[str] | None = None,
        scene: dict[str, Any] | None = None,
    ):
        """``[eval]`` for ``policies`` (and ``difficulties``); ``scene``: a whole
        ``[eval.scene]`` in place of the config's."""
        from labelkit.closed_loop.config import EvalConfig

        data = json.loads(json.dumps(self.data.get("eval", {})))
        data["policies"] = policies
        if scene is not None:
            data["scene"] = json.loads(json.dumps(scene))
        if difficulties is not None:
            data["difficulties"] = difficulties
        if self.workers:
            data["workers"] = self.workers
        return from_dict(EvalConfig, data, where=f"{self.config_path} [eval]")

    nproc: int | None = None
    """Data-parallel processes for each training cell (``--nproc``; None or 1: in this process)."""

    built: Path | None = None
    """The benchmark folder ``build_benchmark`` made (``benchmark@<hash>`` when the
    ``[aggregate]`` section changed since an earlier build into the same folder)."""

    @property
    def benchmark(self) -> Path:
        return self.built or self.out / "build" / "benchmark"


def load_study(args: argparse.Namespace) -> Study:
    """The study of ``args.config`` (with ``args.overrides``); ``UsageError`` when unusable."""
    if args.config is None:
        raise UsageError(f"study {args.name}: a CONFIG is needed (e.g. configs/study-cpu.toml)")
    data = load_toml(args.config)
    for item in getattr(args, "overrides", None) or []:
        apply_override(data, item)
    known = known_sections()
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ConfigError(
            f"{args.config}: unknown section [{unknown[0]}]; expected {', '.join(known)}"
        )
    check_finite(data, str(args.config))
    if "study" not in data:
        raise ConfigError(
            f"{args.config}: no [study] section; a study config names its settings there "
            "(an empty [study] runs the defaults; see configs/study-cpu.toml)"
        )
    settings = from_dict(StudySettings, data["study"], where=f"{args.config} [study]")
    missing = [name for name in ("train", "eval") if name not in data]
    if missing:
        print(
            f"labelkit study {args.name}: warning: {args.config} has no "
            + " and no ".join(f"[{m}]" for m in missing)
            + " section: running the defaults of "
            + " and ".join({"train": "TrainConfig (the paper's schedule)",
                            "eval": "EvalConfig (20 episodes per cell)"}[m] for m in missing)
            + "; add the section to choose",
            file=sys.stderr,
        )  # fmt: skip
    from labelkit.checks import check_device

    check_device(settings.device, f"{args.config} [study] device")
    nproc = getattr(args, "nproc", None)
    if nproc is not None and nproc < 1:
        raise UsageError(f"--nproc {nproc}: expected a number of processes >= 1")
    study = Study(Path(args.out), Path(args.config), data, settings, getattr(args, "workers", None),
                  nproc=nproc)  # fmt: skip
    study.train_config()  # fail now, not after the build, on a bad [train] section
    study.eval_config(["sph"])
    if settings.reference_scene:
        study.eval_config(["sph"], scene=settings.reference_scene)
    return study


# ----------------------------------------------------------------------------- steps


def build_benchmark(study: Study) -> Path:
    """Run ``labelkit build`` on the config's build sections into ``DIR/build``: the
    typed sections go to ``run_build`` as they are (no TOML is written)."""
    from labelkit.build import (
        BuildOptions,
        build_sections,
        parse_stage_configs,
        run_build,
        stage_folders,
    )

    study.out.mkdir(parents=True, exist_ok=True)
    tables = {k: study.data[k] for k in build_sections() if k in study.data}
    cfgs = parse_stage_configs(copy.deepcopy(tables), study.config_path)
    opts = BuildOptions(
        config=study.config_path, out=study.out / "build", workers=study.workers, configs=cfgs
    )
    code = run_build(opts)
    if code != EXIT_OK:
        raise StepFailed(
            f"build of {study.config_path} failed (exit {code}); see its summary above"
        )
    study.built = stage_folders(cfgs, opts.out)["aggregate"]
    return study.benchmark


def train_cell(study: Study, key: str, cfg, benchmark: Path) -> dict:
    """Train ``cfg`` on ``benchmark`` into ``DIR/runs/<key>-<hash>`` once; the cell's result.

    The hash names the train settings, ``[study] max_steps`` and the benchmark's lineage,
    so a changed recipe trains a new model beside the old one."""
    lineage = json.loads((benchmark / "manifest.json").read_text()).get("lineage_hash", "")
    max_steps = study.settings.max_steps or None
    name = f"{key}-{settings_hash(to_dict(cfg), lineage, max_steps)}"

    def compute() -> dict:
        from labelkit.ordermind.model import count_parameters
        from labelkit.ordermind.train import load_checkpoint, train

        run = study.out / "runs" / name
        if study.nproc is not None and study.nproc > 1:
            result = train_on_processes(study, cfg, benchmark, run, max_steps)
        else:
            result = train(benchmark, run, cfg, max_steps=max_steps, device=study.settings.device)
            cell_summary(f"training cell {name}", str(result), run)
        model, _ = load_checkpoint(result.last_checkpoint)
        v = result.validation
        return {
            "checkpoint": str(result.last_checkpoint),
            "steps": result.steps,
            "seconds": result.seconds,
            "samples_per_s": result.samples_per_s,
            "final": result.final,
            "parameters": count_parameters(model),
            "val_samples": v.samples if v else 0,
            "val_kendall_tau": _finite(v.kendall_tau) if v else None,
            "val_top1": _finite(v.top1) if v else None,
            "val_map50": _finite(getattr(v, "map50", None)) if v else None,
        }

    return cached_cell(study.out, f"train-{name}", compute)


def train_on_processes(study: Study, cfg, benchmark: Path, run: Path, max_steps: int | None):
    """``labelkit train --nproc N`` on ``cfg`` (written to ``RUN/train.toml``); the
    ``TrainResult`` that its rank 0 wrote to ``RUN/summary.json``."""
    import subprocess
    import sys

    from labelkit.ordermind.train import read_summary

    run.mkdir(parents=True, exist_ok=True)
    toml = run / "train.toml"
    toml.write_text(to_toml({"train": _without_none(to_dict(cfg))}))
    cmd = [sys.executable, "-m", "labelkit", "train", str(benchmark), str(toml), "--out", str(run),
           "--nproc", str(study.nproc), "--device", study.settings.device]  # fmt: skip
    if max_steps is not None:
        cmd += ["--max-steps", str(max_steps)]
    code = subprocess.call(cmd)
    if code != EXIT_OK:
        raise StepFailed(
            f"training cell {run.name} on {study.nproc} processes failed (exit {code})"
        )
    return read_summary(run)


def _without_none(data):
    """``data`` without None values (TOML has no null; those fields default to None)."""
    if isinstance(data, dict):
        return {k: _without_none(v) for k, v in data.items() if v is not None}
    return data


CELL_SUMMARY = "summary.txt"
"""A study cell's own summary (its tables), in the cell's folder: the study prints one
line per cell and its study table, not every cell's tables."""


def cell_summary(what: str, text: str, folder: Path) -> Path:
    """Write ``text`` to ``folder/summary.txt`` and print one line saying where."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / CELL_SUMMARY
    path.write_text(text.rstrip() + "\n")
    print(f"  {what}: tables in {path}")
    return path


def eval_cell(
    study: Study,
    key: str,
    policy: str,
    difficulties: list[str] | None = None,
    scene: dict[str, Any] | None = None,
) -> dict:
    """Closed-loop rows of one policy (``{difficulty: ResultRow.to_json()}``), once;
    ``scene``: another ``[eval.scene]`` (``Study.eval_config``)."""

    cfg = study.eval_config([policy], difficulties, scene)

    def compute() -> dict:
        from labelkit.closed_loop.run import run_eval

        report = run_eval(cfg, study.out / "eval" / key)
        cell_summary(f"eval cell {key}", str(report), study.out / "eval" / key)
        return {"policy": policy, "rows": {r.difficulty: r.to_json() for r in report.rows}}

    protocol = {k: v for k, v in to_dict(cfg).items() if k not in RUN_ONLY_EVAL_FIELDS}
    return cached_cell(study.out, f"eval-{key}-{settings_hash(protocol)}", compute)


RUN_ONLY_EVAL_FIELDS = ("workers", "progress", "frames_episodes", "record")
"""``[eval]`` fields that do not change results: a cell made with other values is reused."""


def settings_hash(*parts: object) -> str:
    """8 hex digits naming the settings a cell was made with (part of its key), so a
    changed ``[train]`` or ``[eval]`` section, or another benchmark, makes a new cell."""
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:8]


# ----------------------------------------------------------------------------- table


def cell_text(row: dict | None, name: str, digits: int = 1) -> str:
    """``mean ± std`` of metric ``name`` in a ``ResultRow.to_json()`` dict ('' if absent)."""
    if not row or row.get(name) is None:
        return ""
    std = row.get(f"{name}_std")
    mean = f"{row[name]:.{digits}f}"
    return mean if std is None else f"{mean} ± {std:.{digits}f}"


def _finite(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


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


def failures_table(study: Study, evals: dict[str, dict]) -> Table:
    """Why picks fail, per framework and difficulty: failed attempts per episode by cause
    group, the commonest causes, and the perception errors (``failure_cells``)."""
    eval_cfg = study.eval_config(["sph"])
    rows, sections = [], []
    for name in laid_out(evals):
        per = evals[name]["rows"]
        for d in eval_cfg.difficulties:
            row = per.get(d)
            rows.append([name, d, *failure_cells(row)])
            sections.append(section_of(evals[name]))
    notes = [
        "Failed attempts per episode by cause group: seal (no_seal:*), grip (seal_lost:*, "
        "dropped), aim (missed, no_contact), ordering (contact_other, "
        "collision_at_prepick), refusal (surface_tilt, out_of_workspace, not_exposed); "
        "errors are means over the attempts (cm, degrees), ± std over episodes.",
    ]
    return Table("Why picks fail", ["Framework", "Difficulty", *FAILURE_COLUMNS], rows, notes,
                 sections=sections)  # fmt: skip


def section_of(cell: dict) -> str:
    """The Table 1 section title of an eval cell (``closed_loop.report.policy_group``)."""
    privileged = bool(next(iter(cell["rows"].values()), {}).get("privileged"))
    return POLICY_GROUPS[policy_group(cell["policy"], privileged)]


def laid_out(evals: dict[str, dict]) -> list[str]:
    """The names of ``evals`` by Table 1 section, keeping their order within a section."""
    rank = {title: i for i, title in enumerate(POLICY_GROUPS.values())}
    return sorted(evals, key=lambda name: rank[section_of(evals[name])])


def _short_spec(spec: str, root: Path) -> str:
    """``spec`` with a checkpoint path under ``root`` written relative to it."""
    name, sep, arg = spec.partition(":")
    if name != "model" or not sep:
        return spec
    path, base = Path(arg).resolve(), root.resolve()
    return f"model:{path.relative_to(base)}" if path.is_relative_to(base) else spec


def write_sr_plot(study: Study, name: str, title: str, evals: dict[str, dict]) -> Path:
    """``DIR/<name>.png``: each eval cell's SR (x: the cells, one line per difficulty)."""
    difficulties = study.eval_config(["sph"]).difficulties
    series = {
        d: [_nan(c["rows"].get(d, {}).get("sr")) for c in evals.values()] for d in difficulties
    }
    return plot_series(study.out / f"{name}.png", title, "policy", "SR (%)", list(evals), series)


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
    print("wrote " + ", ".join(str(p) for p in [*paths, plot]))
    return EXIT_OK


def _nan(x: float | None) -> float:
    return math.nan if x is None else float(x)


# ----------------------------------------------------------------------------- TOML


def to_toml(data: dict) -> str:
    """Top-level tables of ``data`` as ``name = {inline table}`` lines (valid TOML 1.0)."""
    return "".join(f"{key} = {_toml_value(value)}\n" for key, value in data.items())


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        if isinstance(value, float) and not math.isfinite(value):
            return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        items = ", ".join(f"{json.dumps(str(k))} = {_toml_value(v)}" for k, v in value.items())
        return "{" + items + "}"
    raise ConfigError(f"cannot write {type(value).__name__} {value!r} as TOML")
