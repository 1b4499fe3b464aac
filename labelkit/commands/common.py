"""What several commands check and read: their config section, whether a flag set a key,
a checkpoint and a folder of samples (each check raises a one-line ``UsageError``)."""

from __future__ import annotations

import argparse
import copy
from pathlib import Path

from labelkit.config import apply_override, load_config, load_toml
from labelkit.errors import UsageError
from schemas.io import check_schema, shard_files


def section_config(args: argparse.Namespace, cls, section: str):
    """The ``[section]`` of ``args.config`` as ``cls``, with the ``--set`` overrides applied."""
    return load_config(cls, args.config, section=section, overrides=args.overrides)


def sets_key(args: argparse.Namespace, section: str, key: str) -> bool:
    """Whether the config's ``[section]`` or a ``--set`` names the dotted ``key``."""
    data = load_toml(args.config).get(section, {}) if args.config else {}
    data = copy.deepcopy(data)
    for item in args.overrides or []:
        apply_override(data, item)
    *tables, name = key.split(".")
    for table in tables:
        data = data.get(table, {}) if isinstance(data, dict) else {}
    return isinstance(data, dict) and name in data


def check_checkpoint(path: Path, flag: str = "CHECKPOINT") -> None:
    """A checkpoint must be a file written by ``torch.save`` (a zip archive or a pickle)."""
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"{flag} {path}: no such file (expected a checkpoint from labelkit train)")
    with open(path, "rb") as f:
        head = f.read(4)
    if head != b"PK\x03\x04" and head[:1] != b"\x80":
        raise UsageError(f"{flag} {path}: not a checkpoint (expected a file from labelkit train)")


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
