"""``train`` (one process or ``--nproc`` ranks) and ``predict``: their checks before any
work, the launch, the summary."""

from __future__ import annotations

import argparse
from pathlib import Path

from labelkit.checks import check_device, check_out
from labelkit.commands.common import check_checkpoint, require_samples, section_config, sets_key
from labelkit.errors import EXIT_OK, StepFailed, UsageError
from labelkit.extras import require
from schemas.cache import is_cache
from schemas.io import read_parquet, shard_files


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
    cfg = section_config(args, TrainConfig, "train")
    if cached:  # the cache's own image scale, unless the config or --set names one
        cfg = with_cache_scale(args.input, cfg, sets_key(args, "train", "data.scale"))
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
