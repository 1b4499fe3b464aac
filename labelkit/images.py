"""One copy of the images: drop ``generate/``'s image bytes once the benchmark holds them.

With ``[build] drop_generate_images = true`` the build rewrites generate shard i
without its image bytes (``rgb``, ``depth``, ``instances`` become empty) as soon as
every benchmark shard made from it is committed and verified:

- the benchmark files' sha256 match their manifest entries, and
- every sample of generate shard i is in them with byte-identical image columns.

A shard with a sample the benchmark left out (``fusion.low_agreement = "exclude"``)
keeps its images. The generate manifest entry then says ``images_dropped: true`` and
names the benchmark files that hold the images (``images_in``: path relative to the
generate folder -> sha256), and its ``file``/``bytes``/``sha256`` describe the slim
shard, so resume checks keep working.

Readers that need images of a generate shard (``label`` with a VLM, ``aggregate`` of
a later relabelling) call ``scene_rows``, which restores them from the benchmark.

Crash safety: the slim shard is renamed into place, then the entry is updated. A kill
between the two leaves an entry whose size does not match, so a rerun re-renders that
shard (identical bytes) and drops it again at the end of the build; nothing is lost.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from pathlib import Path

from labelkit.errors import DamagedShard
from labelkit.manifest import read_manifest, require_input, update_manifest
from schemas.arrow import IMAGE_COLUMNS, SAMPLE_SCHEMA
from schemas.codec import image_value
from schemas.io import ShardWriter, iter_rows, sha256_file

log = logging.getLogger("labelkit.images")


class ImageDropper:
    """``on_commit`` hook of the runner: drops generate shard i once its benchmark is in."""

    def __init__(self, generate_dir: Path, benchmark_dir: Path) -> None:
        self.generate_dir = Path(generate_dir)
        self.benchmark_dir = Path(benchmark_dir)
        self.dropped = 0
        self.kept = 0
        self.freed = 0

    def __call__(self, run, index: int) -> None:
        if run.name != "aggregate" or Path(run.out) != self.benchmark_dir:
            return
        source = run.plan.extra["_table"][index][0]
        self.drop_if_ready(run, source)

    def sweep(self, run) -> None:
        """Drop every generate shard whose benchmark shards are committed (after a resume)."""
        for source in sorted({row[0] for row in run.plan.extra["_table"]}):
            self.drop_if_ready(run, source)

    def drop_if_ready(self, run, source: int) -> None:
        outputs = [k for k, row in enumerate(run.plan.extra["_table"]) if row[0] == source]
        if not all(k in run.done for k in outputs):
            return
        gen = read_manifest(self.generate_dir) or {}
        entry = gen.get("shards", {}).get(str(source), {})
        if entry.get("status") != "done" or entry.get("images_dropped"):
            return
        bench = read_manifest(self.benchmark_dir)["shards"]
        files = [self.benchmark_dir / bench[str(k)]["file"] for k in outputs]
        for k, f in zip(outputs, files, strict=True):
            if sha256_file(f) != bench[str(k)]["sha256"]:
                raise DamagedShard(f"{f}: bytes do not match {self.benchmark_dir}/manifest.json")
        if not _same_images(self.generate_dir / entry["file"], files):
            self.kept += 1
            return
        before = entry["bytes"]
        info = _write_slim(self.generate_dir / entry["file"])
        rel = {os.path.relpath(f, self.generate_dir): sha256_file(f) for f in files}

        def change(data: dict) -> None:
            e = data["shards"][str(source)]
            e.update(bytes=info.bytes, sha256=info.sha256, images_dropped=True, images_in=rel)
            e["bytes_with_images"] = before

        update_manifest(self.generate_dir, change)
        self.dropped += 1
        self.freed += before - info.bytes

    def describe(self) -> str:
        kept = f", {self.kept} kept (samples left out of the benchmark)" if self.kept else ""
        return (
            f"images: {self.dropped} generate shard(s) now point at the benchmark's copy "
            f"({self.freed / 1e6:.1f} MB freed){kept}"
        )


def _image_columns(files: list[Path]) -> dict[str, dict]:
    out = {}
    for f in files:
        for row in iter_rows(f, columns=["sample_id", *IMAGE_COLUMNS], batch_size=4):
            out[row.pop("sample_id")] = row
    return out


def _same_images(generate_file: Path, bench_files: list[Path]) -> bool:
    held = _image_columns(bench_files)
    for row in iter_rows(generate_file, columns=["sample_id", *IMAGE_COLUMNS], batch_size=4):
        got = held.get(row.pop("sample_id"))
        if got is None or got != row:
            return False
    return True


def _write_slim(path: Path):
    """Rewrite a generate shard in place with empty image columns; returns its ShardInfo."""
    rows = []
    for row in iter_rows(path, batch_size=16):
        rows.append({**row, **{c: image_value(b"") for c in IMAGE_COLUMNS}})
    with ShardWriter(path, SAMPLE_SCHEMA) as writer:
        writer.write_rows(rows)
    return writer.info


def scene_rows(
    scenes_dir: str | Path, index: int, columns: list[str] | None = None, batch_size: int = 4
) -> Iterator[dict]:
    """Rows of committed generate shard ``index``, images restored from the benchmark when
    ``generate/`` dropped them. ``columns``: as ``schemas.io.iter_rows`` (None: all)."""
    path = require_input(scenes_dir, index)
    entry = read_manifest(scenes_dir)["shards"][str(index)]
    wanted = [c for c in IMAGE_COLUMNS if columns is None or c in columns]
    if not entry.get("images_dropped") or not wanted:
        yield from iter_rows(path, columns=columns, batch_size=batch_size)
        return
    files = []
    for rel, sha in entry["images_in"].items():
        f = Path(scenes_dir) / rel
        if not f.is_file() or sha256_file(f) != sha:
            raise DamagedShard(
                f"{f}: holds the images of {scenes_dir} shard {index} but is missing or "
                "changed; rebuild the benchmark (or the generate shard) to restore them"
            )
        files.append(f)
    held = _image_columns(files)
    for row in iter_rows(path, columns=columns, batch_size=batch_size):
        images = held[row["sample_id"]]
        row.update({c: images[c] for c in wanted})
        yield row
