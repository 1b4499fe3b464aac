"""The sub-commands behind ``labelkit.cli``: parse arguments into configs, run, summarise.

Heavy modules (pybullet scenes, torch, ray, httpx engines) are imported inside the
command that needs them, so ``labelkit info`` stays instant and a rendering-only
install never imports torch.
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

from labelkit.checks import (  # noqa: F401  (check_out, check_workers: re-exported)
    check_device,
    check_not_inside,
    check_out,
    check_out_file,
    check_utf8,
    check_workers,
)
from labelkit.config import apply_override, load_config, load_toml
from labelkit.errors import EXIT_FAILED, EXIT_OK, StepFailed, UsageError
from labelkit.extras import require
from labelkit.manifest import format_manifest, read_manifest
from schemas.cache import is_cache
from schemas.errors import InputError
from schemas.io import (
    check_schema,
    iter_samples,
    read_parquet,
    read_sample,
    shard_files,
    unlisted_files,
)


def _section(args: argparse.Namespace, cls, section: str):
    return load_config(cls, args.config, section=section, overrides=args.overrides)


def _sets_key(args: argparse.Namespace, section: str, key: str) -> bool:
    """Whether the config's ``[section]`` or a ``--set`` names the dotted ``key``."""
    data = load_toml(args.config).get(section, {}) if args.config else {}
    data = copy.deepcopy(data)
    for item in args.overrides or []:
        apply_override(data, item)
    *tables, name = key.split(".")
    for table in tables:
        data = data.get(table, {}) if isinstance(data, dict) else {}
    return isinstance(data, dict) and name in data


def cmd_stage(args: argparse.Namespace) -> int:
    """``labelkit STAGE INPUT... [CONFIG] --out DIR``: one registered stage, a chain of one
    through ``labelkit.runner``.

    The config comes from the file and ``--set`` (``STAGE.section``), then from the
    stage's own flags (its module's ``apply_arguments``, a typed hook that returns a new
    config). The stage is planned once (``prepare``): that plan selects the shards of
    ``--shard/--num-shards`` and goes to the runner as it is."""
    from labelkit.runner import run_one
    from labelkit.stages.base import select_shards
    from labelkit.stages.registry import stage_module

    module = stage_module(args.command)
    spec = module.STAGE
    inputs = {key: Path(getattr(args, key)) for key in spec.reads}
    if spec.section is not None:
        cfg = load_config(spec.config, args.config, section=spec.section, overrides=args.overrides)
    else:
        cfg = None
    hook = getattr(module, "apply_arguments", None)
    if hook is not None:
        try:
            cfg = hook(cfg, args)
        except ValueError as e:
            if isinstance(e, InputError):
                raise
            raise UsageError(f"{args.command}: {e}") from None
    if cfg is None:
        cfg = spec.config()
    out = Path(args.out)
    reads = [v for k, v in vars(args).items() if isinstance(v, Path) and k != "out"]
    if getattr(args, "plan", False):
        module.print_plan(cfg, inputs, out)
        return EXIT_OK
    check_out(out, reads=reads)
    check_workers(args.workers)
    plan = module.prepare(cfg, out, inputs)  # checked before anything is written
    try:
        shards = select_shards(plan.num_shards, args.shard, args.num_shards)
    except ValueError as e:
        raise UsageError(str(e)) from None
    report = run_one(
        args.command, cfg, out, inputs, shards=shards, workers=args.workers or 1, plan=plan
    )
    print(report.format())
    return EXIT_FAILED if report.failures else EXIT_OK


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
    """Train in this process, or (``--nproc N``, N > 1) start N through torchrun.

    Under torchrun every process runs this command: each joins the process group, trains
    its share, and rank 0 prints the summary."""
    require("torch", "train")
    from labelkit.ordermind import distributed
    from labelkit.ordermind.train import train
    from labelkit.ordermind.train_config import TrainConfig
    from labelkit.ordermind.train_data import with_cache_scale

    nproc = getattr(args, "nproc", None)
    if nproc is not None and nproc < 1:
        raise UsageError(f"--nproc {nproc}: expected a number of processes >= 1")
    if args.max_steps is not None and args.max_steps <= 0:
        raise UsageError(f"--max-steps {args.max_steps}: expected a number of steps >= 1")
    check_device(args.device)
    check_out(args.out, reads=[args.input, args.config])

    cached = is_cache(args.input)
    if not cached:  # a training cache (labelkit cache) is checked when read
        require_samples(args.input, "train")
    cfg = _section(args, TrainConfig, "train")
    if cached:  # the cache's own image scale, unless the config or --set names one
        cfg = with_cache_scale(args.input, cfg, _sets_key(args, "train", "data.scale"))
    else:
        check_max_objects(args.input, cfg)
    if nproc is not None and nproc > 1 and not distributed.launched_by_torchrun():
        check_nproc(nproc, cfg.data.batch_size, args.device)
        distributed.check_cpu_processes(nproc, args.device)
        check_resume_checkpoint(Path(args.out))  # one line here, not one per process
        return launch_training(nproc, train_argv(args), Path(args.out))
    import torch.distributed as dist

    joined = distributed.init_from_env(args.device)
    rank = dist.get_rank() if dist.is_initialized() else 0
    try:
        result = train(args.input, args.out, cfg, max_steps=args.max_steps, device=args.device)
    except RuntimeError as e:
        if not (joined and distributed.is_communication_error(e)):
            raise
        raise StepFailed(distributed.lost_process_message(e, rank)) from None
    finally:
        if joined:
            distributed.shutdown()
    if rank == 0:
        print(result)
    return EXIT_OK


