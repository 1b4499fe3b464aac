"""``show``, ``view`` and ``info``: read benchmark and build folders, never write into them
(``info --verify`` checks shards against their manifests)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from labelkit.checks import check_out_file
from labelkit.commands.common import require_samples
from labelkit.errors import EXIT_FAILED, EXIT_OK, UsageError
from labelkit.manifest import format_manifest, read_manifest
from schemas.io import iter_samples, read_sample, unlisted_files


def cmd_show(args: argparse.Namespace) -> int:
    from labelkit.show import has_boxes, show_png, with_annotations

    if args.out is not None:
        check_out_file(args.out, reads=[args.input])
    scenes, annotated = with_annotations(Path(args.input))
    require_samples(scenes, "show")
    if args.sample_id:
        try:
            sample = read_sample(scenes, args.sample_id)
        except KeyError:
            raise UsageError(f"{args.input}: no sample {args.sample_id!r}") from None
    else:
        sample = next(iter_samples(scenes))
    if annotated is not None:
        sample = annotated(sample)
    boxes = has_boxes(sample) if args.boxes is None else args.boxes
    beside = bool(sample.order) and boxes if args.beside is None else args.beside
    out = args.out or Path(f"{sample.sample_id}.png")
    png = show_png(sample, boxes=boxes, beside=beside)  # ranks left, ids right when beside
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(png)
    except OSError as e:  # a read-only or special file system
        raise UsageError(f"--out {out}: cannot be written ({e.strerror})") from None
    print(f"wrote {out}")
    return EXIT_OK


def cmd_view(args: argparse.Namespace) -> int:
    from labelkit.viz.config import ViewConfig
    from labelkit.viz.samples import default_out, spawn_viewer, write_view

    try:
        cfg = ViewConfig(point_stride=args.point_stride, max_points_depth_m=args.max_depth)
    except ValueError as e:
        raise UsageError(f"view: {e}") from None
    out = args.out or default_out(args.input)
    if out.suffix != ".rrd":
        raise UsageError(f"--out {out}: expected a .rrd file name")
    check_out_file(out, reads=[args.input])  # never inside the folder it shows
    summary = write_view(args.input, args.sample_ids, out, cfg)
    print(summary)
    if args.spawn:
        print(spawn_viewer(summary.path)[0])
    return EXIT_OK


def cmd_info(args: argparse.Namespace) -> int:
    root = Path(args.input)
    dirs = (
        [root]
        if (root / "manifest.json").is_file()
        else pipeline_order([p.parent for p in root.glob("*/manifest.json")])
    )
    if not dirs:
        raise FileNotFoundError(f"{root}: no manifest.json here or in its sub-folders")
    manifests = {d: read_manifest(d) for d in dirs}
    if len(dirs) > 1:
        print(format_build_folder(root, manifests))
    from labelkit.info import folder_details

    for d, data in manifests.items():
        print(format_manifest(data, d))
        details = folder_details(d, data)
        if details:
            print(details)
        audit_text = _label_audit_text(d)
        if audit_text:
            print(audit_text)
    verify = getattr(args, "verify", False)
    problems = [f"damaged: {p}" for p in verify_folders(manifests)] if verify else None
    if problems is not None:
        problems += [f"unlisted: {p}" for p in unlisted_in(manifests)]
        for line in problems:
            print(f"  {line}")
        count = sum(len(m.get("shards") or {}) for m in manifests.values())
        print("verified: every shard" if not problems else f"{len(problems)} problem(s)",
              f"({count} shards in {len(manifests)} folders)")  # fmt: skip
    sys.stdout.flush()
    return EXIT_FAILED if problems else EXIT_OK


def pipeline_order(dirs: list[Path]) -> list[Path]:
    """Stage folders in the order the pipeline runs them (``REGISTRY``: generate, annotate,
    label, aggregate, ...), then by name (``label`` before ``label@HASH``); a folder of
    an unknown stage last."""
    from labelkit.stages.registry import REGISTRY

    stages = list(REGISTRY)

    def key(d: Path) -> tuple[int, str]:
        stage = (read_manifest(d) or {}).get("stage")
        return (stages.index(stage) if stage in stages else len(stages), d.name)

    return sorted(dirs, key=key)


def _label_audit_text(folder: Path) -> str:
    """Agreement by labeller and the physics audit of a benchmark folder, from the
    ``label_audit.json`` its card wrote ("" when it has none; one line when unreadable)."""
    from labelkit.audit import format_label_audit, read_label_audit

    try:
        audit = read_label_audit(folder)
    except ValueError as e:
        return f"  label audit      {e}"
    return "" if audit is None else format_label_audit(audit)


def verify_folders(manifests: dict[Path, dict]) -> list[str]:
    """One line per committed shard that is missing, of another size, or changed."""
    from labelkit.manifest import shard_problem

    problems = []
    for d, data in manifests.items():
        for key, entry in sorted((data.get("shards") or {}).items(), key=lambda kv: int(kv[0])):
            if entry.get("status") != "done":
                continue
            problem = shard_problem(d, int(key), data)
            if problem is not None:
                problems.append(f"{problem} ('{data.get('stage')}' shard {key})")
    return problems


def unlisted_in(manifests: dict[Path, dict]) -> list[str]:
    """One line per file under a stage folder's ``data/`` that its manifest does not list
    (readers never read such a file; a copy or an output written inside the folder)."""
    return [
        f"{f}: not listed in {d / 'manifest.json'} (readers ignore it; remove it)"
        for d in manifests
        for f in unlisted_files(d)
    ]


def _reads_of(stage: str | None) -> list[str]:
    from labelkit.stages.registry import REGISTRY, spec

    return list(spec(stage).reads) if stage in REGISTRY else []


def format_build_folder(root: Path, manifests: dict[Path, dict]) -> str:
    """The stage folders of a build folder, each with its stage and what it reads:
    ``label@<hash>`` beside ``label`` is a second labelling of the same scenes."""
    lines = [f"build folder {root}: {len(manifests)} stage folders"]
    for d, data in manifests.items():
        inputs = data.get("inputs") or {}
        keys = _reads_of(data.get("stage"))
        reads = [Path(inputs[k]).name for k in keys if k in inputs]
        lines.append(
            f"  {d.name:<20} {data.get('stage', '?'):<10} lineage {str(data.get('lineage_hash'))[:8]}"
            + (f"  reads {reads[0]}" if reads else "")
        )
    return "\n".join(lines) + "\n"
