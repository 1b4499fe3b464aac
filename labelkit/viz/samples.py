"""``labelkit view``: the samples of a stage folder as one Rerun recording (``.rrd``).

One step of the ``sample`` timeline per sample (0, 1, ... in the folder's order). The
entities, all under ``world`` (z up, metres, table top at z = 0):

- ``world``: the annotation context, one class per object id (its colour, from
  ``labelkit.show``'s palette, and the label ``<id> <category>``; 0 = background);
- ``world/camera``: ``cam_to_world`` as a transform and the intrinsics as a pinhole
  (OpenCV axes, ``RDF``); under it ``rgb`` (the PNG as stored), ``depth`` (metres) and
  ``instances`` (the mask, coloured and named by the annotation context);
- ``world/points``: the depth back-projected into the world, coloured by the RGB,
  every ``ViewConfig.point_stride``-th pixel;
- ``world/objects/<id>``: one box per object (centre, extent, rotation), labelled with
  its id, category and consensus rank; its component values (shown when the box is
  selected) hold the priors (``is_isolated``, ``is_local_highest``, tilt), the text
  summaries ``priors`` and ``labels`` (each labeller's rank of the object), the rank,
  and for real frames the fit flags (``fit_*``; a box whose fit failed is drawn red);
- ``world/order``: arrows from each pick to the next at the boxes' tops (the consensus
  order; the SPH order in an annotate or label folder, which has none yet);
- ``world/physics/<id>``: the physics labeller's tried candidates (the sample's own
  state, depth 0), a slightly larger box coloured by outcome (``OUTCOME_COLOURS``),
  labelled with the outcome and the disturbance; ``world/physics/displacement``: an
  upward arrow on each candidate as long as the displacement it caused (sum over the
  other objects, metres, 1:1);
- ``sample``: a Markdown document with the sample's metadata, orders and rankings.

Objects and candidates of one sample that the next does not have are cleared there, so
nothing of one sample shows on the next.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from labelkit.draw import object_colour
from labelkit.viz import APPLICATION_ID, require_rerun
from labelkit.viz.config import ViewConfig
from labelkit.viz.sources import ORDER_CONSENSUS, ViewRow, check_wanted, table_kind, view_rows
from schemas.records import ObjectRecord, Sample

SAMPLE_TIMELINE = "sample"
PHYSICS_FORMAT = "labelkit-physics-1"
"""``raw_text`` format of the physics labeller's label rows (``labelkit.physics.rank``)."""

OUTCOME_COLOURS = {
    "clean": (40, 200, 80),  # succeeded, moved nothing beyond the threshold
    "disturbing": (245, 160, 30),  # succeeded but moved, toppled or pushed out others
    "failed": (220, 40, 40),  # the robot moved and the pick failed
    "refused": (150, 150, 150),  # refused before any motion
}
FIT_FAILED_COLOUR = (230, 30, 30)
PHYSICS_BOX_SCALE = 1.08
"""Candidates' boxes are drawn this much larger than the object, around it."""


@dataclass
class ViewSummary:
    """What ``write_view`` wrote: the file, its size, the samples and objects in it."""

    path: Path
    samples: int
    objects: int
    bytes: int
    seconds: float

    def __str__(self) -> str:
        return (
            f"wrote {self.path}: {self.samples} samples, {self.objects} objects, "
            f"{self.bytes / 1e6:.1f} MB in {self.seconds:.1f} s\n"
            f"  open it with `rerun {self.path}` (native viewer) or drop it on "
            "https://app.rerun.io (web viewer)"
        )


def default_out(folder: Path) -> Path:
    """``<folder>.rrd`` beside the folder (``out/demo/benchmark`` -> ``out/demo/benchmark.rrd``)."""
    folder = Path(folder)
    return folder.parent / f"{folder.resolve().name}.rrd"


