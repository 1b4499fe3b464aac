"""The ``labelkit`` command: one sub-command per registered stage (made from its
``StageSpec``, ``add_stage_commands``), plus ``build``, ``train``, ``predict``, ``eval``,
``study``, ``show``, ``view`` and ``info`` (``labelkit.commands``).

Exit codes (``labelkit.errors``): 0 success; 1 a stage ran but some shards failed (or
``info --verify`` found damage); 2 bad input (arguments, config, paths, stored data,
real frames, credentials: any ``schemas.errors.InputError``) with nothing written; 3 an
unexpected internal error (a bug; the traceback goes to a private log); 130
interrupted.
"""

from __future__ import annotations

import argparse
import logging
import os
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
)
from schemas.errors import InputError

LOG_DIR_ENV = "LABELKIT_LOG_DIR"
"""Where tracebacks of unexpected errors go (default: the per-user ``log_dir()``)."""


SET_EXAMPLES: dict[str, str] = {
    "build": "generate.samples.easy=8",
    "train": "lr=0.0003",
    "eval": "episodes=5",
    "study": "eval.episodes=2",
}
"""The ``--set`` help example of each command that is not a stage (of the whole file for
``build`` and ``study``); a stage's is its module's ``SET_EXAMPLE``. A test runs every one."""


def _add_quiet(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "-q",
        "--quiet",
        action="store_true",
        help="no progress bars and no INFO log lines (as TQDM_DISABLE=1); the summary stays",
    )


def _add_common(
    p: argparse.ArgumentParser, section: str | None, example: str | None = None
) -> None:
    where = f"of the [{section}] section" if section else "of any section of CONFIG"
    eg = f", e.g. --set {example}" if example else ""
    _add_quiet(p)
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=f"override a config field {where}{eg} (repeat the flag; strings in TOML "
        "quotes: --set 'key=\"text\"')",
    )


def _add_executor_args(p: argparse.ArgumentParser) -> None:
    """``--executor`` and ``--address``: where the episodes run (``labelkit.executors``)."""
    p.add_argument(
        "--executor",
        choices=("local", "ray"),
        help="episodes on a local process pool (default) or as Ray tasks",
    )
    p.add_argument("--address", help="Ray cluster address (with --executor ray)")


def _add_shard_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--shard", type=int, help="run only shard I (e.g. $SLURM_ARRAY_TASK_ID)")
    p.add_argument(
        "--num-shards",
        type=int,
        help="with --shard I: run every shard s with s %% N == I (array task I of N)",
    )
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")


def add_stage_commands(sub, only: str | None = None) -> None:
    """One sub-command per registered stage (``labelkit.stages.registry.REGISTRY``).

    Its positional inputs are the keys of ``STAGE.reads``, then the optional config file
    when the stage has a ``STAGE.section``; ``--out`` and the shared shard flags follow,
    and the stage module's ``add_arguments`` adds its own flags (``--plan`` when it
    defines ``print_plan``). ``only``: define just that stage's command in full (the
    others are imported only for ``labelkit --help``), so a command imports one stage."""
    from labelkit.stages.registry import REGISTRY, stage_module

    for name in REGISTRY:
        if only is not None and name != only:
            continue
        module = stage_module(name)
        spec = module.STAGE
        p = sub.add_parser(name, help=spec.help or f"the {name} stage")
        for key, upstream in spec.reads.items():
            p.add_argument(
                key,
                type=Path,
                metavar=key.upper(),
                help=spec.input_help or f"a {upstream} output folder",
            )
        if spec.section is not None:
            p.add_argument(
                "config", nargs="?", type=Path, help=f"TOML config ([{spec.section}] section)"
            )
        p.add_argument("--out", type=Path, required=True, help="output folder (data/, manifest)")
        if hasattr(module, "add_arguments"):
            module.add_arguments(p)
        if hasattr(module, "print_plan"):
            p.add_argument(
                "--plan", action="store_true", help="print what it would do; run nothing"
            )
        _add_shard_args(p)
        if spec.section is not None:
            _add_common(p, spec.section, getattr(module, "SET_EXAMPLE", None))
        else:
            _add_quiet(p)


OTHER_COMMANDS = ("build", "train", "predict", "eval", "study", "show", "view", "info")
"""The commands that are not stages (each has its ``labelkit.commands.cmd_NAME``)."""


def _policy_help() -> str:
    """The ``--policy`` help, from ``labelkit.closed_loop.policies.POLICIES``."""
    from labelkit.closed_loop.policies import POLICIES, TAKES_ARGUMENT

    names = [f"{n}:ARG" if n in TAKES_ARGUMENT else n for n in POLICIES]
    return ", ".join(names).replace("model:ARG", "model:CKPT") + " (repeat the flag)"