def check_resume_checkpoint(run: Path) -> None:
    """The checkpoint a run folder would resume from is readable (``UsageError`` else)."""
    from labelkit.ordermind.checkpoint import read_checkpoint
    from labelkit.ordermind.train import LAST_CHECKPOINT

    if (run / LAST_CHECKPOINT).is_file():
        read_checkpoint(run / LAST_CHECKPOINT)


def check_nproc(nproc: int, batch_size: int, device: str) -> None:
    """``--nproc N`` needs a global batch of at least N rows, and N GPUs on cuda."""
    if batch_size < nproc:
        raise UsageError(
            f"--nproc {nproc}: data.batch_size is {batch_size}; the global batch must hold at "
            "least one row per process"
        )
    if device.startswith("cuda"):
        import torch

        have = torch.cuda.device_count()
        if have < nproc:
            raise UsageError(f"--nproc {nproc}: {have} CUDA device(s) visible; one per process")


def train_argv(args: argparse.Namespace) -> list[str]:
    """The ``train`` arguments of ``args`` for the processes torchrun starts (no --nproc)."""
    argv = ["train", str(args.input)]
    if args.config is not None:
        argv.append(str(args.config))
    argv += ["--out", str(args.out), "--device", args.device]
    if args.max_steps is not None:
        argv += ["--max-steps", str(args.max_steps)]
    for item in args.overrides:
        argv += ["--set", item]
    return argv


def launch_training(nproc: int, argv: list[str], out: Path) -> int:
    """Run ``argv`` on ``nproc`` processes; ``StepFailed`` (exit 1) when one failed."""
    from labelkit.ordermind import distributed

    code = distributed.launch(nproc, argv)
    if code == 0:
        return EXIT_OK
    where = checkpoint_step(out / "last.pt")
    raise StepFailed(
        f"training on {nproc} processes stopped (torchrun exit {code}; the failing process "
        f"and its error are reported above); {where}; rerun the same command to resume"
    )


def checkpoint_step(path: Path) -> str:
    """'OUT/last.pt holds step S' (or says there is none yet)."""
    if not path.is_file():
        return f"no checkpoint was written yet ({path})"
    from labelkit.ordermind.checkpoint import read_checkpoint

    try:
        step = read_checkpoint(path)["state"]["step"]
    except Exception as e:  # a damaged file: say so, the rerun will too
        return f"{path} could not be read ({type(e).__name__})"
    return f"{path} holds step {step}"


def check_max_objects(bench: Path, cfg) -> None:
    """Refuse a ``[train] data.max_objects`` below the benchmark's largest object count
    (found from the ``objects`` list lengths, before anything is written)."""
    import pyarrow.compute as pc

    most = 0
    for f in shard_files(bench):
        col = read_parquet(f, columns=["objects"]).column("objects")
        if len(col):
            most = max(most, int(pc.max(pc.list_value_length(col)).as_py() or 0))
    limit = cfg.data.max_objects
    model_limit = cfg.model_config().max_objects
    if most > min(limit, model_limit):
        key = "data.max_objects" if limit <= model_limit else "model_overrides.max_objects"
        raise UsageError(
            f"[train] {key} = {min(limit, model_limit)}: {bench} has samples with {most} "
            f"objects; set it to at least {most}"
        )


