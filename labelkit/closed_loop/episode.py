"""One closed-loop episode: observe, plan, attempt, settle, measure; repeat.

Loop (``run_episode``):

1. The scene settles once more with the cup parked; objects outside W now are the
   **initial spill**: logged and removed. ``n0`` objects remain.
2. A decision: the policy sees an ``Observation`` and returns its plan: object ids
   (privileged policies; each becomes a ``targets.Target`` holding that object's true
   box *now*, at planning time) or ``Target``s (detections, with the boxes the policy
   believes in). The loop keeps the ids still in the scene, in the policy's order,
   without repeats.
3. The robot attempts the first entry of the current plan that may be offered. A named
   object must still be in the scene; one whose executed attempt failed is not offered
   again until the next successful pick (the scene has changed); one **refused** before
   any motion (``pick.PRECHECK_OUTCOMES``) is not offered again until its own pose
   changes by more than ``refusal_move_m`` or ``refusal_turn_deg``, so one refusal is
   counted once per pose, not after every success. A detection is attempted once per
   plan, under the same two rules applied to its believed box (the robot's own memory
   of where it failed, no identity needed): not again until the next success if an
   executed attempt at the same box failed, and not while a refused box is unchanged
   (same box: centres within ``refusal_move_m``, rotation within ``refusal_turn_deg``). The cup aims at the entry's believed box (``PickConfig.aim``); the object the
   attempt concerned is decided from what the cup touched. Each attempt logs the
   believed box, the true pose of its object at planning time (for a detection: the
   object whose centre was nearest, within ``MATCH_RADIUS``; metrics only) and the
   errors between them (``pose_error_cm``, ``angle_error_deg``), and how far that
   object had moved since the plan (``stale_cm``). Under the surface pick
   (``policies.refine_mode`` is ``surface``: an image policy) a detection's attempt
   reads its aim from the plan's depth image (``labelkit.picking.surface``; the
   detection's mask when the policy has one); under ``point = "best_seal"`` its contact
   point is chosen on that depth image (``labelkit.picking.sensed_contact``), whatever
   the refine. An image policy's attempt logs its aim
   against the believed face (``refine_source``, ``refine_shift_cm``,
   ``refine_turn_deg``, ...: source ``believed`` and no shift under ``refine =
   "none"``); a privileged policy's records carry none of these fields.
4. After an attempt that moved the robot the scene settles; objects that fell off the
   table or whose centre left W are residuals (removed); the other objects'
   displacements give the attempt's disturbance.
5. The policy replans after every ``interval`` attempts; between replans the loop
   follows the remaining plan. A plan with nothing left to try forces a replan; a fresh
   plan with nothing to try ends the episode.

End reasons: ``cleared`` (no object left in W), ``attempt_cap`` (``max_attempts_factor``
x n0 attempts), ``consecutive_failures`` (``max_consecutive_failures`` in a row),
``plan_exhausted`` (a fresh plan whose every object already failed on this scene).

The log is a list of JSON-able records (``start``, ``plan``, ``attempt``, ``end``). It
holds no wall-clock value, so the same (scene, policy, seed) gives the same bytes; the
policy's wall time per decision is returned separately in ``EpisodeResult.plan_seconds``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from labelkit.closed_loop.config import EvalConfig
from labelkit.closed_loop.metrics import EpisodeMetrics, episode_metrics
from labelkit.closed_loop.observation import Frame, observe
from labelkit.closed_loop.policies import Policy, refine_mode
from labelkit.picking.approach import pick_face
from labelkit.picking.attempt import attempt_pick
from labelkit.picking.displacement import displacements, disturbance_cm
from labelkit.picking.outcomes import PRECHECK_OUTCOMES, PickResult
from labelkit.picking.suction import SuctionCup, start_pose
from labelkit.picking.surface import BELIEVED, Refinement, SurfaceView
from labelkit.picking.targets import Target, nearest_object, pose_error, targets_from_ids
from labelkit.picking.world import EvalWorld
from schemas.records import ObjectArrays

if TYPE_CHECKING:
    from labelkit.viz.episode import EpisodeRecorder

CLEARED = "cleared"
ATTEMPT_CAP = "attempt_cap"
CONSECUTIVE_FAILURES = "consecutive_failures"
PLAN_EXHAUSTED = "plan_exhausted"
END_REASONS = (CLEARED, ATTEMPT_CAP, CONSECUTIVE_FAILURES, PLAN_EXHAUSTED)

MOVED_REPORT_M = 0.01
"""Objects displaced by at least this much (m) are also counted per attempt (``moved``)."""

MATCH_RADIUS = 0.05
"""A detection is paired, for the logs and metrics only, with the object whose centre
was nearest its believed centre at planning time, within this distance (m; the paper's
5 cm success distance). The robot never uses the pairing."""

UNMATCHED = -1
"""The id logged in a plan for a detection that pairs with no object."""

FrameSink = Callable[[int, Frame, list[int], int | None], None]
"""Receives (decision, frame, plan, target) when frames are requested."""


@dataclass
class EpisodeResult:
    """An episode's deterministic log records, its metrics and its policy timings (s)."""

    records: list[dict]
    metrics: EpisodeMetrics
    plan_seconds: list[float] = field(default_factory=list)

    def log_bytes(self) -> bytes:
        """The JSONL log: one sorted-key JSON object per line (no wall-clock fields)."""
        return "".join(json.dumps(r, sort_keys=True) + "\n" for r in self.records).encode()

    def write(self, path: Path) -> None:
        """Write the timings (``.timing.json`` beside ``path``), then the JSONL log to
        ``path``, each to a temporary name (``.NAME.PID.tmp``, what
        ``labelkit.manifest.clean_orphans`` removes after a kill) renamed into place: a
        log that exists is whole, and its timings are there."""
        path.parent.mkdir(parents=True, exist_ok=True)
        timing = {"plan_seconds": self.plan_seconds, "fps": self.metrics.fps}
        _write_atomic(
            path.with_suffix(".timing.json"), (json.dumps(timing, indent=1) + "\n").encode()
        )
        _write_atomic(path, self.log_bytes())


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    tmp.replace(path)


