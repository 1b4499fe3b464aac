"""``labelkit eval --record``: one Rerun recording (``.rrd``) per closed-loop episode.

The episode loop (``labelkit.closed_loop.episode.run_episode``) takes an optional
``EpisodeRecorder`` and calls it at four points; with none, nothing here runs:

- ``begin(world, cup)`` before the first settle: the objects' classes (colour, id and
  category), the start poses, and a step hook on the world's client
  (``BulletClient.on_step``) that calls ``on_step`` every ``RecordConfig.every_steps``
  physics steps;
- ``on_plan(decision, plan, believed)`` at each replan;
- ``on_attempt(record, world, attempts)`` when an attempt's record is complete (after
  its settle);
- ``end(record)`` with the episode's ``end`` record.

Two timelines: ``step`` (physics steps since the episode began, subsampled) and
``attempt`` (the attempt index; the attempt in progress while it runs). Entities:

- ``world/objects``: every object's box (centre, extent, rotation), labelled with its
  id and its rank in the current plan (``#k``), at every recorded step and at each
  attempt's end;
- ``world/cup``: the cup's tip (a disc of the cup's radius) at every recorded step;
  ``world/cup/path``: the tip's path during each attempt (at its end);
  ``world/pick_point``: the attempt's pick point, coloured by outcome;
- ``world/believed``: the boxes the policy believed, beside the true ones, when its
  plan carries its own boxes (``targets.Target``s: detections, or named objects whose
  boxes it chose);
- ``episode/attempts``: one text-log entry per attempt (target, outcome, the cause's
  details: OD, objects moved and residuals); ``episode/plans``: one entry per replan;
  ``episode/summary``: the end record as a document;
- ``metrics/sr`` (success rate so far, %), ``metrics/od_cm`` (mean OD so far over
  executed attempts, cm), ``metrics/attempt_od_cm`` and ``metrics/objects_left``:
  scalars on the ``attempt`` timeline.

Step rows are buffered and sent as columns (``send_columns``: one call per entity per
attempt, not one ``log`` per row), which keeps the recorder's cost to a few per cent of
an episode's CPU time (BENCHMARKS.md). The recorder only reads the simulation (poses,
the cup's tip); it draws from no random generator and writes nothing into the
episode's records, so an episode's JSONL log is byte-identical with and without it
(tested). The file is written under a temporary name and renamed by ``close``.
"""

from __future__ import annotations

import contextlib
import functools
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pybullet

from labelkit.draw import object_colour
from labelkit.viz import APPLICATION_ID, require_rerun
from labelkit.viz.config import RecordConfig

STEP_TIMELINE = "step"
ATTEMPT_TIMELINE = "attempt"
SUCCESS_COLOUR = (40, 200, 80)
FAILURE_COLOUR = (220, 40, 40)
REFUSAL_COLOUR = (150, 150, 150)
BELIEVED_COLOUR = (80, 160, 255)
CUP_COLOUR = (60, 60, 70)


FLUSH_ROWS = 2000
"""Buffered step rows are sent once this many have gathered (or at the next event)."""


@dataclass
class _Layout:
    """The object set of a run of rows: bodies, ids (N,) uint16, box half sizes (N, 3) m
    and labels (id and plan rank); ``key`` = (ids, plan version)."""

    key: tuple
    bodies: list[int]
    ids: np.ndarray
    halves: np.ndarray
    labels: list[str]


@dataclass
class _Rows:
    """Step rows waiting to be sent as columns: per row its times, the cup's tip, the
    objects' (centre (3,) m, xyzw quaternion) poses and the layout they follow."""

    steps: list[int] = field(default_factory=list)
    attempts: list[int] = field(default_factory=list)
    tips: list[np.ndarray] = field(default_factory=list)
    poses: list[list] = field(default_factory=list)
    layouts: list[_Layout] = field(default_factory=list)