def check_checkpoint(path: Path, flag: str = "CHECKPOINT") -> None:
    """A checkpoint must be a file written by ``torch.save`` (a zip archive or a pickle)."""
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"{flag} {path}: no such file (expected a checkpoint from labelkit train)")
    with open(path, "rb") as f:
        head = f.read(4)
    if head != b"PK\x03\x04" and head[:1] != b"\x80":
        raise UsageError(f"{flag} {path}: not a checkpoint (expected a file from labelkit train)")


def check_policies(policies: list[str] | None, where: str = "--policy") -> None:
    """``--policy`` names must be registered policies; ``model:CKPT`` must name a checkpoint.
    A refine suffix (``fit:sph+surface``) is checked when the policy is built."""
    from labelkit.closed_loop.policies import POLICIES, TAKES_ARGUMENT
    from labelkit.picking.surface import split_refine

    for spec in policies or []:
        base, refine = split_refine(spec)
        name, sep, arg = base.partition(":")
        if refine is not None and name in POLICIES and name not in ("fit", "model"):
            raise UsageError(
                f"--policy {spec}: the +{refine} suffix is for image policies "
                "(fit:ORDER, an image model:CKPT); the others aim at ground-truth boxes"
            )
        if name not in POLICIES:
            raise UsageError(
                f"{where} {spec}: unknown policy; expected one of {', '.join(sorted(POLICIES))}"
            )
        if sep and name not in TAKES_ARGUMENT:
            raise UsageError(f"{where} {spec}: '{name}' takes no argument")
        if name == "fit":
            from labelkit.closed_loop.perception import FIT_ORDERS

            if arg.partition(":")[0] not in FIT_ORDERS:
                raise UsageError(
                    f"{where} {spec}: fit takes the order of its boxes, fit:ORDER with ORDER "
                    f"one of {', '.join(FIT_ORDERS)}"
                )
        if name == "model":
            check_checkpoint(Path(arg), flag="--policy model:")
            require("torch", "eval --policy model:")
            from labelkit.ordermind.checkpoint import load_checkpoint

            load_checkpoint(arg)  # refused (weights only, the right kind) before any write


def model_checkpoints(policies: list[str] | None) -> list[Path]:
    """The checkpoint files that ``--policy model:CKPT`` entries name."""
    return [Path(p.partition(":")[2]) for p in policies or [] if p.startswith("model:")]


def cmd_predict(args: argparse.Namespace) -> int:
    require("torch", "predict")
    from labelkit.ordermind.predict import predict

    check_checkpoint(args.checkpoint)
    if not Path(args.input).exists():
        raise UsageError(
            f"{args.input}: no such file or folder (expected benchmark shards or frames)"
        )
    if (Path(args.input) / "manifest.json").is_file():
        require_samples(args.input, "predict")  # a stage folder: it must hold samples
    check_device(args.device)
    check_out(args.out, reads=[args.input, args.checkpoint])
    if args.limit is not None and args.limit < 1:
        raise UsageError(f"--limit {args.limit}: expected a number of samples >= 1")
    result = predict(args.checkpoint, args.input, args.out, device=args.device, limit=args.limit)
    print(result)
    return EXIT_OK


def apply_eval_flags(cfg, args: argparse.Namespace):
    """``--policy``, ``--difficulty``, ``--episodes`` etc. over the ``[eval]`` config: a
    new config (``dataclasses.replace``, checked again), never TOML text."""
    import dataclasses

    changes = {
        "policies": args.policy,
        "difficulties": args.difficulty,
        "episodes": args.episodes,
        "interval": args.interval,
        "workers": args.workers,
        "frames_episodes": args.frames,
        "executor": getattr(args, "executor", None),
        "address": getattr(args, "address", None),
    }
    changes = {k: v for k, v in changes.items() if v is not None}
    if args.record:
        changes["record"] = dataclasses.replace(cfg.record, enabled=True)
    try:
        return dataclasses.replace(cfg, **changes) if changes else cfg
    except ValueError as e:
        raise UsageError(f"eval flags: {e}") from None


def cmd_eval(args: argparse.Namespace) -> int:
    from labelkit.closed_loop.config import EvalConfig
    from labelkit.closed_loop.run import check_episodes
    from labelkit.evaluation import run_eval

    if args.episodes is not None:
        check_episodes(args.episodes, "--episodes")
    check_policies(args.policy)
    check_workers(args.workers)
    if args.address and args.executor != "ray":
        raise UsageError("--address is for --executor ray")
    cfg = apply_eval_flags(
        load_config(EvalConfig, args.config, section="eval", overrides=args.overrides), args
    )
    check_episodes(cfg.episodes, f"{args.config or '[eval]'} episodes")
    check_policies(cfg.policies, f"{args.config or '[eval]'} policies:")
    if args.plan:  # counts and estimates only: nothing is made, not even a policy
        from labelkit.stages.evaluate import print_plan

        print_plan(cfg, {}, args.out)
        return EXIT_OK
    require("plots", "eval")  # the failure chart, drawn after the episodes
    check_out(args.out, reads=[args.config, *model_checkpoints(args.policy)])
    if any(p.startswith("model:") for p in cfg.policies):
        require("torch", "eval --policy model:")
    if cfg.record.enabled:
        require("viz", "eval --record")  # exit 2 with the install command, before any episode
    report = run_eval(cfg, args.out)
    print(report.summary)
    print(report)
    return EXIT_OK


