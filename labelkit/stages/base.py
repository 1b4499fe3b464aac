"""The stage protocol: what a stage module declares, and how one shard is written.

A stage is one module under ``labelkit/stages/`` and one line in
``labelkit.stages.registry``. The module defines:

- ``STAGE = StageSpec(...)``: its name, config section and class, the stages it reads
  (``reads``, input key -> stage name), its output folder in a build and how it shards;
- ``SCHEMA``: the Arrow schema of its shards;
- ``prepare(cfg, out_dir, inputs) -> StagePlan``: how many shards, what it reads,
  checked before anything is written;
- ``shard_rows(cfg, plan, index, stats) -> Iterable[dict]``: the rows of one shard, a
  pure function of (config, shard index, committed inputs); it may add numbers to
  ``stats`` (seconds per phase, counts);
- optionally ``shard_file(plan, index) -> str`` (default ``data/shard-XXXXX.parquet``),
  ``write_shard(cfg, plan, index, path, stats) -> ShardInfo`` in place of ``shard_rows``
  for a stage whose files are not Parquet (``cache``: Arrow IPC), and
  ``finalize(cfg, plan, out_dir) -> Path | None`` (the dataset card) and
  ``report(cfg, plan, out_dir) -> list[str]`` (lines for the run's summary), both run
  once every shard is committed.

Its command, ``labelkit NAME``, comes from the same module (``labelkit.cli``): one
positional folder per key of ``STAGE.reads``, the optional config file of
``STAGE.section``, ``--out`` and the shared ``--shard/--num-shards/--workers/--set``.
A stage adds flags of its own with two optional functions:

- ``add_arguments(parser)``: the flags (argparse);
- ``apply_arguments(cfg, args) -> cfg``: a new config from those flags
  (``dataclasses.replace``; a ``ValueError`` is reported as bad input), never TOML text;

and ``print_plan(cfg, inputs, out_dir)`` gives it a ``--plan`` flag (print, run nothing).

``run_shard`` writes one shard (skipping a committed one); ``labelkit.runner`` decides
which shards run where.
"""

from __future__ import annotations

import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any, Literal

from labelkit.config import config_hash, to_dict
from labelkit.manifest import (  # noqa: F401  (input_shards, require_input: re-exported)
    commit_shard,
    init_manifest,
    input_shards,
    lineage_hash,
    read_manifest,
    record_failure,
    record_path,
    require_input,
    shard_done,
    shard_problem,
)
from schemas.errors import DamagedFile, InputError
from schemas.io import ShardWriter, check_schema, shard_path

Sharding = Literal["source", "follow", "gather"]
"""``source``: shards are the stage's own (generate). ``follow``: shard i reads shard i
of every input and may start as soon as those are committed. ``gather``: the stage
plans from all of its inputs, so it starts once they are complete (aggregate)."""


@dataclass(frozen=True)
class StageSpec:
    """What a stage declares to the registry, the runner, ``build`` and the CLI.

    name: the stage and CLI command name. section: its TOML section (None: no section,
    e.g. ``noise``, whose settings come from flags). config: the section's dataclass.
    reads: input key -> upstream stage name (the keys of ``prepare``'s ``inputs``).
    output: its folder name inside a build folder. sharding: see ``Sharding``.
    in_build: whether ``labelkit build`` runs it. help: the one-line help of its
    command. input_help: the help of its positional input folder (default: "a STAGE
    folder").
    """

    name: str
    section: str | None
    config: type
    reads: dict[str, str] = field(default_factory=dict)
    output: str = ""
    sharding: Sharding = "follow"
    in_build: bool = True
    help: str = ""
    input_help: str = ""
    unit: str = "shards"

    @property
    def folder(self) -> str:
        return self.output or self.name


@dataclass
class StagePlan:
    """A stage's shard count and inputs, fixed before any shard runs."""

    num_shards: int
    inputs: dict[str, str] = field(default_factory=dict)
    rows_per_shard: list[int] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)
    """Manifest fields (e.g. ``renderer``) and data the shard functions need."""


@dataclass
class ShardResult:
    index: int
    rows: int = 0
    bytes: int = 0
    seconds: float = 0.0
    cpu_seconds: float = 0.0
    skipped: bool = False
    error: str = ""
    stats: dict = field(default_factory=dict)
    bad_input: bool = False
    """The shard failed on what it reads (an ``InputError``): a rerun alone cannot help."""


