"""Upgrade a stage folder or benchmark written with schema 1.x to the current schema.

    python -m schemas.upgrade OLD_DIR NEW_DIR

Schema 2.0 changed one thing: the image columns (``rgb``, ``depth``, ``instances``) hold
``{"bytes": png, "path": null}`` (``schemas.arrow.IMAGE_STRUCT``, Hugging Face's
``Image()`` storage) instead of bare PNG bytes. The upgrade rewrites every Parquet file
under ``OLD_DIR`` into the same path under ``NEW_DIR`` with the same rows and the same
PNG bytes (nothing is decoded), copies every other file, updates ``manifest.json``
(schema version, each shard's bytes and sha256) and adds the ``dataset_info`` block to
a dataset card's front matter. ``OLD_DIR`` is never modified.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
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
)
from schemas.hf import features_yaml
from schemas.io import UPGRADABLE_MAJORS, ShardWriter, sha256_file

MANIFEST = "manifest.json"
CARD = "README.md"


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


def upgrade_file(src: Path, dst: Path) -> None:
    """Rewrite one Parquet shard, keeping its row groups."""
    meta = pq.read_schema(src).metadata or {}
    found = meta.get(SCHEMA_VERSION_KEY, b"").decode() or "none"
    kind = meta.get(TABLE_KIND_KEY, b"").decode()
    if found.split(".")[0] == SCHEMA_VERSION.split(".")[0]:
        shutil.copyfile(src, dst)
        return
    if found.split(".")[0] not in UPGRADABLE_MAJORS or kind not in SCHEMAS:
        raise ValueError(
            f"{src}: schema {found} table '{kind}' cannot be upgraded to {SCHEMA_VERSION}"
        )
    pf = pq.ParquetFile(src)
    with ShardWriter(dst, SCHEMAS[kind], target_row_group_bytes=1 << 62) as w:
        for i in range(pf.num_row_groups):
            w.write_rows(upgrade_table(pf.read_row_group(i), kind).to_pylist())
            w.end_row_group()  # one output row group per input row group


def _upgrade_manifest(old: Path, new: Path) -> None:
    data = json.loads(old.read_text())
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
    out = lines[:end] + features_yaml(kind_schema) + lines[end:]
    return "\n".join(out).replace(
        f"schema version: `{_old_version(lines)}`", f"schema version: `{SCHEMA_VERSION}`"
    )


def _old_version(lines: list[str]) -> str:
    for line in lines:
        if line.startswith("- schema version: `"):
            return line.split("`")[1]
    return SCHEMA_VERSION


def upgrade_folder(old_dir: str | os.PathLike, new_dir: str | os.PathLike) -> int:
    """Upgrade every file of ``old_dir`` into ``new_dir`` (must not exist); returns shards."""
    old, new = Path(old_dir), Path(new_dir)
    if not old.is_dir():
        raise FileNotFoundError(f"{old}: not a folder")
    if new.exists():
        raise FileExistsError(f"{new}: already exists; choose a new folder")
    shards = 0
    manifests = []
    for src in sorted(old.rglob("*")):
        if src.is_dir() or src.name.startswith("."):
            continue
        dst = new / src.relative_to(old)
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.suffix == ".parquet":
            upgrade_file(src, dst)
            shards += 1
        elif src.name == MANIFEST:
            manifests.append((src, dst))
        elif src.name == CARD:
            dst.write_text(upgrade_card(src.read_text()))
        else:
            shutil.copyfile(src, dst)
    for src, dst in manifests:  # after the shards, whose sizes and hashes they record
        _upgrade_manifest(src, dst)
    return shards


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m schemas.upgrade", description=__doc__.splitlines()[0]
    )
    ap.add_argument("old_dir")
    ap.add_argument("new_dir")
    args = ap.parse_args(argv)
    try:
        n = upgrade_folder(args.old_dir, args.new_dir)
    except (FileNotFoundError, FileExistsError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"upgraded {n} Parquet files to schema {SCHEMA_VERSION}: {args.new_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