def write_view(
    folder: Path, wanted: Sequence[str], out: Path, cfg: ViewConfig | None = None
) -> ViewSummary:
    """Write the samples of ``folder`` (only ``wanted`` ids when given) to ``out``.

    Bad input (no such folder, not a sample-bearing stage folder, an unknown id) raises
    ``UsageError`` before anything is written; the file is written under a temporary
    name and renamed when complete.
    """
    rr = require_rerun("view")
    cfg = cfg or ViewConfig()
    t0 = time.perf_counter()
    folder, out = Path(folder), Path(out)
    table_kind(folder)
    if wanted:
        check_wanted(folder, wanted)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=f"view-{folder.resolve().name}")
    rec.set_log_time_enabled(False)  # one timeline, ``sample``: no wall clock in the file
    rec.save(tmp)
    rec.send_blueprint(view_blueprint())
    samples = objects = 0
    try:
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        shown: set[str] = set()
        for index, row in enumerate(view_rows(folder, wanted)):
            shown = log_sample(rec, index, row, cfg, shown)
            samples += 1
            objects += len(row.sample.objects)
        rec.flush()
        rec.disconnect()
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    return ViewSummary(out, samples, objects, out.stat().st_size, time.perf_counter() - t0)


EYE_POSITION = (0.85, -0.95, 0.85)
"""Where the 3D view's eye starts (m, world): above the table's front right corner,
looking at the pile (``EYE_TARGET``) rather than the whole point cloud, floor included."""
EYE_TARGET = (0.0, 0.0, 0.05)


