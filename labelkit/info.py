"""What ``labelkit info`` prints about a stage folder's contents, beyond its manifest.

- the sample ids (the first ``MAX_LISTED_IDS``, and how many more);
- a real import's stats, summed over shards from the manifest: frames imported,
  skipped frames (with the names the manifest lists), mask ids out of range;
- the objects with fit flags (real boxes; ``schemas.records.FIT_FLAGS``), counted from
  the folder's own ``objects`` column, so it works for scenes, annotated and benchmark
  folders alike.

Only non-image columns are read, one row group at a time; a folder with a damaged shard
gets one line saying so (``--verify`` names the shard).
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from schemas.io import SchemaVersionError, iter_rows, shard_files
from schemas.records import FIT_FLAGS

MAX_LISTED_IDS = 20
"""``labelkit info`` names at most this many sample ids (all are counted)."""
MAX_LISTED_FLAGGED = 10
"""... and at most this many flagged objects as ``sample_id:id (flags)``."""


def folder_details(folder: Path, manifest: dict) -> str:
    """The lines ``labelkit info`` adds for ``folder`` ("" when it has no shards)."""
    lines = _import_lines(manifest) + split_lines(manifest)
    try:
        files = shard_files(folder) if (folder / "data").is_dir() else []
        names = pq.read_schema(files[0]).names if files else []
        if "sample_id" in names:
            lines += _content_lines(folder, "objects" in names)
    except (OSError, ValueError, pa.ArrowException, SchemaVersionError) as e:  # damaged, old
        first = " ".join(str(e).split())[:160]
        lines.append(
            f"  sample ids       unreadable ({first}); `labelkit info --verify` checks shards"
        )
    return "\n".join(lines)


def require_rows(folder: Path, command: str) -> None:
    """``EmptyOutput`` (exit 2) when the stage folder's manifest lists shards but no row,
    naming what its shards' stats say was left out (``no_valid_label`` etc.)."""
    from labelkit.errors import EmptyOutput
    from labelkit.manifest import read_manifest

    data = read_manifest(folder) if (Path(folder) / "manifest.json").is_file() else None
    shards = list(((data or {}).get("shards") or {}).values())
    if not shards or any(int(s.get("rows", 0)) for s in shards):
        return
    left: Counter = Counter()
    for s in shards:
        left.update({k: int(v) for k, v in (s.get("stats") or {}).items() if k in _LEFT_OUT})
    why = "".join(f", {n} {_LEFT_OUT[k]}" for k, n in sorted(left.items()) if n)
    raise EmptyOutput(
        f"{folder}: holds no samples (0 rows in {len(shards)} shard(s){why}); "
        f"nothing for `labelkit {command}` to draw"
    )


_LEFT_OUT = {"no_valid_label": "left out without a valid label", "excluded": "excluded"}


def split_lines(manifest: dict) -> list[str]:
    """Samples per split (and per difficulty within it) of a folder laid out as
    ``data/<split>/<difficulty>/`` (a benchmark, a cache), from its manifest's shard rows;
    nothing for a flat folder."""
    from schemas.records import DIFFICULTIES, SPLITS

    cells: Counter = Counter()
    for entry in (manifest.get("shards") or {}).values():
        parts = Path(entry.get("file", "")).parts
        if len(parts) == 4 and parts[0] == "data":
            cells[parts[1], parts[2]] += int(entry.get("rows", 0))
    if not cells:
        return []
    splits = sorted({s for s, _ in cells}, key=lambda s: (SPLITS + (s,)).index(s))
    out = []
    for split in splits:
        mine = sorted(
            (d for s, d in cells if s == split), key=lambda d: (DIFFICULTIES + (d,)).index(d)
        )
        each = ", ".join(f"{d} {cells[split, d]}" for d in mine)
        out.append(f"{split} {sum(cells[split, d] for d in mine)} ({each})")
    return [f"  splits           {'; '.join(out)}"]


def _import_lines(manifest: dict) -> list[str]:
    stats = [s.get("stats") or {} for s in (manifest.get("shards") or {}).values()]
    if not any("skipped_frames" in s for s in stats):
        return []
    skipped = [name for s in stats for name in s.get("skipped") or []]
    lines = [
        f"  frames           {sum(int(s.get('frames', 0)) for s in stats)} imported",
        f"  skipped frames   {sum(int(s.get('skipped_frames', 0)) for s in stats)}"
        + (f"  ({'; '.join(skipped)})" if skipped else ""),
        f"  ids out of range {sum(int(s.get('ids_out_of_range', 0)) for s in stats)}"
        f" (in {sum(int(s.get('frames_with_ids_out_of_range', 0)) for s in stats)} frames)",
    ]
    return lines


def _content_lines(folder: Path, with_objects: bool) -> list[str]:
    ids: list[str] = []
    count = 0
    flags: Counter = Counter()
    flagged: list[str] = []
    seen = set()
    columns = ["sample_id", "objects"] if with_objects else ["sample_id"]
    for row in iter_rows(folder, columns=columns, batch_size=256):
        sid = row["sample_id"]
        if sid in seen:  # label tables hold one row per label
            continue
        seen.add(sid)
        count += 1
        if len(ids) < MAX_LISTED_IDS:
            ids.append(sid)
        for obj in row.get("objects") or []:
            obj_flags = obj.get("fit_flags") or []
            flags.update(obj_flags)
            if obj_flags:
                flags["objects"] += 1
                if len(flagged) < MAX_LISTED_FLAGGED:
                    flagged.append(f"{sid}:{obj['id']} ({', '.join(obj_flags)})")
    more = f", and {count - len(ids)} more" if count > len(ids) else ""
    lines = [f"  sample ids       {count}: {', '.join(ids)}{more}"]
    if with_objects:
        per_flag = ", ".join(f"{f} {flags[f]}" for f in FIT_FLAGS if flags[f])
        lines.append(
            f"  fit flags        {flags['objects']} objects flagged"
            + (f": {per_flag}" if per_flag else "")
        )
        lines += [f"    {line}" for line in flagged]
    return lines
