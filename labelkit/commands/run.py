"""``stage`` commands, ``build``, ``eval`` and ``study``: parse the flags into configs, plan,
run on the runner, summarise."""

from __future__ import annotations

import argparse
from pathlib import Path

from labelkit.checks import check_out, check_workers
from labelkit.commands.common import check_checkpoint
from labelkit.config import load_config
from labelkit.errors import EXIT_FAILED, EXIT_OK, UsageError
from labelkit.extras import require
from schemas.errors import InputError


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
