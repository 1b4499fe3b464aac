"""The sub-commands behind ``labelkit.cli``: parse arguments into configs, run, summarise.

Heavy modules (pybullet scenes, torch, ray, httpx engines) are imported inside the
command that needs them, so ``labelkit info`` stays instant and a rendering-only
install never imports torch.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from labelkit.config import load_config
from labelkit.errors import EXIT_FAILED, EXIT_OK, UsageError
from labelkit.manifest import format_manifest, read_manifest


def _section(args: argparse.Namespace, cls, section: str):
    return load_config(cls, args.config, section=section, overrides=args.overrides)


def check_out(out: Path, flag: str = "--out") -> None:
    """An output folder must be a folder (or not exist yet) and writable."""
    import os

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"{flag} {out}: is a file; expected a folder (or a new path)")
    parent = out
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not os.access(parent, os.W_OK):
        raise UsageError(f"{flag} {out}: {parent} is not writable; choose a writable folder")


def check_workers(workers: int | None) -> None:
    if workers is not None and workers < 1:
        raise UsageError(f"--workers {workers}: expected a number of processes >= 1")


def _run(stage_name: str, cfg, out: Path, inputs: dict[str, Path], args) -> int:
    """One stage as a chain of one through ``labelkit.runner``."""
    from labelkit.runner import run_one
    from labelkit.stages.base import select_shards
    from labelkit.stages.registry import stage_module

    check_out(out)
    check_workers(getattr(args, "workers", None))
    num_shards = stage_module(stage_name).prepare(cfg, Path(out), inputs).num_shards
    try:
        shards = select_shards(
            num_shards, getattr(args, "shard", None), getattr(args, "num_shards", None)
        )
    except ValueError as e:
        raise UsageError(str(e)) from None
    workers = getattr(args, "workers", 1) or 1
    report = run_one(stage_name, cfg, Path(out), inputs, shards=shards, workers=workers)
    print(report.format())
    return EXIT_FAILED if report.failures else EXIT_OK


def cmd_generate(args: argparse.Namespace) -> int:
    from labelkit.stages.generate import GenerateConfig

    if args.from_real is not None:
        args.overrides = [*args.overrides, "source=real", f'real_dir="{args.from_real}"']
    cfg = _section(args, GenerateConfig, "generate")
    return _run("generate", cfg, args.out, {}, args)


def cmd_annotate(args: argparse.Namespace) -> int:
    from labelkit.stages.annotate import AnnotateConfig

    cfg = _section(args, AnnotateConfig, "annotate")
    return _run("annotate", cfg, args.out, {"scenes": args.input}, args)


def apply_label_flags(cfg, args: argparse.Namespace):
    """``--provider``, ``--model`` etc. override the ``[label]`` config for every labeller."""
    from vlm_clients.config import apply_overrides
    from vlm_clients.providers import PROVIDERS

    known = ["offline", "physics", *PROVIDERS]
    if args.provider is not None and args.provider not in known:
        raise UsageError(f"--provider {args.provider}: unknown; expected one of {', '.join(known)}")
    samples = args.samples
    if args.provider == "physics" and samples is None:
        samples = 1  # one deterministic ranking per sample
    for flag in ("samples", "concurrency"):
        value = getattr(args, flag)
        if value is not None and value < 1:
            raise UsageError(f"--{flag} {value}: expected an integer >= 1")
    try:
        return apply_overrides(
            cfg,
            provider=args.provider,
            base_url=args.base_url,
            model=args.model,
            api_key_env=args.api_key_env,
            samples=samples,
            concurrency=args.concurrency,
        )
    except ValueError as e:
        raise UsageError(f"label flags: {e}") from None


def cmd_label(args: argparse.Namespace) -> int:
    from labelkit.stages.label import LabelStageConfig, print_plan

    cfg = apply_label_flags(_section(args, LabelStageConfig, "label"), args)
    if args.plan:
        print_plan(cfg, args.input, args.out)
        return EXIT_OK
    return _run("label", cfg, args.out, {"annotated": args.input}, args)


def cmd_aggregate(args: argparse.Namespace) -> int:
    from labelkit.stages.aggregate import AggregateConfig

    cfg = _section(args, AggregateConfig, "aggregate")
    return _run("aggregate", cfg, args.out, {"labels": args.input}, args)


def cmd_noise(args: argparse.Namespace) -> int:
    from labelkit.noise import NoiseConfig
    from labelkit.stages.noise import NoiseStageConfig

    try:
        cfg = NoiseStageConfig(noise=NoiseConfig(ratio=args.ratio, seed=args.seed, mode=args.mode))
    except ValueError as e:
        raise UsageError(str(e)) from None
    return _run("noise", cfg, args.out, {"benchmark": args.input}, args)


def cmd_build(args: argparse.Namespace) -> int:
    from labelkit.build import BuildOptions, run_build

    check_workers(args.workers)
    if args.out is not None and not args.plan:
        check_out(args.out)
    opts = BuildOptions(
        config=args.config,
        out=args.out or Path("out") / Path(args.config).stem,
        executor=args.executor,
        workers=args.workers,
        address=args.address,
        stages=args.stages.split(",") if args.stages else None,
        plan_only=args.plan,
        overrides=args.overrides,
        on_change=args.on_change,
    )
    return run_build(opts)


def cmd_train(args: argparse.Namespace) -> int:
    from labelkit.ordermind.train import TrainConfig, train

    require_samples(args.input, "train")
    cfg = _section(args, TrainConfig, "train")
    result = train(args.input, args.out, cfg, max_steps=args.max_steps, device=args.device)
    print(result)
    return EXIT_OK


def check_checkpoint(path: Path, flag: str = "CHECKPOINT") -> None:
    """A checkpoint must be a file written by ``torch.save`` (a zip archive or a pickle)."""
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"{flag} {path}: no such file (expected a checkpoint from labelkit train)")
    with open(path, "rb") as f:
        head = f.read(4)
    if head != b"PK\x03\x04" and head[:1] != b"\x80":
        raise UsageError(f"{flag} {path}: not a checkpoint (expected a file from labelkit train)")


def check_policies(policies: list[str] | None) -> None:
    """``--policy`` names must be registered policies; ``model:CKPT`` must name a checkpoint."""
    from labelkit.closed_loop.policies import POLICIES, TAKES_ARGUMENT

    for spec in policies or []:
        name, sep, arg = spec.partition(":")
        if name not in POLICIES:
            raise UsageError(
                f"--policy {spec}: unknown policy; expected one of {', '.join(sorted(POLICIES))}"
            )
        if sep and name not in TAKES_ARGUMENT:
            raise UsageError(f"--policy {spec}: '{name}' takes no argument")
        if name == "model":
            check_checkpoint(Path(arg), flag="--policy model:")


def cmd_predict(args: argparse.Namespace) -> int:
    from labelkit.ordermind.predict import predict

    check_checkpoint(args.checkpoint)
    if not Path(args.input).exists():
        raise UsageError(
            f"{args.input}: no such file or folder (expected benchmark shards or frames)"
        )
    if (Path(args.input) / "manifest.json").is_file():
        require_samples(args.input, "predict")  # a stage folder: it must hold samples
    check_out(args.out)
    result = predict(args.checkpoint, args.input, args.out, device=args.device, limit=args.limit)
    print(result)
    return EXIT_OK


def cmd_eval(args: argparse.Namespace) -> int:
    from labelkit.closed_loop.config import EvalConfig
    from labelkit.closed_loop.run import run_eval

    check_policies(args.policy)
    check_out(args.out)
    overrides = list(args.overrides)
    if args.policy:
        overrides.append("policies=" + json.dumps(args.policy))
    if args.difficulty:
        overrides.append("difficulties=" + json.dumps(args.difficulty))
    for name in ("episodes", "interval", "workers"):
        if getattr(args, name) is not None:
            overrides.append(f"{name}={getattr(args, name)}")
    if args.frames is not None:
        overrides.append(f"frames_episodes={args.frames}")
    cfg = load_config(EvalConfig, args.config, section="eval", overrides=overrides)
    report = run_eval(cfg, args.out)
    print(report)
    return EXIT_OK


def cmd_study(args: argparse.Namespace) -> int:
    from labelkit.studies import run_study

    check_workers(args.workers)
    if args.mode is not None and args.name not in ("noise",):
        raise UsageError(f"study {args.name}: --mode is for the noise study, got {args.mode!r}")
    return run_study(args)


def cmd_cache(args: argparse.Namespace) -> int:
    from labelkit.cache import cmd_cache as run_cache

    return run_cache(args)


def require_samples(folder: Path, command: str) -> None:
    """``folder`` must hold sample shards (a generate or benchmark folder), else exit 2."""
    from schemas.io import check_schema, shard_files

    folder = Path(folder)
    if not folder.exists():
        raise UsageError(f"{folder}: no such folder")
    files = shard_files(folder)
    try:
        check_schema(files[0], kind="sample")
    except Exception as e:
        raise UsageError(
            f"{folder}: `labelkit {command}` needs a scenes or benchmark folder ({e})"
        ) from None


def cmd_show(args: argparse.Namespace) -> int:
    from labelkit.show import has_boxes, render_sample_png, with_annotations
    from schemas.io import iter_samples, read_sample

    scenes, annotated = with_annotations(Path(args.input))
    require_samples(scenes, "show")
    if args.sample_id:
        try:
            sample = read_sample(scenes, args.sample_id)
        except KeyError:
            raise UsageError(f"{args.input}: no sample {args.sample_id!r}") from None
    else:
        sample = next(iter_samples(scenes))
    if annotated is not None:
        sample = annotated(sample)
    boxes = has_boxes(sample) if args.boxes is None else args.boxes
    out = args.out or Path(f"{sample.sample_id}.png")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(render_sample_png(sample, boxes=boxes, beside=args.beside))
    print(f"wrote {out}")
    return EXIT_OK


def cmd_info(args: argparse.Namespace) -> int:
    root = Path(args.input)
    dirs = (
        [root]
        if (root / "manifest.json").is_file()
        else sorted(p.parent for p in root.glob("*/manifest.json"))
    )
    if not dirs:
        raise FileNotFoundError(f"{root}: no manifest.json here or in its sub-folders")
    manifests = {d: read_manifest(d) for d in dirs}
    if len(dirs) > 1:
        print(format_build_folder(root, manifests))
    from labelkit.info import folder_details

    for d, data in manifests.items():
        print(format_manifest(data, d))
        details = folder_details(d, data)
        if details:
            print(details)
        audit_text = _label_audit_text(d)
        if audit_text:
            print(audit_text)
    problems = verify_folders(manifests) if getattr(args, "verify", False) else None
    if problems is not None:
        for line in problems:
            print(f"  damaged: {line}")
        count = sum(len(m.get("shards") or {}) for m in manifests.values())
        print("verified: every shard" if not problems else f"{len(problems)} problem(s)",
              f"({count} shards in {len(manifests)} folders)")  # fmt: skip
    sys.stdout.flush()
    return EXIT_FAILED if problems else EXIT_OK


def _label_audit_text(folder: Path) -> str:
    """Agreement by labeller and the physics audit of a benchmark folder, from the
    ``label_audit.json`` its card wrote ("" when it has none; one line when unreadable)."""
    from labelkit.audit import format_label_audit, read_label_audit

    try:
        audit = read_label_audit(folder)
    except ValueError as e:
        return f"  label audit      {e}"
    return "" if audit is None else format_label_audit(audit)


def verify_folders(manifests: dict[Path, dict]) -> list[str]:
    """One line per committed shard that is missing, of another size, or changed."""
    from labelkit.manifest import shard_problem

    problems = []
    for d, data in manifests.items():
        for key, entry in sorted((data.get("shards") or {}).items(), key=lambda kv: int(kv[0])):
            if entry.get("status") != "done":
                continue
            problem = shard_problem(d, int(key), data)
            if problem is not None:
                problems.append(f"{problem} ('{data.get('stage')}' shard {key})")
    return problems


def _reads_of(stage: str | None) -> list[str]:
    from labelkit.stages.registry import REGISTRY, spec

    return list(spec(stage).reads) if stage in REGISTRY else []


def format_build_folder(root: Path, manifests: dict[Path, dict]) -> str:
    """The stage folders of a build folder, each with its stage and what it reads:
    ``label@<hash>`` beside ``label`` is a second labelling of the same scenes."""
    lines = [f"build folder {root}: {len(manifests)} stage folders"]
    for d, data in manifests.items():
        inputs = data.get("inputs") or {}
        keys = _reads_of(data.get("stage"))
        reads = [Path(inputs[k]).name for k in keys if k in inputs]
        lines.append(
            f"  {d.name:<20} {data.get('stage', '?'):<10} lineage {str(data.get('lineage_hash'))[:8]}"
            + (f"  reads {reads[0]}" if reads else "")
        )
    return "\n".join(lines) + "\n"
