"""``labelkit build``: every stage of one config, shard by shard, resumable, reusable.

The stages and how they connect come from ``labelkit.stages.registry``; the shards run
through ``labelkit.runner`` (``generate[i] -> annotate[i] -> label[i]`` chains, then
``aggregate`` once every label shard is committed, then the dataset card).

Layout and reuse. Each stage writes ``OUT/<folder>`` (``generate``, ``annotate``,
``label``, ``benchmark``). Its manifest records ``config_hash`` (its own section) and
``lineage_hash`` (that hash together with the lineage of the stages it reads). A
rebuild reuses every stage folder whose lineage matches; a stage whose section, or an
upstream section, changed gets a new folder beside the old one,
``OUT/<folder>@<lineage[:8]>`` (for example ``label@3f2a9c01`` and
``benchmark@77d0e412`` after a change of ``[label]``). Nothing is deleted: the first
build's folders keep their plain names, later variants carry their hash, and
``labelkit info OUT`` lists them all with what each one reads.

A change of the first stage's section (``[generate]``) leaves nothing to reuse: that
is "another config" and ``--on-change`` decides (``refuse``: exit 2; ``new``: build
into ``OUT-<config hash>``).

Executors: ``local`` (default), a process pool of ``--workers`` processes recycled
every ``recycle_after`` shards; ``ray``, the same shard function as Ray tasks retried
``max_retries`` times (``--address`` joins a cluster). See ``labelkit.executors``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from labelkit.config import ConfigError, apply_override, config_hash, from_dict, load_toml, to_dict
from labelkit.errors import ManifestMismatch, UsageError
from labelkit.manifest import lineage_hash, read_manifest
from labelkit.stages.registry import build_stages, spec

EXTRA_SECTIONS = ("build", "train", "eval", "study")
"""Sections of a build config read by other commands (``train``, ``eval``, ``study``) or
the driver."""


@dataclass
class BuildConfig:
    """The ``[build]`` section (executor and disk settings; none changes the benchmark).

    workers: processes (0 = the machine's cores). recycle_after: shards per worker
    process before it is replaced. max_retries: Ray task retries.
    est_core_seconds_per_sample / est_bytes_per_sample: used by ``--plan`` before any
    shard has run (measured figures in BENCHMARKS.md); later plans use the manifests.
    drop_generate_images: once the benchmark shards holding a generate shard's samples
    are committed and verified, rewrite that generate shard without its image bytes
    (``labelkit.images``): the build then keeps one copy of the images, in the benchmark.
    """

    workers: int = 0
    recycle_after: int = 8
    max_retries: int = 3
    est_core_seconds_per_sample: float = 0.37
    est_bytes_per_sample: float = 0.85e6
    drop_generate_images: bool = False

    def __post_init__(self) -> None:
        if self.workers < 0:
            raise ValueError(f"workers: must be >= 0, got {self.workers}")
        if self.recycle_after < 1:
            raise ValueError(f"recycle_after: must be >= 1, got {self.recycle_after}")
        if self.max_retries < 0:
            raise ValueError(f"max_retries: must be >= 0, got {self.max_retries}")


@dataclass
class BuildOptions:
    config: Path
    out: Path
    executor: str = "local"
    workers: int | None = None
    address: str | None = None
    stages: list[str] | None = None
    plan_only: bool = False
    overrides: list[str] = field(default_factory=list)
    on_change: str = "refuse"
    """What to do when OUT holds a build whose first stage has another config:
    ``refuse`` (exit 2), or ``new`` to build into ``OUT-<config hash>`` instead."""
    progress: bool = True
    configs: StageConfigs | None = None
    """The parsed sections, when the caller has them (a study): then ``config`` only
    names where they came from, and ``overrides`` are not applied again."""


@dataclass
class StageConfigs:
    """Every section of a build config: ``sections[stage]`` (also ``cfgs.label``) and ``build``."""

    sections: dict[str, Any]
    build: BuildConfig

    def __getattr__(self, name: str) -> Any:
        try:
            return self.__dict__["sections"][name]
        except KeyError:
            raise AttributeError(name) from None


def load_stage_configs(path: Path, overrides: list[str]) -> StageConfigs:
    """All sections of a build config; ``--set generate.sim.width=320`` addresses one."""
    data = load_toml(path)
    for item in overrides:
        apply_override(data, item)
    return parse_stage_configs(data, path)


def build_sections() -> list[str]:
    """The config sections a build reads: each built stage's, then ``[build]``."""
    return [spec(n).section for n in build_stages() if spec(n).section] + ["build"]


def parse_stage_configs(data: dict, path: Path | str) -> StageConfigs:
    """The typed sections of the tables ``data`` (read from ``path``, named in errors)."""
    stages = build_stages()
    known = [spec(n).section for n in stages] + list(EXTRA_SECTIONS)
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ConfigError(f"{path}: unknown section [{unknown[0]}]; expected {sorted(known)}")
    sections = {
        n: from_dict(spec(n).config, data.get(spec(n).section, {}), where=f"{path} [{n}]")
        for n in stages
    }
    build = from_dict(BuildConfig, data.get("build", {}), where=f"{path} [build]")
    return StageConfigs(sections, build)


def lineages(cfgs: StageConfigs) -> dict[str, str]:
    """stage -> the ``lineage_hash`` its folder will carry (``labelkit.manifest``)."""
    out: dict[str, str] = {}
    for name in build_stages():
        s = spec(name)
        out[name] = lineage_hash(
            config_hash(cfgs.sections[name]), {k: out[up] for k, up in s.reads.items()}
        )
    return out


def stage_folders(cfgs: StageConfigs, out: Path) -> dict[str, Path]:
    """stage -> its folder in ``out``: the one whose manifest has the stage's lineage, else
    the plain name when free, else ``<folder>@<lineage[:8]>`` (see the module docstring)."""
    folders = {}
    for name, lineage in lineages(cfgs).items():
        plain = out / spec(name).folder
        candidates = [plain, *sorted(out.glob(f"{spec(name).folder}@*"))]
        match = next((d for d in candidates if _lineage_of(d) == lineage), None)
        if match is None:
            match = plain if read_manifest(plain) is None else out / f"{plain.name}@{lineage[:8]}"
        folders[name] = match
    return folders


def build_folders(opts: BuildOptions) -> dict[str, Path]:
    """stage -> the folder ``run_build(opts)`` writes (or reused) for it, e.g.
    ``build_folders(opts)["aggregate"]`` is the benchmark (``OUT/benchmark`` or
    ``OUT/benchmark@<hash>``). For callers such as the studies."""
    return stage_folders(_configs(opts), opts.out)


def _configs(opts: BuildOptions) -> StageConfigs:
    return opts.configs or load_stage_configs(opts.config, opts.overrides)


def _lineage_of(folder: Path) -> str | None:
    data = read_manifest(folder) if folder.is_dir() else None
    if data is None:
        return None
    return data.get("lineage_hash") or data.get("config_hash")


def _check_root(cfgs: StageConfigs, opts: BuildOptions) -> None:
    """A build folder whose first stage holds another config: refuse, or move to OUT-<hash>."""
    root = build_stages()[0]
    plain = opts.out / spec(root).folder
    found = _lineage_of(plain)
    if found is None or found == lineages(cfgs)[root]:
        return
    if opts.on_change == "new":
        digest = config_hash(to_dict(cfgs.sections))[:8]
        opts.out = opts.out.with_name(f"{opts.out.name}-{digest}")
        print(f"{opts.config}: [{spec(root).section}] changed; building into {opts.out}")
        return
    raise ManifestMismatch(
        f"{plain / 'manifest.json'}: this folder holds the '{root}' output of config {found}, "
        f"not of this config's [{spec(root).section}] ({lineages(cfgs)[root]}), so nothing "
        "can be reused. Use another --out folder, --on-change new, or delete this one."
    )


def _check_physics_source(cfgs: StageConfigs, config: Path) -> None:
    """The physics labeller needs simulated scenes: refuse a real-frame build up front."""
    generate, label = cfgs.sections.get("generate"), cfgs.sections.get("label")
    physical = [lab.name for lab in getattr(label, "labelers", []) if lab.physical]
    if physical and getattr(generate, "source", "sim") != "sim":
        raise UsageError(
            f'{config}: [label] labeller {physical[0]!r} has provider = "physics", which '
            f"tries picks in simulation, but [generate] source = {generate.source!r}; the "
            "physics labeller works on simulated scenes only"
        )


def run_build(opts: BuildOptions) -> int:
    """Build (or resume, or extend) ``opts.out`` from ``opts.config``; returns the exit code."""
    from labelkit.executors import make_executor
    from labelkit.plan import format_plan
    from labelkit.runner import StageRun, run_chain

    cfgs = _configs(opts)
    order = build_stages()
    stages = opts.stages or order
    bad = [s for s in stages if s not in order]
    if bad:
        raise ConfigError(
            f"--stages: unknown stage {bad[0]!r}; expected some of {', '.join(order)}"
        )
    _check_physics_source(cfgs, opts.config)
    if opts.plan_only:
        print(format_plan(cfgs, opts.out))
        return 0
    _check_root(cfgs, opts)
    folders = stage_folders(cfgs, opts.out)
    runs = [
        StageRun(
            name,
            cfgs.sections[name],
            folders[name],
            {key: folders[up] for key, up in spec(name).reads.items()},
        )
        for name in order
        if name in stages
    ]
    workers = opts.workers or cfgs.build.workers or os.cpu_count() or 1
    executor = make_executor(
        opts.executor,
        workers,
        opts.address,
        max_retries=cfgs.build.max_retries,
        recycle_after=cfgs.build.recycle_after,
    )
    on_commit = None
    if cfgs.build.drop_generate_images and "aggregate" in stages:
        from labelkit.images import ImageDropper

        on_commit = ImageDropper(folders["generate"], folders["aggregate"])
    try:
        report = run_chain(runs, executor, progress=opts.progress, on_commit=on_commit)
    except KeyboardInterrupt:
        executor.terminate()  # Ctrl-C: end the workers now, not after their shards
        raise
    finally:
        executor.close()
    if on_commit is not None:
        aggregate = next(r for r in report.runs if r.name == "aggregate")
        if aggregate.plan is not None:
            on_commit.sweep(aggregate)
    report.title = f"\nbuild summary ({opts.out})"
    if on_commit is not None and on_commit.dropped:
        report.notes.append(on_commit.describe())
    print(report.format())
    return 1 if report.failures else 0