def _study_help() -> str:
    """The study names, from ``labelkit.studies.STUDIES``."""
    from labelkit.studies import STUDIES

    return " | ".join(STUDIES)


def command_word(argv: list[str]) -> str | None:
    """The sub-command named in ``argv`` (the first word that is not a global option)."""
    return next((a for a in argv if not a.startswith("-")), None)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The ``labelkit`` parser; ``only`` (a command name) defines just that stage command
    in full, so that running one command does not import every stage module."""
    from labelkit.stages.registry import REGISTRY

    helps = only is None or only in ("eval", "study")  # help made from the registries
    if only is not None and only not in REGISTRY:
        only = "" if only in OTHER_COMMANDS else None  # a typo lists every command
        helps = helps or only is None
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

    add_stage_commands(sub, only)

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
    _add_common(p, None, SET_EXAMPLES["build"])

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
    _add_common(p, "train", SET_EXAMPLES["train"])

    p = sub.add_parser("predict", help="boxes, scores and order from a checkpoint")
    p.add_argument("checkpoint", type=Path)
    p.add_argument("input", type=Path, help="benchmark shards or an RGB-D frame folder")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--device", default="cpu")
    p.add_argument("--limit", type=int, help="at most this many samples")
    _add_quiet(p)

    p = sub.add_parser("eval", help="closed-loop suction picking with replanning")
    p.add_argument("config", nargs="?", type=Path, help="TOML config ([eval] section)")
    p.add_argument("--policy", action="append", help=_policy_help() if helps else None)
    p.add_argument("--difficulty", action="append", choices=("easy", "moderate", "hard"))
    p.add_argument("--episodes", type=int)
    p.add_argument("--interval", type=int, help="replan every K picks (1, 5, 10)")
    p.add_argument("--workers", type=int, help="worker processes (default: [eval] workers)")
    p.add_argument("--frames", type=int, help="write plan-annotated frames of the first N episodes")
    p.add_argument(
        "--record",
        action="store_true",
        help="write a Rerun recording (.rrd) per episode ([eval.record], viz extra)",
    )
    p.add_argument("--out", type=Path, required=True)
    _add_executor_args(p)
    p.add_argument(
        "--plan",
        action="store_true",
        help="print episodes per cell, CPU-hours, wall time and disk; run nothing",
    )
    _add_common(p, "eval", SET_EXAMPLES["eval"])

    p = sub.add_parser("study", help="a paper study as one resumable command (tables and plot)")
    p.add_argument("name", help=_study_help())
    p.add_argument("config", nargs="?", type=Path, help="TOML config of the study")
    p.add_argument("--out", type=Path, required=True, help="study folder (cells are reused)")
    p.add_argument("--mode", help="study-specific variant, e.g. noise --mode flip")
    p.add_argument("--workers", type=int, help="worker processes (default: the study's config)")
    p.add_argument(
        "--nproc", type=int, help="data-parallel processes for each training cell (torchrun)"
    )
    _add_executor_args(p)
    p.add_argument(
        "--plan",
        action="store_true",
        help="print the eval cells' episodes, CPU-hours, wall time and disk; run nothing",
    )
    _add_common(p, None, SET_EXAMPLES["study"])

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
    p.add_argument(
        "--beside",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="draw the box view beside the mask view (default for a sample with an order "
        "and boxes: ranks on the left, object ids on the right)",
    )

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
    _add_quiet(p)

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
    word = command_word(argv)
    parser = build_parser(only=word)
    args = parser.parse_args(argv)
    quiet = getattr(args, "quiet", False)
    if quiet:
        from schemas.progress import QUIET_ENV

        os.environ[QUIET_ENV] = "1"  # this process's bars and those of what it starts
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING if quiet else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    from labelkit import commands

    handler = getattr(commands, f"cmd_{args.command}", None) or commands.cmd_stage
    try:
        return int(handler(args) or EXIT_OK)
    except (InputError, FileNotFoundError, NotADirectoryError) as e:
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
        try:
            where = f"the traceback is in {_write_traceback(args.command, argv)}"
        except OSError as log_error:  # LABELKIT_LOG_DIR unwritable, a full disk
            where = f"the traceback could not be written ({_one_line(log_error)})"
        print(
            f"labelkit {args.command}: internal error: {type(e).__name__}: {_one_line(e)}\n"
            f"  {where} (or rerun with --debug); please report it",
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