def view_blueprint():
    """The default layout: the 3D scene, beside the camera's images over the sample page."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(
                origin="world",
                name="scene",
                eye_controls=rrb.EyeControls3D(
                    position=EYE_POSITION, look_target=EYE_TARGET, eye_up=(0.0, 0.0, 1.0)
                ),
            ),
            rrb.Vertical(
                rrb.Tabs(*camera_views(rrb)),
                rrb.TextDocumentView(origin="sample", name="sample"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


CAMERA_VIEWS = {
    "camera (RGB)": ["$origin/rgb"],
    "instances": ["$origin/rgb", "$origin/instances"],
    "depth": ["$origin/depth"],
}
"""The camera's 2D views (tabs), each with the images it shows: the first, open by default,
shows the RGB alone, unobscured by the depth and the instance masks logged beside it."""


def camera_views(rrb) -> list:
    """``CAMERA_VIEWS`` as Rerun 2D views of ``world/camera``."""
    return [
        rrb.Spatial2DView(origin="world/camera", name=name, contents=contents)
        for name, contents in CAMERA_VIEWS.items()
    ]


def spawn_viewer(path: Path) -> tuple[str, subprocess.Popen | None]:
    """Open ``path`` in the native Rerun viewer when one is installed: what happened, and
    the viewer's process (None when there is no viewer)."""
    beside = Path(sys.executable).parent / "rerun"  # the venv's, when not on PATH
    exe = shutil.which("rerun") or (str(beside) if beside.is_file() else None)
    if exe is None:
        return "no `rerun` viewer on PATH; open the file on https://app.rerun.io", None
    proc = subprocess.Popen(  # detached: the viewer outlives this command
        [exe, str(path)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    return f"opened {path} in {exe}", proc


def log_sample(
    rec, index: int, row: ViewRow, cfg: ViewConfig, previous: Iterable[str] = ()
) -> set[str]:
    """Log one sample at step ``index`` of the ``sample`` timeline (module docs).

    previous: the per-object entity paths the last sample logged; those this sample does
    not log again are cleared. Returns this sample's per-object entity paths.
    """
    import rerun as rr

    s = row.sample
    rec.set_time(SAMPLE_TIMELINE, sequence=index)
    rec.log("world", annotation_context(rr, s.objects))
    _log_camera(rr, rec, s, row.rgb_png)
    rec.log("world/points", point_cloud(rr, s, cfg))
    rank = {oid: k for k, oid in enumerate(s.order or row.sph_order, start=1)}
    ranks = _labeller_ranks(s)
    shown = set()
    for obj in s.objects:
        _log_object(rr, rec, obj, rank.get(obj.id), row.order_source, ranks.get(obj.id, {}))
        shown.add(f"world/objects/{obj.id}")
    order = s.order or row.sph_order
    rec.log("world/order", _order_arrows(rr, s.objects, order, row.order_source))
    outcomes = physics_outcomes(s)
    if outcomes:
        shown |= _log_physics(rr, rec, s.objects, outcomes)
    for path in sorted(set(previous) - shown):
        rec.log(path, rr.Clear(recursive=False))
    rec.log("sample", rr.TextDocument(sample_markdown(row, outcomes), media_type="text/markdown"))
    rec.log("sample", rr.AnyValues(sample_id=s.sample_id))  # which sample this step shows
    return shown


def annotation_context(rr, objects: Sequence[ObjectRecord]):
    """Class 0 = background, class ``id`` = the object: its colour and ``<id> <category>``."""
    classes = [rr.AnnotationInfo(id=0, label="background", color=(0, 0, 0, 0))]
    classes += [
        rr.AnnotationInfo(id=int(o.id), label=f"{o.id} {o.category}", color=object_colour(o.id))
        for o in objects
    ]
    return rr.AnnotationContext(classes)


def _log_camera(rr, rec, s: Sample, rgb_png: bytes) -> None:
    t = s.cam_to_world
    rec.log("world/camera", rr.Transform3D(translation=t[:3, 3], mat3x3=t[:3, :3]))
    rec.log(
        "world/camera",
        rr.Pinhole(
            image_from_camera=s.intrinsics,
            resolution=[s.width, s.height],
            camera_xyz=rr.ViewCoordinates.RDF,
            image_plane_distance=0.2,
        ),
    )
    rec.log("world/camera/rgb", rr.EncodedImage(contents=rgb_png, media_type="image/png"))
    rec.log("world/camera/depth", rr.DepthImage(s.depth, meter=1.0))
    rec.log("world/camera/instances", rr.SegmentationImage(s.instances, opacity=0.5))


def depth_points(
    depth: np.ndarray,
    intrinsics: np.ndarray,
    cam_to_world: np.ndarray,
    stride: int,
    max_depth: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a depth image into the world.

    depth: (H, W) float32 metres along the optical axis, 0 = missing. intrinsics: (3, 3)
    pixels. cam_to_world: (4, 4) T_wc (OpenCV camera). Returns the (M, 3) float32 world
    points (metres) and the (M, 2) int64 pixel (row, column) each came from, for every
    ``stride``-th row and column with valid depth (and depth <= ``max_depth`` when > 0).
    """
    rows, cols = np.mgrid[0 : depth.shape[0] : stride, 0 : depth.shape[1] : stride]
    z = depth[rows, cols]
    valid = z > 0
    if max_depth > 0:
        valid &= z <= max_depth
    rows, cols, z = rows[valid], cols[valid], z[valid].astype(np.float64)
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    cam = np.stack([(cols - cx) / fx * z, (rows - cy) / fy * z, z], axis=1)  # (M, 3)
    world = cam @ cam_to_world[:3, :3].T + cam_to_world[:3, 3]
    return world.astype(np.float32), np.stack([rows, cols], axis=1)


def point_cloud(rr, s: Sample, cfg: ViewConfig):
    points, pixels = depth_points(
        s.depth, s.intrinsics, s.cam_to_world, cfg.point_stride, cfg.max_points_depth_m
    )
    colours = s.rgb[pixels[:, 0], pixels[:, 1]]
    return rr.Points3D(points, colors=colours, radii=rr.Radius.ui_points(1.5))


def _labeller_ranks(s: Sample) -> dict[int, dict[str, int]]:
    """object id -> {``<labeller>#<k>``: 1-based position in that ranking}."""
    out: dict[int, dict[str, int]] = {}
    for label in s.labels:
        key = f"{label.labeler}#{label.sample_index}"
        for pos, oid in enumerate(label.ranking, start=1):
            out.setdefault(int(oid), {})[key] = pos
    return out


def _priors_text(obj: ObjectRecord) -> str:
    a = obj.attributes
    if a is None:
        return "no priors (not annotated)"
    return (
        f"{'isolated' if a.is_isolated else 'not isolated'}, "
        f"{'topmost' if a.is_local_highest else 'covered'}, "
        f"tilt {a.rotation_degree:.1f} deg ({a.rotation_class}), size {a.size}, "
        f"face {a.box_area}, {a.relative_position_to_robot:.3f} m from the robot"
    )


def _fit_failed(obj: ObjectRecord) -> bool:
    return obj.fit_quality is not None and bool(obj.fit_quality.reason)


def _log_object(rr, rec, obj: ObjectRecord, rank, order_source: str, ranks: dict) -> None:
    label = f"{obj.id} {obj.category}" + (f" #{rank}" if rank is not None else "")
    if _fit_failed(obj):
        label += f" (fit: {obj.fit_quality.reason})"
    path = f"world/objects/{obj.id}"
    rec.log(
        path,
        rr.Boxes3D(
            centers=[obj.center_world],
            half_sizes=[np.asarray(obj.extent) / 2.0],
            quaternions=[rr.Quaternion(xyzw=obj.quat_world)],
            class_ids=[obj.id],
            labels=[label],
            colors=[FIT_FAILED_COLOUR] if _fit_failed(obj) else None,
        ),
    )
    values: dict = {
        "object_id": int(obj.id),
        "category": obj.category,
        "visibility": float(obj.visibility),
        "priors": _priors_text(obj),
        "labels": ", ".join(f"{k}: {v}" for k, v in sorted(ranks.items())) or "no labels",
    }
    if rank is not None:
        values[f"{order_source or 'order'}_rank"] = int(rank)
    a = obj.attributes
    if a is not None:
        values.update(
            is_isolated=bool(a.is_isolated),
            is_local_highest=bool(a.is_local_highest),
            tilt_deg=float(a.rotation_degree),
            tilt_class=a.rotation_class,
        )
    fq = obj.fit_quality
    if fq is not None:
        values.update(
            fit_ok=not fq.reason,
            fit_reason=fq.reason or "ok",
            fit_inlier_ratio=float(fq.inlier_ratio),
            fit_residual_m=float(fq.residual),
            fit_visible_fraction=float(fq.visible_fraction),
            fit_points=int(fq.num_points),
        )
    rec.log(path, rr.AnyValues(**values))


def _top(obj: ObjectRecord) -> np.ndarray:
    """(3,) m, world: the box centre lifted to its highest point (``z_max`` when known)."""
    c = np.asarray(obj.center_world, dtype=np.float64)
    z = obj.attributes.z_max if obj.attributes is not None else c[2]
    return np.array([c[0], c[1], max(z, c[2])])


def _order_arrows(rr, objects: Sequence[ObjectRecord], order: Sequence[int], source: str):
    by_id = {o.id: o for o in objects}
    tops = [_top(by_id[i]) for i in order if i in by_id]
    if len(tops) < 2:
        return rr.Clear(recursive=False)
    tops_a = np.array(tops)
    n = len(tops) - 1
    fade = np.linspace(0.0, 1.0, n)[:, None]
    colours = ((1 - fade) * np.array([60, 220, 90]) + fade * np.array([220, 60, 60])).astype(
        np.uint8
    )  # first picks green, last red
    labels = [f"{k}" for k in range(1, n + 1)]
    name = "consensus" if source == ORDER_CONSENSUS else source
    return rr.Arrows3D(
        origins=tops_a[:-1],
        vectors=tops_a[1:] - tops_a[:-1],
        colors=colours,
        labels=[f"{name} {lab}" for lab in labels] if n <= 12 else None,
        radii=0.002,
    )


def physics_outcomes(s: Sample) -> list[dict]:
    """The physics labeller's depth-0 trials of a sample (its first physics label), or []."""
    for label in s.labels:
        if label.raw_text.startswith("{") and PHYSICS_FORMAT in label.raw_text[:200]:
            try:
                doc = json.loads(label.raw_text)
            except ValueError:
                continue
            if doc.get("format") == PHYSICS_FORMAT:
                return [o for o in doc.get("outcomes", []) if int(o.get("depth", 0)) == 0]
    return []


def outcome_class(o: dict) -> str:
    """``clean``, ``disturbing``, ``failed`` or ``refused`` (the keys of OUTCOME_COLOURS)."""
    if o.get("refused"):
        return "refused"
    if not o.get("success"):
        return "failed"
    return "disturbing" if o.get("disturbing") else "clean"


def _log_physics(rr, rec, objects: Sequence[ObjectRecord], outcomes: list[dict]) -> set[str]:
    """Log the candidates; returns the entity paths logged."""
    by_id = {o.id: o for o in objects}
    tops, moves, paths = [], [], set()
    for o in outcomes:
        obj = by_id.get(int(o["id"]))
        if obj is None:
            continue
        cls = outcome_class(o)
        rec.log(
            f"world/physics/{obj.id}",
            rr.Boxes3D(
                centers=[obj.center_world],
                half_sizes=[np.asarray(obj.extent) / 2.0 * PHYSICS_BOX_SCALE],
                quaternions=[rr.Quaternion(xyzw=obj.quat_world)],
                colors=[OUTCOME_COLOURS[cls]],
                labels=[f"{obj.id}: {o['outcome']}, OD {float(o['od_cm']):.1f} cm"],
                radii=0.0015,
            ),
            rr.AnyValues(
                object_id=int(obj.id),
                outcome=str(o["outcome"]),
                outcome_class=cls,
                od_cm=float(o["od_cm"]),
                moved_sum_m=float(o["moved_sum_m"]),
                moved_max_m=float(o["moved_max_m"]),
                fell=", ".join(str(i) for i in o.get("fell", [])) or "none",
                left_workspace=", ".join(str(i) for i in o.get("left_workspace", [])) or "none",
                utility=float(o["utility"]),
            ),
        )
        paths.add(f"world/physics/{obj.id}")
        tops.append(_top(obj))
        moves.append([0.0, 0.0, float(o["moved_sum_m"])])
    if tops:
        rec.log(
            "world/physics/displacement",
            rr.Arrows3D(origins=np.array(tops), vectors=np.array(moves), radii=0.003),
        )
        paths.add("world/physics/displacement")
    return paths


def sample_markdown(row: ViewRow, outcomes: list[dict]) -> str:
    """The ``sample`` document: metadata, the order drawn, each labeller's ranking."""
    s = row.sample
    lines = [
        f"# {s.sample_id}",
        "",
        f"- stage folder: `{row.stage}`; source {s.source}, {s.difficulty}, split "
        f"{s.split or '-'}, seed {s.seed}, rollout step {s.step}",
        f"- {len(s.objects)} objects, image {s.width} x {s.height}",
    ]
    if s.order:
        lines.append(f"- consensus order: {' -> '.join(map(str, s.order))}")
        if np.isfinite(s.label_agreement):
            lines.append(f"- label agreement (mean Kendall tau): {s.label_agreement:.3f}")
    elif row.sph_order:
        lines.append(f"- SPH order (no consensus yet): {' -> '.join(map(str, row.sph_order))}")
    if s.labels:
        lines += ["", "## Labels", "", "| labeller | k | valid | ranking |", "|---|---|---|---|"]
        for lb in s.labels:
            ranking = " -> ".join(map(str, lb.ranking)) or "(none)"
            lines.append(f"| {lb.labeler} | {lb.sample_index} | {lb.valid} | {ranking} |")
    if outcomes:
        lines += [
            "",
            "## Physics trials (this state)",
            "",
            "| id | outcome | OD cm | moved sum m |",
        ]
        lines.append("|---|---|---|---|")
        for o in outcomes:
            lines.append(
                f"| {o['id']} | {o['outcome']} | {float(o['od_cm']):.2f} | "
                f"{float(o['moved_sum_m']):.4f} |"
            )
    unfitted = [o for o in s.objects if _fit_failed(o)]
    if unfitted:
        lines += ["", "## Fit flags", ""]
        lines += [f"- {o.id}: {o.fit_quality.reason}" for o in unfitted]
    return "\n".join(lines) + "\n"