@dataclass
class _Entry:
    """A plan entry with what the logs need: the object it concerns at planning time (the
    named one, or the paired one for a detection; None if none) and that object's true
    pose (centre (3,) m, quaternion (4,) xyzw) then."""

    target: Target
    paired: int | None
    truth: tuple[np.ndarray, np.ndarray] | None


@dataclass
class _State:
    plan: list[_Entry] = field(default_factory=list)
    consumed: set[int] = field(default_factory=set)
    failed_boxes: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    refused_boxes: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    since_plan: int = 0
    failed: set[int] = field(default_factory=set)
    refused: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    consecutive: int = 0
    attempts: list[dict] = field(default_factory=list)
    plans: list[list[int]] = field(default_factory=list)
    plan_seconds: list[float] = field(default_factory=list)
    view: SurfaceView | None = None
    """The plan's depth image and camera, kept for the surface pick (else None)."""


def run_episode(
    world: EvalWorld,
    policy: Policy,
    cfg: EvalConfig,
    rng: np.random.Generator,
    header: dict,
    scene_key: str,
    frame_sink: FrameSink | None = None,
    recorder: EpisodeRecorder | None = None,
) -> EpisodeResult:
    """Run one episode on ``world`` (freshly built, not yet settled with the cup).

    rng: the planner's generator (only policies draw from it). header: fields copied into
    the ``start`` record (policy, difficulty, episode, seed, ...). scene_key: names the
    scene in observations (``<difficulty>-e<episode>``). recorder: optional Rerun
    recording (``labelkit.viz.episode``); it only reads the simulation.
    """
    pose = start_pose()
    cup = SuctionCup(world.client, cfg.pick, pose[:3])
    if recorder is not None:
        recorder.begin(world, cup)
    start = _initial_settle(world, cfg)
    records = [{"event": "start", **header, **start}]
    n0 = len(world.objects)
    state = _State()
    refine = None if policy.privileged else refine_mode(policy, cfg)
    ctx = _Context(world, cup, policy, cfg, rng, pose, scene_key, frame_sink, recorder, refine)
    reason = _loop(ctx, state, records)
    metrics = episode_metrics(
        state.attempts, state.plans, state.plan_seconds, n0, start["spill"], reason
    )
    summary = {k: v for k, v in metrics.to_dict().items() if k != "fps"}
    records.append({"event": "end", **_jsonable(summary)})
    if recorder is not None:
        recorder.end(records[-1])
    return EpisodeResult(records, metrics, state.plan_seconds)


