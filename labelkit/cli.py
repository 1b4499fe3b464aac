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
"""Where tracebacks of unexpected errors go (default: the per-user ``log_dir()``)."""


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
    p.add_argument(
        "--nproc",
        type=int,
        help="data-parallel processes (starts torchrun --nproc-per-node N; one GPU each on "
        "cuda); data.batch_size stays the global batch",
    )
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
    p.add_argument(
        "--record",
        action="store_true",
        help="write a Rerun recording (.rrd) per episode ([eval.record], viz extra)",
    )
    p.add_argument("--out", type=Path, required=True)
    _add_common(p)

    p = sub.add_parser("study", help="a paper study as one resumable command (tables and plot)")
    p.add_argument("name", help="main | noise | replanning | loss-weight | ablation | labels")
    p.add_argument("config", nargs="?", type=Path, help="TOML config of the study")
    p.add_argument("--out", type=Path, required=True, help="study folder (cells are reused)")
    p.add_argument("--mode", help="study-specific variant, e.g. noise --mode flip")
    p.add_argument("--workers", type=int, help="worker processes (default: the study's config)")
    p.add_argument(
        "--nproc", type=int, help="data-parallel processes for each training cell (torchrun)"
    )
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

    p = sub.add_parser(
        "view", help="a Rerun recording (.rrd) of a stage folder's samples in 3D (viz extra)"
    )
    p.add_argument("input", type=Path, help="a generate, annotate, label or benchmark folder")
    p.add_argument("sample_ids", nargs="*", metavar="SAMPLE_ID", help="default: every sample")
    p.add_argument("--out", type=Path, help="the .rrd file (default: DIR.rrd beside the folder)")
    p.add_argument("--spawn", action="store_true", help="open the native viewer when installed")
    p.add_argument(
        "--point-stride", type=int, default=2, help="point cloud: every N-th pixel (default 2)"
    )
    p.add_argument(
        "--max-depth", type=float, default=0.0, help="point cloud: drop depth beyond M metres"
    )

    p = sub.add_parser("info", help="print a stage folder's manifest readably")
    p.add_argument("input", type=Path)
    p.add_argument(
        "--verify",
        action="store_true",
        help="check every shard named in the manifests (exists, size, sha256); exit 1 if not",
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    from generators.real.errors import RealDataError
    from labelkit import commands
    from schemas.errors import DataError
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
        DataError,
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
            import traceback

            print(_redact(traceback.format_exc()), file=sys.stderr, end="")
            return EXIT_INTERNAL
        log = _write_traceback(args.command, argv)
        print(
            f"labelkit {args.command}: internal error: {type(e).__name__}: {_one_line(e)}\n"
            f"  the traceback is in {log} (or rerun with --debug); please report it",
            file=sys.stderr,
        )
        return EXIT_INTERNAL


def _one_line(e: BaseException) -> str:
    """The message of ``e`` on one line, credentials in URLs redacted, printable."""
    text = str(e).strip() or type(e).__name__
    text = _redact(" ".join(text.split()))
    return text.encode("utf-8", "backslashreplace").decode("utf-8")


def _redact(text: str) -> str:
    from vlm_clients.urls import redact_urls

    return redact_urls(text)


def log_dir() -> Path:
    """The per-user folder of traceback logs, mode 0700: ``$LABELKIT_LOG_DIR``, else
    ``$XDG_STATE_HOME/labelkit/logs`` (``~/.local/state/labelkit/logs``), else (no
    writable home) ``<tmp>/labelkit-logs-<uid>`` once it is checked to be this user's
    own folder and not a link."""
    import os
    import tempfile

    if os.environ.get(LOG_DIR_ENV):
        return Path(os.environ[LOG_DIR_ENV])
    state = os.environ.get("XDG_STATE_HOME") or os.path.join(
        os.path.expanduser("~"), ".local", "state"
    )
    candidates = [Path(state) / "labelkit" / "logs",
                  Path(tempfile.gettempdir()) / f"labelkit-logs-{os.getuid()}"]  # fmt: skip
    for folder in candidates:
        try:
            folder.mkdir(parents=True, exist_ok=True, mode=0o700)
            st = os.lstat(folder)
        except OSError:
            continue
        if not folder.is_symlink() and st.st_uid == os.getuid():
            os.chmod(folder, 0o700)
            return folder
    raise OSError("no private folder for the traceback log; set LABELKIT_LOG_DIR")


def _write_traceback(command: str, argv: list[str] | None = None) -> Path:
    """Write the current exception's traceback (credentials in URLs redacted) to a new
    log file of mode 0600 in ``log_dir()``; returns its path."""
    import os
    import time
    import traceback

    folder = log_dir()
    folder.mkdir(parents=True, exist_ok=True, mode=0o700)
    path = folder / f"labelkit-{command}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.log"
    words = sys.argv[1:] if argv is None else argv
    text = _redact(f"labelkit {' '.join(words)}\n\n{traceback.format_exc()}")
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8", errors="backslashreplace") as f:
        f.write(text)
    return path


if __name__ == "__main__":
    sys.exit(main())
