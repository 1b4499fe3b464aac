"""The study library: what every study of ``labelkit.studies`` builds its table from.

- ``load_study(args)``: the config (build sections, ``[train]``, ``[eval]``, ``[study]``
  and the running study's own ``[study.NAME]``) parsed and checked before any work;
- ``build_benchmark``, ``train_cell``, ``eval_cell``: the steps, each a cell kept in
  ``DIR/cells/`` and reused on rerun (``settings_hash`` names the settings it was made with);
- rows and tables in the paper's layout from those cells: ``labelkit.studies.layout``.

``[study]`` holds the settings every model study shares (``StudySettings``). A study
with settings of its own declares a dataclass ``SETTINGS`` in its module, read from
``[study.NAME]`` (``NAME`` as on the command line, ``labelkit.studies.STUDIES``).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import hashlib
import json
import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from labelkit.config import (
    ConfigError,
    apply_override,
    check_finite,
    from_dict,
    load_toml,
    set_fields_dict,
    set_value,
    to_dict,
)
from labelkit.errors import EXIT_OK, StepFailed, UsageError
from labelkit.studies.report import (
    cached_cell,
)


def known_sections() -> list[str]:
    """The sections a study config may hold: the build's (``labelkit.build.build_sections``,
    from the stage registry), then ``train``, ``eval`` and ``study``."""
    from labelkit.build import build_sections

    return [*build_sections(), "train", "eval", "study"]


@dataclass
class StudySettings:
    """The ``[study]`` section: the settings every model study shares.

    variants: the models to train, ``privileged`` and / or ``vision`` (the main study
    trains each; the others the first). vision_train: ``[train]`` keys replaced for the
    vision variant (its own scale, batch size, epochs). max_steps: cap on each training
    run's optimizer steps (0 = the full schedule of ``[train]``). device: torch device
    for training. A study's own settings are its ``[study.NAME]`` table.
    """

    variants: list[str] = field(default_factory=lambda: ["privileged"])
    vision_train: dict[str, Any] = field(default_factory=dict)
    max_steps: int = 0
    device: str = "cpu"

    def __post_init__(self) -> None:
        bad = [v for v in self.variants if v not in ("privileged", "vision")]
        if bad or not self.variants:
            raise ValueError(f"variants: expected 'privileged' and / or 'vision', got {bad}")
        if self.max_steps < 0:
            raise ValueError(f"max_steps must be >= 0, got {self.max_steps}")


def check_difficulty(difficulty: str, key: str = "difficulty") -> None:
    """A study setting naming one difficulty: one of ``schemas.records.DIFFICULTIES``."""
    from schemas.records import DIFFICULTIES

    if difficulty not in DIFFICULTIES:
        raise ValueError(f"{key} must be one of {DIFFICULTIES}, got {difficulty!r}")


MOVED_KEYS = {
    "noise_ratios": "noise.ratios",
    "noise_mode": "noise.mode",
    "noise_target": "noise.target",
    "noise_seed": "noise.seed",
    "loss_weights": "loss-weight.weights",
    "ablation_difficulty": "ablation.difficulty (and [study.loss-weight] difficulty)",
    "label_sets": "labels.label_sets (and [study.generalisation] label_sets)",
    "reference_scene": "generalisation.reference_scene",
    "baselines": "generalisation.baselines",
}
"""Keys of the single ``[study]`` of labelkit before per-study sections, and their home now."""


def parse_study_section(
    table: dict, where: str, registry: Mapping[str, type | None]
) -> tuple[StudySettings, dict[str, Any]]:
    """``[study]`` as the shared ``StudySettings`` and each ``[study.NAME]`` present as
    that study's ``SETTINGS``; ``ConfigError`` (one line naming the section) for a key
    of no study, a study's key in the wrong section, or a study with no settings.
    ``registry``: every study's name -> its settings class (None: none of its own)."""
    shared = {f.name for f in fields(StudySettings)}
    common, own = {}, {}
    for key, value in table.items():
        if key in shared:
            common[key] = value
        elif key in registry:
            cls = registry[key]
            if cls is None or not isinstance(value, dict):
                raise ConfigError(
                    f"{where} [study.{key}]: the {key} study has no settings of its own "
                    f"(it reads [study]: {', '.join(sorted(shared))})"
                    if cls is None else f"{where} [study] {key}: expected a table [study.{key}]"
                )  # fmt: skip
            for k in value:
                if k in shared:
                    raise ConfigError(
                        f"{where} [study.{key}]: '{k}' is shared by every study; put it in [study]"
                    )
            own[key] = from_dict(cls, value, where=f"{where} [study.{key}]")
        elif key in MOVED_KEYS:
            home, _, rest = MOVED_KEYS[key].partition(".")
            raise ConfigError(
                f"{where} [study]: '{key}' is now [study.{home}] {rest}; move it there"
            )
        else:
            raise ConfigError(
                f"{where} [study]: unknown key '{key}'; expected one of: "
                f"{', '.join(sorted(shared))}, or a table [study.NAME] of a study"
            )
    return from_dict(StudySettings, common, where=f"{where} [study]"), own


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
        from labelkit.ordermind.train_config import TrainConfig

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
        if self.executor:
            data["executor"] = self.executor
        if self.address:
            data["address"] = self.address
        return from_dict(EvalConfig, data, where=f"{self.config_path} [eval]")

    nproc: int | None = None
    """Data-parallel processes for each training cell (``--nproc``; None or 1: in this process)."""

    executor: str | None = None
    """Where eval cells run their episodes (``--executor``; None: ``[eval] executor``)."""

    address: str | None = None
    """The Ray cluster of ``--executor ray`` (``--address``)."""

    name: str = "main"
    """The running study's name (``labelkit.studies.STUDIES``; its section ``[study.NAME]``)."""

    own: Any = None
    """The running study's ``[study.NAME]`` settings (its module's ``SETTINGS``; None for
    a study without)."""

    built: Path | None = None
    """The benchmark folder ``build_benchmark`` made (``benchmark@<hash>`` when the
    ``[aggregate]`` section changed since an earlier build into the same folder)."""

    @property
    def benchmark(self) -> Path:
        return self.built or self.out / "build" / "benchmark"


