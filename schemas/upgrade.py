"""Upgrade a stage folder or benchmark written with schema 1.x or an older 2.x to the current schema.

    python -m schemas.upgrade OLD_DIR NEW_DIR

Schema 2.0 changed one thing: the image columns (``rgb``, ``depth``, ``instances``) hold
``{"bytes": png, "path": null}`` (``schemas.arrow.IMAGE_STRUCT``, Hugging Face's
``Image()`` storage) instead of bare PNG bytes. The upgrade rewrites every Parquet file
under ``OLD_DIR`` into the same path under ``NEW_DIR`` with the same rows and the same
PNG bytes (nothing is decoded), copies every other file, updates ``manifest.json``
(schema version, each shard's bytes and sha256) and adds the ``dataset_info`` block to
a dataset card's front matter. ``OLD_DIR`` is never modified. A file of an older minor
version of the current major (2.0 before 2.3) is rewritten too, its added fields null,
so that every file of ``NEW_DIR`` carries the version the upgrade reports; a file
already at the current version is copied byte for byte, and the summary counts both.

``OLD_DIR`` is a shared file like any dataset, so the upgrade reads only what it knows:
``OLD_DIR`` must be a labelkit stage folder (a ``manifest.json`` with a ``stage`` and
its ``shards``); the Parquet files copied are exactly those the manifest lists, plus
the card (``README.md``), ``splits.json``, ``label_audit.json`` and the card's
``figures/*.png``. Every other file (a response cache, a stray file) stays behind.
A symlink anywhere under ``OLD_DIR`` is refused, never followed (files are opened with
``O_NOFOLLOW``), and the new files are created with the default permissions of the
user who runs the upgrade. ``NEW_DIR`` may not lie inside ``OLD_DIR``.
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from schemas.arrow import (
    IMAGE_COLUMNS,
    IMAGE_STRUCT,
    SCHEMA_VERSION,
    SCHEMA_VERSION_KEY,
    SCHEMAS,
    TABLE_KIND_KEY,
    missing_since,
)
from schemas.errors import InputError
from schemas.hf import features_yaml
from schemas.io import UPGRADABLE_MAJORS, ShardWriter, sha256_file

MANIFEST = "manifest.json"
CARD = "README.md"
METADATA_FILES = ("splits.json", "label_audit.json")
"""Other files of a benchmark folder that are copied as they are."""
FIGURES = "figures"
"""The card's figures: ``FIGURES/*.png`` are copied as they are."""


class UpgradeError(InputError):
    """``OLD_DIR`` is not a stage folder this upgrade reads, or holds a symlink."""


def upgrade_table(table: pa.Table, kind: str) -> pa.Table:
    """A 1.x table -> the current schema of ``kind``: binary image columns wrapped in structs."""
    schema = SCHEMAS[kind]
    columns = []
    for field in schema:
        col = table.column(field.name)
        if field.name in IMAGE_COLUMNS and not pa.types.is_struct(col.type):
            paths = pa.nulls(len(col), pa.string())
            col = pa.chunked_array(
                [
                    pa.StructArray.from_arrays(
                        [chunk.cast(pa.binary()), paths.slice(0, len(chunk))],
                        fields=list(IMAGE_STRUCT),
                    )
                    for chunk in col.chunks
                ],
                type=IMAGE_STRUCT,
            )
        elif field.name == "objects" and col.type != field.type:
            col = _upgrade_objects(col, field.type)
        columns.append(col.cast(field.type))
    return pa.Table.from_arrays(columns, schema=schema)


def _upgrade_objects(col: pa.ChunkedArray, target: pa.DataType) -> pa.ChunkedArray:
    """1.x ``objects`` lists -> 2.0: each object struct gains ``truncated = False``."""
    rows = col.to_pylist()
    for objects in rows:
        for obj in objects or []:
            obj.setdefault("truncated", False)
    return pa.chunked_array([pa.array(rows, type=target)], type=target)


def upgrade_file(src: Path, dst: Path) -> bool:
    """Rewrite one Parquet shard at ``SCHEMA_VERSION``, keeping its row groups; a shard
    already at it is copied. True when it was rewritten. An older minor version of the
    current major is rewritten too (its added fields null), so every file of the new
    folder carries the version the upgrade reports."""
    meta = pq.read_schema(src).metadata or {}
    found = meta.get(SCHEMA_VERSION_KEY, b"").decode() or "none"
    kind = meta.get(TABLE_KIND_KEY, b"").decode()
    if found == SCHEMA_VERSION:
        dst.write_bytes(_read_bytes(src))
        return False
    same_major = found.split(".")[0] == SCHEMA_VERSION.split(".")[0]
    if same_major and not missing_since(found):
        raise ValueError(
            f"{src}: schema {found} is not older than this labelkit's {SCHEMA_VERSION}; "
            "upgrade labelkit instead"
        )
    if not (same_major or found.split(".")[0] in UPGRADABLE_MAJORS) or kind not in SCHEMAS:
        raise ValueError(
            f"{src}: schema {found} table '{kind}' cannot be upgraded to {SCHEMA_VERSION}"
        )
    pf = pq.ParquetFile(src)
    with ShardWriter(dst, SCHEMAS[kind], target_row_group_bytes=1 << 62) as w:
        for i in range(pf.num_row_groups):
            w.write_rows(upgrade_table(pf.read_row_group(i), kind).to_pylist())
            w.end_row_group()  # one output row group per input row group
    return True


