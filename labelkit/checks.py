"""Checks of command-line arguments that every command shares, made before anything is
written: output paths (a folder, writable, UTF-8, outside every input), worker counts,
torch devices. Each raises ``UsageError`` with one line naming the flag."""

from __future__ import annotations

import os
from pathlib import Path

from labelkit.errors import UsageError


def check_out(out: Path, flag: str = "--out", reads: tuple | list = ()) -> None:
    """An output folder must be a folder (or not exist yet), writable, named in UTF-8,
    and outside every folder the command reads (``check_not_inside``)."""

    out = Path(out)
    check_utf8(out, flag)
    if out.exists() and not out.is_dir():
        raise UsageError(f"{flag} {out}: is a file; expected a folder (or a new path)")
    check_writable_parent(out, flag)
    check_not_inside(out, reads, flag)


def check_out_file(out: Path, flag: str = "--out", reads: tuple | list = ()) -> None:
    """An output file's path: not a folder, in a folder that exists or can be made and is
    writable, named in UTF-8, and outside every folder the command reads."""
    out = Path(out)
    check_utf8(out, flag)
    if out.is_dir():
        raise UsageError(f"{flag} {out}: is a folder; expected the path of a file")
    check_writable_parent(out, flag)
    check_not_inside(out, reads, flag)


def check_writable_parent(out: Path, flag: str) -> None:
    """The nearest existing folder above ``out`` must be a folder (not a file) that this
    user may write in."""
    parent = out if out.exists() else out.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise UsageError(f"{flag} {out}: {parent} is a file, not a folder; choose another path")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UsageError(f"{flag} {out}: {parent} is not writable; choose a writable folder")


def check_utf8(path: Path, flag: str) -> None:
    """Refuse a path that is not valid UTF-8 (manifests and logs record paths as text)."""
    try:
        str(path).encode("utf-8")
    except UnicodeEncodeError:
        raise UsageError(
            f"{flag} {ascii(str(path))}: the path is not valid UTF-8; choose a UTF-8 name"
        ) from None


def check_not_inside(out: Path, reads, flag: str = "--out") -> None:
    """Refuse an output equal to or inside any folder (or file) the command reads, or
    equal to the build folder of a stage folder it reads: readers of that input would
    then meet the output's files (symlinks are resolved first)."""

    o = Path(os.path.realpath(out))
    for r in reads:
        if r is None:
            continue
        check_utf8(Path(r), "input")
        rr = Path(os.path.realpath(r))
        if o == rr or rr in o.parents:
            raise UsageError(
                f"{flag} {out}: lies inside the input {r}; choose a folder outside every input"
            )
        if (rr / "manifest.json").is_file() and o == rr.parent:
            raise UsageError(
                f"{flag} {out}: is the build folder that holds the input {r}; choose a "
                "folder outside it (or a new stage folder beside the input)"
            )


def check_workers(workers: int | None) -> None:
    if workers is not None and workers < 1:
        raise UsageError(f"--workers {workers}: expected a number of processes >= 1")


def check_device(device: str, flag: str = "--device") -> None:
    """``device`` must name a torch device this machine has (``cpu``, ``cuda``, ``cuda:1``)."""
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise UsageError(
            f"{flag} {device}: not a torch device; expected cpu, cuda or cuda:N"
        ) from None
    if dev.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise UsageError(f"{flag} {device}: no CUDA device on this machine; use --device cpu")
        if dev.index is not None and dev.index >= count:
            raise UsageError(f"{flag} {device}: this machine has {count} CUDA device(s)")
    elif dev.type == "mps":
        if not torch.backends.mps.is_available():
            raise UsageError(f"{flag} {device}: MPS is not available here; use --device cpu")
    elif dev.type != "cpu":
        raise UsageError(f"{flag} {device}: expected cpu, cuda or cuda:N")