def stage_inputs_hash(stage: ModuleType, inputs: dict[str, str]) -> dict[str, str]:
    """input key -> lineage hash of the upstream stage folder it names (from its manifest).

    ``inputs``: the plan's resolved inputs (``StagePlan.inputs``), so a stage given a
    folder further down (``label`` given a benchmark) records the folder it really reads."""
    hashes = {}
    for key in stage.STAGE.reads:
        if key not in inputs:
            continue
        data = read_manifest(inputs[key]) or {}
        hashes[key] = str(data.get("lineage_hash") or data.get("config_hash") or "")
    return hashes


def open_stage(
    stage: ModuleType,
    cfg: Any,
    out_dir: Path,
    inputs: dict[str, Path],
    plan: StagePlan | None = None,
) -> StagePlan:
    """Plan the stage (unless ``plan`` is given) and create (or check) its manifest.
    Raises before writing on mismatch."""
    plan = plan or stage.prepare(cfg, out_dir, inputs)
    for key in stage.STAGE.reads:
        if key in plan.inputs:
            check_input_schemas(Path(plan.inputs[key]))
    extra = {k: v for k, v in plan.extra.items() if not k.startswith("_")}
    own = config_hash(cfg)
    upstream = stage_inputs_hash(stage, plan.inputs)
    init_manifest(
        out_dir,
        stage.STAGE.name,
        to_dict(cfg),
        own,
        plan.num_shards,
        inputs={k: record_path(out_dir, v) for k, v in plan.inputs.items()},
        extra=extra,
        lineage=lineage_hash(own, upstream),
    )
    return plan


def check_input_schemas(stage_dir: Path) -> None:
    """Every committed shard of an input folder has this labelkit's schema version
    (``schemas.io.SchemaVersionError`` otherwise, before anything is written).

    A shard that cannot be read as Parquet and no longer matches its manifest (a
    truncated file) is skipped here: a build redoes it before any reader opens it, and
    a lone stage's reader refuses it with one line (``schemas.errors.DamagedFile``)."""
    data = read_manifest(stage_dir) or {}
    for key, entry in (data.get("shards") or {}).items():
        path = Path(stage_dir) / entry.get("file", "")
        if entry.get("status") != "done" or not path.is_file():
            continue
        try:
            check_schema(path)
        except DamagedFile:
            if not str(key).isdigit() or shard_problem(stage_dir, int(key), data) is None:
                raise


def run_shard(
    stage: ModuleType, cfg: Any, plan: StagePlan, out_dir: Path, index: int
) -> ShardResult:
    """Write one shard of ``stage`` (its module; ``labelkit.executors.run_shard`` takes a
    registered name) unless it is committed; failures are recorded, not raised."""
    data = read_manifest(out_dir)
    if shard_done(out_dir, index, data) and shard_problem(out_dir, index, data) is None:
        entry = data["shards"][str(index)]
        return ShardResult(index, entry["rows"], entry["bytes"], skipped=True)
    t0, c0 = time.perf_counter(), time.process_time()
    stats: dict = {}
    shard_file = getattr(stage, "shard_file", None)
    path = out_dir / shard_file(plan, index) if shard_file else shard_path(out_dir, index)
    write_shard = getattr(stage, "write_shard", None)
    try:
        if write_shard is not None:
            info = write_shard(cfg, plan, index, path, stats)
        else:
            with ShardWriter(path, stage.SCHEMA) as writer:
                writer.write_rows(stage.shard_rows(cfg, plan, index, stats))
            info = writer.info
    except InputError as e:  # a damaged or unusable input: its message says what to do
        err = " ".join(str(e).split())
        record_failure(out_dir, index, err)
        return ShardResult(index, error=err, bad_input=True)
    except Exception:
        err = traceback.format_exc()
        record_failure(out_dir, index, err.strip().splitlines()[-1])
        return ShardResult(index, error=err)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    stats.update(seconds=round(seconds, 3), cpu_seconds=round(cpu, 3))
    commit_shard(out_dir, index, info, stats)
    return ShardResult(index, info.rows, info.bytes, seconds, cpu, stats=stats)


def select_shards(num_shards: int, shard: int | None, every: int | None) -> list[int]:
    """``--shard I`` alone: [I]; with ``--num-shards N``: every s with s % N == I; else all."""
    if shard is None:
        if every is not None:
            raise ValueError("--num-shards needs --shard")
        return list(range(num_shards))
    if shard < 0:
        raise ValueError(f"--shard must be >= 0, got {shard}")
    if every is None:
        if shard >= num_shards:
            raise ValueError(f"--shard {shard} is out of range: this stage has {num_shards} shards")
        return [shard]
    if every <= 0 or shard >= every:
        raise ValueError(f"--shard {shard} --num-shards {every}: need 0 <= shard < num-shards")
    return [s for s in range(num_shards) if s % every == shard]