def _initial_settle(world: EvalWorld, cfg: EvalConfig) -> dict:
    present = len(world.objects)
    settle = world.settle(cfg.sim)
    outside = world.outside_workspace()
    for oid in outside:
        world.remove(oid)
    spilled = sorted(list(settle.fallen) + outside)
    return {
        "objects_built": present,
        "spill": len(spilled),
        "spill_ids": spilled,
        "n0": len(world.objects),
        "settle_steps": settle.steps,
        "settle_timeout": settle.timeout,
    }


@dataclass
class _Context:
    """What stays fixed during an episode's loop."""

    world: EvalWorld
    cup: SuctionCup
    policy: Policy
    cfg: EvalConfig
    rng: np.random.Generator
    pose: np.ndarray
    scene_key: str
    frame_sink: FrameSink | None
    recorder: EpisodeRecorder | None = None
    refine: str | None = None
    """An image policy's aim (``policies.refine_mode``); None for a privileged policy,
    whose attempt records carry no refine fields."""


def _loop(ctx: _Context, state: _State, records: list[dict]) -> str:
    world, cfg = ctx.world, ctx.cfg
    cap = math.ceil(cfg.max_attempts_factor * max(len(world.objects), 1))
    while True:
        if not world.objects:
            return CLEARED
        if len(state.attempts) >= cap:
            return ATTEMPT_CAP
        if state.consecutive >= cfg.max_consecutive_failures:
            return CONSECUTIVE_FAILURES
        index = _next_entry(world, state, cfg)
        if index is None or state.since_plan >= cfg.interval or not state.plans:
            _replan(ctx, state, records)
            index = _next_entry(world, state, cfg)
            if index is None:
                return PLAN_EXHAUSTED
        _attempt(world, ctx.cup, cfg, ctx.pose, index, state, records, ctx.refine)
        if ctx.recorder is not None:
            ctx.recorder.on_attempt(state.attempts[-1], world, state.attempts)


def _next_entry(world: EvalWorld, state: _State, cfg: EvalConfig) -> int | None:
    """Index in the plan of the next entry to attempt, or None."""
    for k, entry in enumerate(state.plan):
        oid = entry.target.object_id
        if oid is None:
            box = (entry.target.center, entry.target.quat)
            tried = state.failed_boxes + state.refused_boxes
            if k not in state.consumed and not any(not _pose_changed(b, box, cfg) for b in tried):
                return k
            continue
        if oid not in world.objects or oid in state.failed:
            continue
        if oid in state.refused and not _pose_changed(state.refused[oid], world.pose(oid), cfg):
            continue
        return k
    return None


def _pose_changed(old: tuple, new: tuple, cfg: EvalConfig) -> bool:
    """Whether an object moved more than ``refusal_move_m`` or turned more than
    ``refusal_turn_deg`` between two (centre (3,) m, quat (4,) xyzw) poses."""
    moved = float(np.linalg.norm(new[0] - old[0]))
    dot = min(1.0, abs(float(np.dot(new[1], old[1]))))
    turned = math.degrees(2.0 * math.acos(dot))
    return moved > cfg.refusal_move_m or turned > cfg.refusal_turn_deg


