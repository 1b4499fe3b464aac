"""The ``labelkit`` command: one sub-command per stage, plus ``show`` and ``info``.

Exit codes: 0 success, 1 a stage ran but some shards failed, 2 bad input (config,
paths, arguments) with nothing written.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from labelkit import __version__
from labelkit.errors import (
    EXIT_BAD_INPUT,
    EXIT_FAILED,
    EXIT_INTERNAL,
    EXIT_INTERRUPTED,
    EXIT_OK,
    StepFailed,
    UsageError,
)

LOG_DIR_ENV = "LABELKIT_LOG_DIR"
"""Where tracebacks of unexpected errors go (default: ``<tmp>/labelkit-logs``)."""


def _add_common(p: argparse.ArgumentParser, config_optional: bool = True) -> None:
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config field of this stage's section, e.g. --set sim.width=320",
    )


def _add_shard_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--shard", type=int, help="run only shard I (e.g. $SLURM_ARRAY_TASK_ID)")
    p.add_argument(
        "--num-shards",
        type=int,
        help="with --shard I: run every shard s with s %% N == I (array task I of N)",
    )
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="labelkit",
        description="Build, label and consume the Manipulation Ordering Benchmark.",
    )
    parser.add_argument("--version", action="version", version=f"labelkit {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument(
        "--debug", action="store_true", help="print the traceback of an unexpected error"
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("generate", help="render simulated clutter scenes (or import real frames)")
    p.add_argument("config", nargs="?", type=Path, help="TOML config ([generate] section)")
    p.add_argument(
        "--out", type=Path, required=True, help="output folder (writes OUT/data, manifest)"
    )
    p.add_argument("--from-real", type=Path, help="import real RGB-D frames from this folder")
    _add_shard_args(p)
    _add_common(p)

    p = sub.add_parser("annotate", help="boxes, spatial priors and attributes for every sample")
    p.add_argument("input", type=Path, help="a generate output folder")
    p.add_argument("config", nargs="?", type=Path, help="TOML config ([annotate] section)")
    p.add_argument("--out", type=Path, required=True)
    _add_shard_args(p)
    _add_common(p)

    p = sub.add_parser("label", help="K order labels per sample from VLMs or the offline labeller")
    p.add_argument(
        "input", type=Path, help="an annotate folder, or a benchmark folder (relabel its scenes)"
    )
    p.add_argument("config", nargs="?", type=Path, help="TOML config ([label] section)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--provider", help="openai | anthropic | gemini | offline (overrides config)")
    p.add_argument("--base-url")
    p.add_argument("--model")
    p.add_argument("--api-key-env", help="NAME of the environment variable holding the key")
    p.add_argument("--samples", type=int, help="labels per sample (K)")
    p.add_argument("--concurrency", type=int)
    p.add_argument("--plan", action="store_true", help="print requests, tokens, cost; send nothing")
    _add_shard_args(p)
    _add_common(p)

    p = sub.add_parser("aggregate", help="Plackett-Luce consensus and the benchmark export")
    p.add_argument("input", type=Path, help="a label output folder")
    p.add_argument("config", nargs="?", type=Path, help="TOML config ([aggregate] section)")
    p.add_argument("--out", type=Path, required=True)
    _add_shard_args(p)
    _add_common(p)

    p = sub.add_parser(
        "noise", help="perturb a fraction of pairwise orders of a benchmark's labels"
    )
    p.add_argument("input", type=Path, help="a benchmark folder")
    p.add_argument("--ratio", type=float, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--mode",
        choices=("flip", "randomize"),
        default="flip",
        help="flip reverses each chosen pair; randomize re-draws it (the noise study's reading)",
    )
    p.add_argument("--out", type=Path, required=True)

    p = sub.add_parser("build", help="all stages of a config, shard by shard, resumable")
    p.add_argument("config", type=Path)
    p.add_argument("--out", type=Path, help="build folder (default out/<config name>)")
    p.add_argument("--executor", choices=("local", "ray"), default="local")
    p.add_argument("--workers", type=int, help="worker processes (default: the cores)")
    p.add_argument("--address", help="Ray cluster address (with --executor ray)")
    p.add_argument("--stages", help="comma-separated subset, e.g. generate,annotate")
    p.add_argument("--plan", action="store_true", help="print shards, samples, cost; run nothing")
    p.add_argument(
        "--on-change",
        choices=("refuse", "new"),
        default="refuse",
        help="OUT holds another config's build: refuse (default) or build into OUT-<hash>",
    )
    _add_common(p)

    p = sub.add_parser("train", help="train the reference OrderMind model on a benchmark")
    p.add_argument("input", type=Path, help="a benchmark folder")
    p.add_argument("config", nargs="?", type=Path, help="TOML config ([train] section)")
    p.add_argument("--out", type=Path, required=True, help="run folder (checkpoints, metrics.csv)")
    p.add_argument("--max-steps", type=int)
    p.add_argument("--device", default="cpu")
    _add_common(p)

    p = sub.add_parser("predict", help="boxes, scores and order from a checkpoint")
    p.add_argument("checkpoint", type=Path)
    p.add_argument("input", type=Path, help="benchmark shards or an RGB-D frame folder")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--device", default="cpu")
    p.add_argument("--limit", type=int, help="at most this many samples")

    p = sub.add_parser("eval", help="closed-loop suction picking with replanning")
    p.add_argument("config", nargs="?", type=Path, help="TOML config ([eval] section)")
    p.add_argument("--policy", action="append", help="sph, random, distance, vlm, model:CKPT")
    p.add_argument("--difficulty", action="append", choices=("easy", "moderate", "hard"))
    p.add_argument("--episodes", type=int)
    p.add_argument("--interval", type=int, help="replan every K picks (1, 5, 10)")
    p.add_argument("--workers", type=int)
    p.add_argument("--frames", type=int, help="write plan-annotated frames of the first N episodes")
    p.add_argument("--out", type=Path, required=True)
    _add_common(p)

    p = sub.add_parser("study", help="a paper study as one resumable command (tables and plot)")
    p.add_argument("name", help="main | noise | replanning | loss-weight | ablation | labels")
    p.add_argument("config", nargs="?", type=Path, help="TOML config of the study")
    p.add_argument("--out", type=Path, required=True, help="study folder (cells are reused)")
    p.add_argument("--mode", help="study-specific variant, e.g. noise --mode flip")
    p.add_argument("--workers", type=int, help="worker processes (default: the study's config)")
    _add_common(p)

    p = sub.add_parser("cache", help="decoded, resized training arrays for fast loading")
    p.add_argument("input", type=Path, help="a benchmark folder")
    p.add_argument("--scale", type=float, default=0.5, help="resize factor (default 0.5)")
    p.add_argument("--out", type=Path, required=True)
    _add_shard_args(p)

    p = sub.add_parser("show", help="write a PNG of one sample with boxes, ids and order")
    p.add_argument("input", type=Path, help="a scenes, annotated or benchmark folder")
    p.add_argument("sample_id", nargs="?", help="default: the first sample")
    p.add_argument("--out", type=Path, help="PNG path (default: SAMPLE_ID.png)")
    p.add_argument(
        "--boxes",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="draw the 3D boxes as wireframes with id and height (default: wherever boxes exist)",
    )
    p.add_argument("--beside", action="store_true", help="draw the box view beside the mask view")

    p = sub.add_parser("info", help="print a stage folder's manifest readably")
    p.add_argument("input", type=Path)
    p.add_argument(
        "--verify",
        action="store_true",
        help="check every shard named in the manifests (exists, size, sha256); exit 1 if not",
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    from generators.real.errors import RealDataError
    from labelkit import commands
    from schemas.io import SchemaVersionError

    handler = getattr(commands, f"cmd_{args.command}")
    try:
        return int(handler(args) or EXIT_OK)
    except (
        UsageError,
        FileNotFoundError,
        NotADirectoryError,
        SchemaVersionError,
        RealDataError,
    ) as e:
        print(f"labelkit {args.command}: error: {_one_line(e)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except StepFailed as e:
        print(f"labelkit {args.command}: error: {_one_line(e)}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print(f"labelkit {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as e:
        if args.debug:
            raise
        log = _write_traceback(args.command)
        print(
            f"labelkit {args.command}: internal error: {type(e).__name__}: {_one_line(e)}\n"
            f"  the traceback is in {log} (or rerun with --debug); please report it",
            file=sys.stderr,
        )
        return EXIT_INTERNAL


def _one_line(e: BaseException) -> str:
    text = str(e).strip() or type(e).__name__
    return " ".join(text.split())


def _write_traceback(command: str) -> Path:
    """Write the current exception's traceback to a new log file; returns its path."""
    import os
    import tempfile
    import time
    import traceback

    folder = Path(os.environ.get(LOG_DIR_ENV) or Path(tempfile.gettempdir()) / "labelkit-logs")
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"labelkit-{command}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.log"
    path.write_text(f"labelkit {' '.join(sys.argv[1:])}\n\n{traceback.format_exc()}")
    return path


if __name__ == "__main__":
    sys.exit(main())