def _upgrade_manifest(old: Path, new: Path) -> None:
    data = json.loads(_read_bytes(old).decode("utf-8"))
    data["schema_version"] = SCHEMA_VERSION
    for entry in (data.get("shards") or {}).values():
        f = new.parent / entry.get("file", "")
        if f.is_file():
            entry.update(bytes=f.stat().st_size, sha256=sha256_file(f))
    tmp = new.with_name(f".{new.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, new)


def upgrade_card(text: str) -> str:
    """Add the ``dataset_info`` block to a card's YAML front matter (no-op when present)."""
    lines = text.split("\n")
    if not lines or lines[0] != "---" or "---" not in lines[1:]:
        return text
    end = lines.index("---", 1)
    if any(line.startswith("dataset_info:") for line in lines[1:end]):
        return text
    kind_schema = SCHEMAS["sample"]
    names = [ln.split(":", 1)[1].strip() for ln in lines[1:end] if ln.startswith("- config_name:")]
    block = features_yaml(kind_schema, names[0] if names else "default")  # the default config
    out = lines[:end] + block + lines[end:]
    return "\n".join(out).replace(
        f"schema version: `{_old_version(lines)}`", f"schema version: `{SCHEMA_VERSION}`"
    )


def _old_version(lines: list[str]) -> str:
    for line in lines:
        if line.startswith("- schema version: `"):
            return line.split("`")[1]
    return SCHEMA_VERSION


@dataclass(frozen=True)
class Upgraded:
    """What ``upgrade_folder`` did: Parquet files in all, and how many it rewrote (the
    others already carried ``SCHEMA_VERSION`` and were copied)."""

    files: int
    rewritten: int

    def __str__(self) -> str:
        kept = self.files - self.rewritten
        return (
            f"rewrote {self.rewritten} of {self.files} Parquet files to schema {SCHEMA_VERSION}"
            + (f" ({kept} already at it, copied)" if kept else "")
        )


def upgrade_folder(old_dir: str | os.PathLike, new_dir: str | os.PathLike) -> Upgraded:
    """Upgrade the stage folder ``old_dir`` into ``new_dir`` (must not exist)."""
    old, new = Path(old_dir), Path(new_dir)
    if not old.is_dir():
        raise FileNotFoundError(f"{old}: not a folder")
    if new.exists():
        raise FileExistsError(f"{new}: already exists; choose a new folder")
    if new.resolve().is_relative_to(old.resolve()):
        raise UpgradeError(f"{new}: lies inside {old}; choose a folder outside the input")
    files = known_files(old)
    shards = rewritten = 0
    try:
        for rel in files:
            src, dst = old / rel, new / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            if src.suffix == ".parquet":
                rewritten += upgrade_file(src, dst)
                shards += 1
            elif rel == CARD:
                dst.write_text(upgrade_card(_read_bytes(src).decode("utf-8")))
            elif rel != MANIFEST:
                dst.write_bytes(_read_bytes(src))
        _upgrade_manifest(old / MANIFEST, new / MANIFEST)  # last: it records the shards
    except BaseException:
        shutil.rmtree(new, ignore_errors=True)  # nothing half-written
        raise
    return Upgraded(shards, rewritten)


def known_files(old: Path) -> list[str]:
    """The files of stage folder ``old`` that the upgrade copies, relative to it.

    Raises ``UpgradeError`` when ``old`` has no labelkit manifest, when the manifest
    names a file outside the folder, or when any path under ``old`` is a symlink.
    """
    for root, dirs, names in os.walk(old, followlinks=False):
        for name in dirs + names:
            if os.path.islink(os.path.join(root, name)):
                raise UpgradeError(
                    f"{os.path.join(root, name)}: is a symlink; the upgrade never follows "
                    "links (copy the real files into the folder)"
                )
    manifest = old / MANIFEST
    try:
        data = json.loads(_read_bytes(manifest).decode("utf-8"))
    except FileNotFoundError:
        raise UpgradeError(
            f"{old}: not a labelkit stage folder (no {MANIFEST}); give a stage or benchmark folder"
        ) from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UpgradeError(f"{manifest}: not a labelkit manifest ({e})") from None
    shards = data.get("shards") if isinstance(data, dict) else None
    if (
        not isinstance(data, dict)
        or not isinstance(data.get("stage"), str)
        or not isinstance(shards, dict)
    ):
        raise UpgradeError(
            f"{manifest}: not a labelkit manifest (expected an object with 'stage' and 'shards')"
        )
    files = [MANIFEST]
    for key, entry in sorted(shards.items(), key=lambda kv: str(kv[0])):
        if not isinstance(entry, dict) or entry.get("status", "done") != "done":
            continue
        rel = entry.get("file")
        p = Path(str(rel))
        if not isinstance(rel, str) or p.is_absolute() or ".." in p.parts or p.suffix != ".parquet":
            raise UpgradeError(f"{manifest}: shard {key} names the file {rel!r}; expected data/...")
        if not (old / p).is_file():
            raise UpgradeError(f"{old / p}: listed in the manifest (shard {key}) but missing")
        files.append(str(p))
    for name in (CARD, *METADATA_FILES):
        if (old / name).is_file():
            files.append(name)
    if (old / FIGURES).is_dir():
        files += sorted(f"{FIGURES}/{f.name}" for f in (old / FIGURES).glob("*.png") if f.is_file())
    return files


def _read_bytes(path: Path) -> bytes:
    """The bytes of ``path``, refusing a symlink at the last component (``O_NOFOLLOW``)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise UpgradeError(f"{path}: is a symlink; the upgrade never follows links") from None
        raise
    with os.fdopen(fd, "rb") as f:
        return f.read()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m schemas.upgrade", description=__doc__.splitlines()[0]
    )
    ap.add_argument("old_dir")
    ap.add_argument("new_dir")
    args = ap.parse_args(argv)
    try:
        done = upgrade_folder(args.old_dir, args.new_dir)
    except (FileNotFoundError, FileExistsError, ValueError, OSError) as e:
        print(f"python -m schemas.upgrade: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    print(f"{done}: {args.new_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