def load_study(args: argparse.Namespace) -> Study:
    """The study ``args.name`` of ``args.config`` (with ``args.overrides``); ``UsageError``
    when unusable. ``args.study_settings``: every study's name -> its settings class, as
    ``labelkit.studies.run_study`` passes it (``labelkit.studies.settings_registry()``)."""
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
    registry = args.study_settings
    settings, own = parse_study_section(data["study"], str(args.config), registry)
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
    cls = registry[args.name]
    mine = own.get(args.name, cls() if cls is not None else None)  # defaults when absent
    study = Study(Path(args.out), Path(args.config), data, settings, getattr(args, "workers", None),
                  nproc=nproc, name=args.name, own=mine, executor=getattr(args, "executor", None),
                  address=getattr(args, "address", None))  # fmt: skip
    study.train_config()  # fail now, not after the build, on a bad [train] section
    study.eval_config(["sph"])
    check = getattr(mine, "check", None)
    if check is not None:
        check(study)  # the study's own checks of its settings against the config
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
        from labelkit.ordermind.checkpoint import load_checkpoint
        from labelkit.ordermind.model import count_parameters
        from labelkit.ordermind.train import train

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
            "val_pick": val_pick(v),
        }

    return cached_cell(study.out, f"train-{name}", compute)


def _finite(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def val_pick(v) -> dict | None:
    """The pick-face errors of a ``Validation`` as plain data (NaN as None); None for a
    model that detects nothing (privileged) or no validation."""
    if v is None or not math.isfinite(getattr(v, "map50", math.nan)):
        return None
    from labelkit.ordermind.scoring import json_floats, pick_of

    return json_floats(dict(vars(pick_of(v))))


def train_on_processes(study: Study, cfg, benchmark: Path, run: Path, max_steps: int | None):
    """``labelkit train --nproc N`` on ``cfg`` (written to ``RUN/train.toml``); the
    ``TrainResult`` that its rank 0 wrote to ``RUN/summary.json``."""
    import subprocess
    import sys

    from labelkit.ordermind.run_log import read_summary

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
    pick: dict[str, Any] | None = None,
) -> dict:
    """Closed-loop rows of one policy (``{difficulty: ResultRow.to_json()}``), once;
    ``scene``: another ``[eval.scene]`` (``Study.eval_config``); ``pick``: ``[eval.pick]``
    fields replaced for this cell (the generalisation study's ideal-suction row). Its
    episodes go to ``DIR/eval/<key>-<settings hash>`` and are committed one by one, so a
    study killed mid-cell redoes only the episodes it had not committed."""

    cfg = study.eval_config([policy], difficulties, scene)
    if pick:
        cfg = dataclasses.replace(cfg, pick=dataclasses.replace(cfg.pick, **pick))

    protocol = {k: v for k, v in set_fields_dict(cfg).items() if k not in RUN_ONLY_EVAL_FIELDS}
    name = f"{key}-{settings_hash(protocol)}"
    folder = study.out / "eval" / name  # a cell's own folder: other settings, another one

    def compute() -> dict:
        from labelkit.evaluation import run_eval

        report = run_eval(cfg, folder)  # resumes a cell cut short, episode by episode
        cell_summary(f"eval cell {key}", str(report), folder)
        return {"policy": policy, "rows": {r.difficulty: r.to_json() for r in report.rows}}

    return cached_cell(study.out, f"eval-{name}", compute)


RUN_ONLY_EVAL_FIELDS = (
    "workers", "executor", "address", "progress", "frames_episodes", "record", "cost",
)  # fmt: skip
"""``[eval]`` fields that do not change results: a cell made with other values is reused."""


def settings_hash(*parts: object) -> str:
    """8 hex digits naming the settings a cell was made with (part of its key), so a
    changed ``[train]`` or ``[eval]`` section, or another benchmark, makes a new cell."""
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:8]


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