def cmd_study(args: argparse.Namespace) -> int:
    require("plots", "study")
    from labelkit.studies import run_study

    check_workers(args.workers)
    if args.address and args.executor != "ray":
        raise UsageError("--address is for --executor ray")
    if not args.plan:
        check_out(args.out, reads=[args.config])
    if args.mode is not None and args.name not in ("noise",):
        raise UsageError(f"study {args.name}: --mode is for the noise study, got {args.mode!r}")
    return run_study(args)


def require_samples(folder: Path, command: str) -> None:
    """``folder`` must hold sample shards (a generate or benchmark folder), else exit 2."""
    from labelkit.info import require_rows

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
    require_rows(folder, command)


def cmd_show(args: argparse.Namespace) -> int:
    from labelkit.show import has_boxes, show_png, with_annotations

    if args.out is not None:
        check_out_file(args.out, reads=[args.input])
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
    beside = bool(sample.order) and boxes if args.beside is None else args.beside
    out = args.out or Path(f"{sample.sample_id}.png")
    png = show_png(sample, boxes=boxes, beside=beside)  # ranks left, ids right when beside
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(png)
    except OSError as e:  # a read-only or special file system
        raise UsageError(f"--out {out}: cannot be written ({e.strerror})") from None
    print(f"wrote {out}")
    return EXIT_OK


def cmd_view(args: argparse.Namespace) -> int:
    from labelkit.viz.config import ViewConfig
    from labelkit.viz.samples import default_out, spawn_viewer, write_view

    try:
        cfg = ViewConfig(point_stride=args.point_stride, max_points_depth_m=args.max_depth)
    except ValueError as e:
        raise UsageError(f"view: {e}") from None
    out = args.out or default_out(args.input)
    if out.suffix != ".rrd":
        raise UsageError(f"--out {out}: expected a .rrd file name")
    check_out_file(out, reads=[args.input])  # never inside the folder it shows
    summary = write_view(args.input, args.sample_ids, out, cfg)
    print(summary)
    if args.spawn:
        print(spawn_viewer(summary.path)[0])
    return EXIT_OK


def cmd_info(args: argparse.Namespace) -> int:
    root = Path(args.input)
    dirs = (
        [root]
        if (root / "manifest.json").is_file()
        else pipeline_order([p.parent for p in root.glob("*/manifest.json")])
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
    verify = getattr(args, "verify", False)
    problems = [f"damaged: {p}" for p in verify_folders(manifests)] if verify else None
    if problems is not None:
        problems += [f"unlisted: {p}" for p in unlisted_in(manifests)]
        for line in problems:
            print(f"  {line}")
        count = sum(len(m.get("shards") or {}) for m in manifests.values())
        print("verified: every shard" if not problems else f"{len(problems)} problem(s)",
              f"({count} shards in {len(manifests)} folders)")  # fmt: skip
    sys.stdout.flush()
    return EXIT_FAILED if problems else EXIT_OK


def pipeline_order(dirs: list[Path]) -> list[Path]:
    """Stage folders in the order the pipeline runs them (``REGISTRY``: generate, annotate,
    label, aggregate, ...), then by name (``label`` before ``label@HASH``); a folder of
    an unknown stage last."""
    from labelkit.stages.registry import REGISTRY

    stages = list(REGISTRY)

    def key(d: Path) -> tuple[int, str]:
        stage = (read_manifest(d) or {}).get("stage")
        return (stages.index(stage) if stage in stages else len(stages), d.name)

    return sorted(dirs, key=key)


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


def unlisted_in(manifests: dict[Path, dict]) -> list[str]:
    """One line per file under a stage folder's ``data/`` that its manifest does not list
    (readers never read such a file; a copy or an output written inside the folder)."""
    return [
        f"{f}: not listed in {d / 'manifest.json'} (readers ignore it; remove it)"
        for d in manifests
        for f in unlisted_files(d)
    ]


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