def _replan(ctx: _Context, state: _State, records: list[dict]) -> None:
    world, cfg, policy, frame_sink = ctx.world, ctx.cfg, ctx.policy, ctx.frame_sink
    decision = len(state.plans)
    obs = observe(
        world,
        ctx.scene_key,
        decision,
        ctx.pose,
        (cfg.scene.width, cfg.scene.height),
        cfg.scene.fov_y_deg,
        with_image=policy.uses_image or frame_sink is not None,
        privileged=policy.privileged,
    )
    t0 = time.perf_counter()
    raw = list(policy.plan(obs, ctx.rng))
    state.plan_seconds.append(time.perf_counter() - t0)
    truth = obs.objects if obs.objects is not None else world.arrays()  # the truth now
    given = bool(raw) and isinstance(raw[0], Target)  # boxes of the policy's own belief
    entries = _entries(raw if given else targets_from_ids(raw, truth), truth)
    ids = [UNMATCHED if e.paired is None else e.paired for e in entries]
    state.plan = entries
    state.consumed = set()
    state.since_plan = 0
    state.plans.append(ids)
    senses = ctx.refine == "surface" or cfg.pick.point == "best_seal"
    if ctx.refine is not None and senses and obs.frame is not None:
        state.view = SurfaceView(obs.frame.depth, obs.intrinsics, obs.cam_to_world)
    record = {"event": "plan", "decision": decision, "plan": ids}
    if given:
        record["targets"] = [e.target.to_json() for e in entries]
    records.append(_jsonable(record))
    if ctx.recorder is not None:
        ctx.recorder.on_plan(decision, ids, _believed(entries) if given else None)
    if frame_sink is not None and obs.frame is not None:
        index = _next_entry(world, state, cfg)
        frame_sink(decision, obs.frame, ids, None if index is None else ids[index])


def _entries(targets: list[Target], truth: ObjectArrays) -> list[_Entry]:
    """Plan entries with the object each concerns at planning time and its true pose."""
    row = {int(i): k for k, i in enumerate(truth.ids)}
    out = []
    for t in targets:
        oid = t.object_id
        if oid is None:
            oid = nearest_object(t.center, truth, MATCH_RADIUS)
        elif oid not in row:
            continue
        pose = None if oid is None else (truth.centers[row[oid]], truth.quats[row[oid]])
        out.append(_Entry(t, oid, pose))
    return out


def _believed(entries: list[_Entry]) -> ObjectArrays:
    """The believed boxes as arrays, for the recording (ids: the paired objects)."""
    n = len(entries)
    return ObjectArrays(
        ids=np.array([UNMATCHED if e.paired is None else e.paired for e in entries]).reshape(n),
        centers=np.array([e.target.center for e in entries], dtype=np.float64).reshape(n, 3),
        quats=np.array([e.target.quat for e in entries], dtype=np.float64).reshape(n, 4),
        extents=np.array([e.target.extent for e in entries], dtype=np.float64).reshape(n, 3),
    )


def _attempt(
    world: EvalWorld,
    cup: SuctionCup,
    cfg: EvalConfig,
    pose: np.ndarray,
    index: int,
    state: _State,
    records: list[dict],
    refine: str | None = None,
) -> None:
    entry = state.plan[index]
    named = entry.target.object_id
    before = world.positions()
    now = world.pose(entry.paired) if entry.paired in world.objects else None
    view = None
    if refine is not None and named is None and state.view is not None:
        view = dataclasses.replace(state.view, mask=entry.target.mask)
    result = attempt_pick(world, cup, entry.target, pose[:3], cfg.pick, view, refine)
    executed = result.outcome not in PRECHECK_OUTCOMES
    record = _attempt_record(len(state.attempts), result, executed, cfg.pick.cup_change_s)
    if refine is not None:
        record.update(_refine_fields(result.refine, entry.target, refine))
    record.update(_pose_fields(entry, now))
    if executed:
        concerned = named if named is not None else result.object
        record.update(_after_action(world, cfg, before, concerned))
    else:
        record.update({"od_cm": 0.0, "moved": 0, "residuals": [], "settle_steps": 0})
        record["settle_timeout"] = False
    state.attempts.append(record)
    records.append(record)
    state.since_plan += 1
    state.consumed.add(index)
    box = (entry.target.center, entry.target.quat)
    if result.success:
        state.failed.clear()
        state.failed_boxes.clear()
        state.consecutive = 0
    elif not executed:
        if named is not None:
            state.refused[named] = now
        else:
            state.refused_boxes.append(box)
    else:
        if named is not None:
            state.failed.add(named)
        else:
            state.failed_boxes.append(box)
        state.consecutive += 1


