"""The samples of any stage folder, with whatever that stage knows about them.

``labelkit view`` reads four kinds of folder (the table kind in the shards' metadata):

- ``sample`` tables: a generate folder (simulated or imported real frames; images a
  build dropped are restored from the benchmark, ``labelkit.images.scene_rows``) or a
  benchmark export (labels, consensus order and scores included);
- ``annotation``: an annotate folder, joined with the generate folder its manifest
  names: the annotated boxes, priors and fit flags, and the SPH order;
- ``label``: a label folder, joined with its annotate and generate folders: the
  annotation plus every labeller's ranking (the physics labeller's outcomes included),
  no consensus yet.

Rows are ``SAMPLE_SCHEMA`` dicts in shard order; ``ViewRow`` keeps the encoded RGB PNG
(logged as it is) beside the decoded sample.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from labelkit.errors import UsageError
from labelkit.info import require_rows
from labelkit.manifest import manifest_input, read_manifest
from schemas.codec import decode_row
from schemas.io import check_schema, iter_rows, read_table, shard_files
from schemas.records import Sample

ORDER_CONSENSUS = "consensus"
ORDER_SPH = "sph"


@dataclass
class ViewRow:
    """One sample to draw: decoded arrays, the RGB PNG bytes, and where its order is from.

    order_source: ``consensus`` (a benchmark's fused order), ``sph`` (an annotation's
    SPH order, drawn when no consensus exists yet) or ``""`` (no order).
    """

    sample: Sample
    rgb_png: bytes
    stage: str
    order_source: str = ""
    sph_order: list[int] = field(default_factory=list)


def table_kind(folder: Path) -> str:
    """``sample``, ``annotation`` or ``label``: what the folder's shards hold; exit 2 else."""
    folder = Path(folder)
    if not folder.exists():
        raise UsageError(f"{folder}: no such folder")
    stages = sorted(p.parent.name for p in folder.glob("*/manifest.json"))
    if stages and not (folder / "manifest.json").is_file():
        raise UsageError(
            f"{folder}: a build folder; give one of its stage folders, e.g. "
            f"{folder / ('benchmark' if 'benchmark' in stages else stages[0])} "
            f"(it holds: {', '.join(stages)})"
        )
    files = shard_files(folder)
    schema = check_schema(files[0])
    kind = (schema.metadata or {}).get(b"labelkit.table", b"").decode()
    if kind not in ("sample", "annotation", "label"):
        raise UsageError(
            f"{folder}: `labelkit view` needs a generate, annotate, label or benchmark folder "
            f"(its shards hold a {kind or 'unknown'!r} table)"
        )
    require_rows(folder, "view")
    return kind


def sample_ids(folder: Path) -> list[str]:
    """Every sample id of the folder, in shard order (read from the ``sample_id`` column)."""
    ids = read_table(folder, columns=["sample_id"]).column("sample_id").to_pylist()
    return list(dict.fromkeys(ids))


def check_wanted(folder: Path, wanted: Sequence[str]) -> None:
    """Exit 2 naming the first requested id the folder does not hold."""
    held = set(sample_ids(folder))
    missing = [s for s in wanted if s not in held]
    if missing:
        example = next(iter(sorted(held)), "none")
        raise UsageError(
            f"{folder}: no sample {missing[0]!r}"
            + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else "")
            + f"; its ids look like {example!r} (`labelkit info {folder}` lists the folder)"
        )


def view_rows(folder: Path, wanted: Sequence[str] = ()) -> Iterator[ViewRow]:
    """The folder's samples (only ``wanted`` ids when given), decoded, in shard order."""
    folder = Path(folder)
    kind = table_kind(folder)
    keep = set(wanted)
    stage = (read_manifest(folder) or {}).get("stage", kind)
    rows = {"sample": _sample_rows, "annotation": _annotation_rows, "label": _label_rows}[kind]
    for row, sph in rows(folder, keep):
        sample = decode_row(row)
        source = ORDER_CONSENSUS if sample.order else (ORDER_SPH if sph else "")
        yield ViewRow(sample, bytes(_png(row["rgb"])), stage, source, sph)


def _png(value) -> bytes:
    return value["bytes"] if isinstance(value, dict) else value


def _done_shards(folder: Path) -> list[int]:
    shards = (read_manifest(folder) or {}).get("shards", {})
    return sorted(int(k) for k, v in shards.items() if v.get("status") == "done")


def _scene_rows(scenes: Path, index: int, keep: set[str]) -> Iterator[dict]:
    from labelkit.images import scene_rows

    for row in scene_rows(scenes, index, batch_size=4):
        if not keep or row["sample_id"] in keep:
            yield row


def _sample_rows(folder: Path, keep: set[str]) -> Iterator[tuple[dict, list[int]]]:
    manifest = read_manifest(folder) or {}
    if manifest.get("stage") == "generate":  # images may live in the benchmark now
        for index in _done_shards(folder):
            for row in _scene_rows(folder, index, keep):
                yield row, []
        return
    for row in iter_rows(folder, batch_size=4):
        if not keep or row["sample_id"] in keep:
            yield row, []


def _annotations(folder: Path, index: int) -> dict[str, dict]:
    from labelkit.manifest import require_input

    return {r["sample_id"]: r for r in read_table(require_input(folder, index)).to_pylist()}


def _with_annotation(row: dict, ann: dict | None, annotated: Path) -> tuple[dict, list[int]]:
    if ann is None:
        raise UsageError(f"{row['sample_id']}: missing from the annotate folder {annotated}")
    row.update(cam_to_world=ann["cam_to_world"], ee_pose=ann["ee_pose"], objects=ann["objects"])
    return row, [int(i) for i in ann.get("sph_order") or []]


def _annotation_rows(folder: Path, keep: set[str]) -> Iterator[tuple[dict, list[int]]]:
    scenes = manifest_input(folder, "scenes")
    for index in _done_shards(folder):
        annotations = _annotations(folder, index)
        for row in _scene_rows(scenes, index, keep):
            yield _with_annotation(row, annotations.get(row["sample_id"]), folder)


def _label_rows(folder: Path, keep: set[str]) -> Iterator[tuple[dict, list[int]]]:
    from labelkit.manifest import require_input

    annotated = manifest_input(folder, "annotated")
    scenes = manifest_input(annotated, "scenes")
    for index in _done_shards(folder):
        annotations = _annotations(annotated, index)
        labels: dict[str, list[dict]] = defaultdict(list)
        for r in read_table(require_input(folder, index)).to_pylist():
            labels[r.pop("sample_id")].append(r)
        for row in _scene_rows(scenes, index, keep):
            row, sph = _with_annotation(row, annotations.get(row["sample_id"]), annotated)
            row["labels"] = sorted(
                labels.get(row["sample_id"], []), key=lambda d: (d["labeler"], d["sample_index"])
            )
            yield row, sph
