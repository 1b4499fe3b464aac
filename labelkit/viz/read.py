"""What a recording holds, read back with Rerun's own RRD reader (``rerun.chunk``).

``timeline_contents(path, "sample")`` -> ``{time: {entity: {component: instances}}}``:
for every value of a timeline, every entity logged there and, per component, how many
instances its last row at that time holds (a list column's length; 1 for a scalar).
Static data is under ``static_contents``. Used by the tests and handy for a quick look
at a file without a viewer (``python -m labelkit.viz.read FILE.rrd``).
"""

from __future__ import annotations

import sys
from collections import defaultdict
from pathlib import Path

import pyarrow as pa

from labelkit.viz import require_rerun

CONTROL_PREFIX = "rerun.controls."


def _chunks(path: Path):
    rr = require_rerun("view")
    return rr.chunk.RrdReader(str(path)).stream()


def _instances(column: pa.Array, row: int) -> int:
    value = column[row]
    if not value.is_valid:
        return 0
    if pa.types.is_list(column.type) or pa.types.is_large_list(column.type):
        return len(value.values)
    return 1


def timeline_contents(path: str | Path, timeline: str) -> dict[int, dict[str, dict[str, int]]]:
    """Per value of ``timeline``, per entity path, per component: instance counts."""
    out: dict[int, dict[str, dict[str, int]]] = defaultdict(lambda: defaultdict(dict))
    for chunk in _chunks(Path(path)):
        if chunk.is_static or timeline not in chunk.timeline_names:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        times = batch.column(names.index(timeline)).to_pylist()
        skip = {timeline, *chunk.timeline_names}
        components = [n for n in names if n not in skip and not n.startswith(CONTROL_PREFIX)]
        for row, t in enumerate(times):
            if t is None:
                continue
            entity = out[int(t)][chunk.entity_path]
            for name in components:
                count = _instances(batch.column(names.index(name)), row)
                if count:
                    entity[name] = count
    return {t: {e: dict(c) for e, c in ents.items()} for t, ents in sorted(out.items())}


def timeline_values(path: str | Path, entity: str, component: str, timeline: str) -> list:
    """The values of one component of one entity on ``timeline``, in time order:
    ``[(time, value), ...]`` with ``value`` as Python data (a list per row)."""
    rows = []
    for chunk in _chunks(Path(path)):
        if chunk.entity_path != entity or timeline not in chunk.timeline_names:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if component not in names:
            continue
        times = batch.column(names.index(timeline)).to_pylist()
        values = batch.column(names.index(component)).to_pylist()
        rows += [(int(t), v) for t, v in zip(times, values, strict=True) if t is not None]
    return sorted(rows, key=lambda r: r[0])


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m labelkit.viz.read FILE.rrd", file=sys.stderr)
        return 2
    timelines: set[str] = set()
    for chunk in _chunks(Path(args[0])):
        timelines.update(chunk.timeline_names)
    for timeline in sorted(timelines):
        contents = timeline_contents(args[0], timeline)
        entities = sorted({e for ents in contents.values() for e in ents})
        print(f"timeline {timeline}: {len(contents)} values, {len(entities)} entities")
        for e in entities[:40]:
            print(f"  {e}")
        if len(entities) > 40:
            print(f"  ... {len(entities) - 40} more")
    return 0


if __name__ == "__main__":
    sys.exit(main())