def _pose_fields(entry: _Entry, now: tuple[np.ndarray, np.ndarray] | None) -> dict:
    """The attempt's believed box, its object's true pose at planning time, the errors
    between them, and how far that object moved since (``now``: its pose at the attempt)."""
    t = entry.target
    out: dict = {"believed": t.to_json(), "paired": entry.paired, "truth_at_plan": None,
                 "pose_error_cm": None, "angle_error_deg": None, "stale_cm": None}  # fmt: skip
    if entry.truth is not None:
        center, quat = entry.truth
        cm, deg = pose_error(t.center, t.quat, center, quat)
        out.update(
            truth_at_plan={"center": center, "quat": quat},
            pose_error_cm=cm,
            angle_error_deg=deg,
        )
        if now is not None:
            out["stale_cm"] = 100.0 * float(np.linalg.norm(now[0] - center))
    return _jsonable(out)


def _after_action(world: EvalWorld, cfg: EvalConfig, before: dict, target: int | None) -> dict:
    """Settle, take residuals out, and measure the displacement of the objects other than
    ``target`` (the object the attempt concerned; None: every object counts)."""
    settle = world.settle(cfg.sim)
    after = world.positions()
    after.update(settle.fallen)
    outside = world.outside_workspace()
    for oid in outside:
        world.remove(oid)
    moved = displacements(before, after, exclude=target)
    return {
        "od_cm": disturbance_cm(moved, cfg.disturbance_threshold),
        "moved": sum(d >= MOVED_REPORT_M for d in moved.values()),
        "residuals": sorted(list(settle.fallen) + outside),
        "settle_steps": settle.steps,
        "settle_timeout": settle.timeout,
    }


def _refine_fields(refine: dict | None, target: Target, mode: str) -> dict:
    """An image policy's attempt: the aim against the believed face
    (``surface.Refinement.to_json``); under ``refine = "none"`` the believed face alone
    (source ``believed``, no shift, no turn)."""
    if refine is None:
        point, normal = pick_face(target.center, target.quat, target.extent)
        refine = Refinement(point, normal, point, normal, BELIEVED, f"refine = {mode}").to_json()
    return _jsonable(refine)


def _attempt_record(index: int, result: PickResult, executed: bool, change_s: float) -> dict:
    """The attempt's record; ``change_s``: s of robot time one cup change costs."""
    return _jsonable(
        {
            "event": "attempt",
            "attempt": index,
            "target": result.target,
            "object": result.object,
            "outcome": result.outcome,
            "reason": result.reason,
            "executed": executed,
            "pick_point": result.pick_point,
            "steps": result.steps,
            "touched": result.touched,
            "rise": result.rise,
            "seal_gap": result.seal_gap,
            "tilt_deg": result.tilt_deg,
            "covered": result.covered,
            "ee_to_object": result.ee_to_object,
            "cup": result.cup,
            "cup_change_s": change_s if result.cup_changed else 0.0,
            "binned": result.object if result.binned else None,
        }
    )


def _jsonable(value):
    """Numpy -> plain Python; NaN and infinities -> None (strict JSON)."""
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple | np.ndarray):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.integer | bool):
        return value if isinstance(value, bool) else int(value)
    if isinstance(value, float | np.floating):
        f = float(value)
        return f if math.isfinite(f) else None
    return value