class EpisodeRecorder:
    """Streams one episode to ``path`` (module docs). Use as a context manager or call
    ``close`` (``discard`` drops a recording whose episode failed)."""

    def __init__(self, path: Path, cfg: RecordConfig, header: dict) -> None:
        self.rr = require_rerun("eval --record")
        self.path = Path(path)
        self.cfg = cfg
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        name = f"{header.get('policy')}-{header.get('difficulty')}-e{header.get('episode')}"
        self.rec = self.rr.RecordingStream(APPLICATION_ID, recording_id=f"eval-{name}")
        self.rec.set_log_time_enabled(False)
        self.rec.save(self._tmp)
        self.rec.send_blueprint(episode_blueprint())
        self.rec.log("world", self.rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        header_text = "\n".join(f"- {k}: {v}" for k, v in sorted(header.items()))
        self.rec.log(
            "episode/header",
            self.rr.TextDocument(f"# {name}\n\n{header_text}\n", media_type="text/markdown"),
            static=True,
        )
        self._world = None
        self._cup = None
        self._step = 0
        self._attempt = 0
        self._rank: dict[int, int] = {}
        self._path: list[np.ndarray] = []
        self._rows = _Rows()
        self._plan_version = 0
        self._layout_cache: _Layout | None = None
        self._closed = False

    # -- the four hooks -------------------------------------------------------------

    def begin(self, world, cup) -> None:
        """Before the first settle: classes, start poses, and the step hook."""
        rr = self.rr
        classes = [
            rr.AnnotationInfo(id=int(oid), label=f"{oid} {o.category}", color=object_colour(oid))
            for oid, o in world.objects.items()
        ]
        self.rec.log("world", rr.AnnotationContext(classes), static=True)
        self._world, self._cup = world, cup
        # The per-step pose query, bound in C to this world's own client: the same call
        # as ``world.client.getBasePositionAndOrientation`` without its Python wrapper
        # (most of the recorder's cost is this call, once per object per recorded step).
        self._pose = functools.partial(
            pybullet.getBasePositionAndOrientation, physicsClientId=world.client.client_id
        )
        self.rec.log(
            "world/cup",
            rr.Points3D.from_fields(radii=[cup.spec.lip_radius], colors=[CUP_COLOUR]),
            static=True,
        )
        self._sample()
        world.client.on_step(self.on_step, every=self.cfg.every_steps)

    def on_step(self, count: int) -> None:
        """Every ``every_steps`` physics steps: the boxes and the cup's tip (buffered)."""
        self._step = count
        self._sample()
        if len(self._rows.steps) >= FLUSH_ROWS:
            self._flush()

    def on_plan(self, decision: int, plan: Sequence[int], believed=None) -> None:
        """At a replan: the plan's ranks go on the boxes; the plan text; believed boxes."""
        rr = self.rr
        self._flush()  # rows so far carry the previous plan's ranks
        self._rank = {int(oid): k for k, oid in enumerate(plan, start=1)}
        self._plan_version += 1
        self._sample()
        self._flush()
        self._set_time()
        self.rec.log(
            "episode/plans",
            rr.TextLog(f"decision {decision}: " + " -> ".join(map(str, plan)), level="INFO"),
        )
        if believed is not None:
            self.rec.log(
                "world/believed",
                rr.Boxes3D(
                    centers=believed.centers,
                    half_sizes=believed.extents / 2.0,
                    quaternions=believed.quats,
                    colors=[BELIEVED_COLOUR] * len(believed.ids),
                    labels=[f"{int(i)} (believed)" for i in believed.ids],
                ),
            )

    def on_attempt(self, record: dict, world, attempts: Sequence[dict]) -> None:
        """An attempt's end (its settle done): the entry, the pick point, the scalars."""
        rr = self.rr
        self._sample()
        self._flush()
        self._set_time()
        if len(self._path) > 1:
            self.rec.log("world/cup/path", rr.LineStrips3D([np.array(self._path)], radii=0.001))
        outcome = record["outcome"]
        colour = (
            SUCCESS_COLOUR
            if outcome == "success"
            else (FAILURE_COLOUR if record["executed"] else REFUSAL_COLOUR)
        )
        if record.get("pick_point") is not None:
            self.rec.log(
                "world/pick_point",
                rr.Points3D(
                    [record["pick_point"]],
                    radii=0.006,
                    colors=[colour],
                    labels=[f"{attempt_subject(record)}: {outcome} ({record.get('cup', '')})"],
                ),  # fmt: skip
            )
        self.rec.log(
            "episode/attempts",
            rr.TextLog(attempt_text(record), level="INFO" if outcome == "success" else "WARN"),
        )
        succ = sum(a["outcome"] == "success" for a in attempts)
        executed = [a["od_cm"] for a in attempts if a["executed"]]
        self.rec.log("metrics/sr", rr.Scalars(100.0 * succ / len(attempts)))
        self.rec.log("metrics/od_cm", rr.Scalars(float(np.mean(executed)) if executed else 0.0))
        self.rec.log("metrics/attempt_od_cm", rr.Scalars(float(record["od_cm"])))
        self.rec.log("metrics/objects_left", rr.Scalars(float(len(world.objects))))
        self._attempt = len(attempts)  # the next attempt's index, from here on
        self._path = []

    def end(self, record: dict) -> None:
        """The episode's end record, as a document and a last text-log entry."""
        rr = self.rr
        self._flush()
        self._set_time()
        text = "\n".join(f"- {k}: {v}" for k, v in sorted(record.items()) if k != "event")
        self.rec.log(
            "episode/summary", rr.TextDocument(f"# end\n\n{text}\n", media_type="text/markdown")
        )

    # -- file -------------------------------------------------------------------------

    def close(self) -> Path:
        """Remove the step hook, finish the file and rename it into place."""
        if self._closed:
            return self.path
        self._closed = True
        if self._world is not None:
            self._world.client.on_step(None)
        self._flush()
        self.rec.flush()
        self.rec.disconnect()
        self._tmp.replace(self.path)
        return self.path

    def discard(self) -> None:
        """Drop the recording (the episode failed): nothing is left at ``path``."""
        if not self._closed:
            self._closed = True
            if self._world is not None:
                self._world.client.on_step(None)
            self.rec.disconnect()
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> EpisodeRecorder:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.discard()

    # -- helpers ----------------------------------------------------------------------

    def _set_time(self) -> None:
        self.rec.set_time(STEP_TIMELINE, sequence=self._step)
        self.rec.set_time(ATTEMPT_TIMELINE, sequence=self._attempt)

    def _layout(self) -> _Layout:
        """The current object set with the plan's ranks (rebuilt only when either changes)."""
        world = self._world
        key = (tuple(world.objects), self._plan_version)
        if self._layout_cache is None or self._layout_cache.key != key:
            ids, rank = key[0], self._rank
            self._layout_cache = _Layout(
                key=key,
                bodies=[world.objects[oid].body_id for oid in ids],
                ids=np.asarray(ids, dtype=np.uint16),
                halves=np.array([world.objects[oid].extent for oid in ids]).reshape(-1, 3) / 2.0,
                labels=[f"{oid} #{rank[oid]}" if oid in rank else str(oid) for oid in ids],
            )
        return self._layout_cache

    def _sample(self) -> None:
        """Buffer one row: every object's box pose and the cup's tip, now."""
        layout = self._layout()
        pose = self._pose
        rows = self._rows
        rows.poses.append([pose(b) for b in layout.bodies])  # xyzw quaternions, as records
        rows.layouts.append(layout)
        rows.steps.append(self._step)
        rows.attempts.append(self._attempt)
        tip = self._cup.tip()
        rows.tips.append(tip)
        self._path.append(tip)

    def _flush(self) -> None:
        """Send the buffered rows as columns (one call per entity, not one per row)."""
        rows = self._rows
        if not rows.steps:
            return
        rr = self.rr
        indexes = [
            rr.TimeColumn(STEP_TIMELINE, sequence=rows.steps),
            rr.TimeColumn(ATTEMPT_TIMELINE, sequence=rows.attempts),
        ]
        poses = [p for row in rows.poses for p in row]
        boxes = rr.Boxes3D.columns(
            centers=np.array([c for c, _ in poses], dtype=np.float64).reshape(-1, 3),
            half_sizes=np.concatenate([lay.halves for lay in rows.layouts]),
            quaternions=np.array([q for _, q in poses], dtype=np.float64).reshape(-1, 4),
            class_ids=np.concatenate([lay.ids for lay in rows.layouts]),
            labels=[text for lay in rows.layouts for text in lay.labels],
        ).partition([len(lay.bodies) for lay in rows.layouts])
        self.rec.send_columns("world/objects", indexes=indexes, columns=boxes)
        tips = rr.Points3D.columns(positions=np.asarray(rows.tips, dtype=np.float64))
        self.rec.send_columns("world/cup", indexes=indexes, columns=tips)
        self._rows = _Rows()


def episode_blueprint():
    """The default layout: the 3D scene beside the attempt log over the metrics."""
    import rerun.blueprint as rrb

    from labelkit.viz.samples import EYE_POSITION, EYE_TARGET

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
                rrb.TextLogView(origin="episode", name="attempts and plans"),
                rrb.TimeSeriesView(origin="metrics", name="SR, OD, objects left"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def attempt_text(record: dict) -> str:
    """One line per attempt: index, target, outcome and what the attempt did."""
    outcome = record["outcome"] + (f" ({record['reason']})" if record.get("reason") else "")
    parts = [f"attempt {record['attempt']}: {attempt_subject(record)} -> {outcome}"]
    if record.get("pose_error_cm") is not None:
        parts.append(
            f"believed box {record['pose_error_cm']:.1f} cm / {record['angle_error_deg']:.0f} deg off"
        )
    if not record["executed"]:
        parts.append("refused before any motion")
    else:
        parts.append(f"OD {float(record['od_cm']):.2f} cm, {record['moved']} moved")
        if record.get("residuals"):
            parts.append("residuals " + ", ".join(map(str, record["residuals"])))
        if record.get("touched"):
            parts.append("touched " + ", ".join(map(str, record["touched"])))
    return "; ".join(parts)


def attempt_subject(record: dict) -> str:
    """What an attempt went for: the named object, or a detection and what it turned out
    to concern (decided from what the cup touched)."""
    if record.get("target") is not None:
        return f"object {record['target']}"
    found = record.get("object")
    return "a detection" + (f" (object {found})" if found is not None else " (no object)")


def recorder_for(cfg: RecordConfig, episode: int, path: Path | None, header: dict):
    """A context manager giving an ``EpisodeRecorder`` writing ``path`` when ``cfg``
    records episode ``episode`` (and ``path`` is set), else ``None`` at no cost."""
    if path is None or not cfg.records(episode):
        return contextlib.nullcontext(None)
    return EpisodeRecorder(path, cfg, header)
