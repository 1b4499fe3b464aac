"""The closed loop's speed settings: the clear lift, the settle's rest test, the scene
cache, the profiler; each checked against the earlier behaviour it replaces."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from generators.bullet import BulletClient
from generators.sim.config import SimConfig
from labelkit.closed_loop.config import LEGACY_PICK, LEGACY_SIM, EvalConfig
from labelkit.closed_loop.profile import PhaseProfiler
from labelkit.closed_loop.run import EpisodeTask, run_one
from labelkit.closed_loop.scenes import GeneratedScenes, stacked_boxes
from labelkit.picking.approach import Approach
from labelkit.picking.attempt import _execute, attempt_pick
from labelkit.picking.config import PickConfig, SimSettings
from labelkit.picking.outcomes import COLLISION_AT_PREPICK, CONTACT_OTHER, SUCCESS
from labelkit.picking.suction import SuctionCup
from labelkit.picking.world import BoxSpec, build_box_world
from tests.fixtures.closed_loop import PUDDING

PARK = np.array([0.3, -0.3, 0.5])
SCENE = SimConfig(width=64, height=48, renderer="tiny", difficulty_objects={"easy": 6, "moderate": 8, "hard": 10})  # fmt: skip


def _pick(specs, target: int, pick: PickConfig):
    with BulletClient("tiny") as client:
        world = build_box_world(client, specs, SCENE)
        for _ in range(120):
            client.stepSimulation()
        cup = SuctionCup(client, pick, PARK)
        before = world.positions()
        result = attempt_pick(world, cup, target, PARK, pick)
        settle = world.settle(SimSettings())
        return result, before, world.positions(), settle


def _stack() -> list[BoxSpec]:
    """Box 1 on the table, box 2 lying on it: picking 1 drags 2, picking 2 is clean."""
    return [BoxSpec(1, (0.0, 0.0, PUDDING[2] / 2.0), PUDDING),
            BoxSpec(2, (0.0, 0.0, PUDDING[2] + 0.0151), (0.09, 0.09, 0.03))]  # fmt: skip


def test_clear_lift_stops_once_the_object_hangs_free_with_the_same_outcome() -> None:
    clear, _, _, _ = _pick(_stack(), 2, PickConfig())
    full, _, _, _ = _pick(_stack(), 2, PickConfig(**LEGACY_PICK))
    assert clear.outcome == full.outcome == SUCCESS
    assert clear.steps < full.steps / 4  # the lift ends once nothing is above or touching it
    assert full.rise > 0.3 and 0.0 < clear.rise < 0.1


def test_clear_lift_keeps_stepping_while_the_object_carries_another() -> None:
    # Box 2 rests on box 1: lifting 1 carries 2, which keeps touching it; the lift is not
    # free until 2 slides off or the lift reaches its top.
    specs = [BoxSpec(1, (0.0, 0.0, PUDDING[2] / 2.0), PUDDING),
             BoxSpec(2, (0.08, 0.0, PUDDING[2] + 0.02), (0.07, 0.07, 0.04))]  # fmt: skip
    result, before, after, _ = _pick(specs, 1, PickConfig())
    alone, _, _, _ = _pick(specs[:1], 1, PickConfig())
    assert result.outcome == alone.outcome == SUCCESS
    assert result.steps > alone.steps  # lifted on while box 2 still touched it
    assert np.linalg.norm(after[2] - before[2]) > 0.005  # box 2 lost its support


def test_wrong_object_is_carried_to_the_top_of_the_lift_before_it_is_let_go() -> None:
    # Box 2 covers the middle of box 1; the cup aimed at 1 seals on 2 (contact_other). In
    # the clear lift, 2 is carried to the lift's top as in the full lift, then falls.
    a = math.radians(15.0)
    lean = (0.0, math.sin(a / 2.0), 0.0, math.cos(a / 2.0))
    specs = [BoxSpec(1, (0.0, 0.0, PUDDING[2] / 2.0), PUDDING),
             BoxSpec(2, (0.04, 0.0, 0.06), (0.12, 0.05, 0.03), lean, mass=0.2)]  # fmt: skip
    pick = PickConfig(lift_height=0.3)
    clear, _, _, _ = _pick(specs, 1, pick)
    full, _, _, _ = _pick(specs, 1, dataclasses.replace(pick, **LEGACY_PICK))
    assert clear.outcome == full.outcome == CONTACT_OTHER
    assert clear.rise == pytest.approx(full.rise, abs=0.02)
    assert clear.steps < full.steps


def test_settle_rest_test_matches_a_check_of_every_speed() -> None:
    # The early-exit speed test must decide as a full max-speed test would, step by step.
    with BulletClient("tiny") as client:
        world = build_box_world(client, stacked_boxes(np.random.default_rng(3), 4, 3, 0.03), SCENE)
        limit = 2e-3
        moving: list[int] = []
        for _ in range(200):
            client.stepSimulation()
            speeds = [np.linalg.norm(client.getBaseVelocity(o.body_id)[0]) for o in world.objects.values()]  # fmt: skip
            assert world._all_slow(limit**2, moving) == (max(speeds) < limit)


def test_settle_ends_with_the_rest_test_not_a_fixed_second() -> None:
    specs = [BoxSpec(1, (0.0, 0.0, PUDDING[2] / 2.0), PUDDING)]
    with BulletClient("tiny") as client:
        world = build_box_world(client, specs, SCENE)
        for _ in range(240):
            client.stepSimulation()
        quick = world.settle(SimSettings())
        legacy = world.settle(SimSettings(**LEGACY_SIM))
    assert quick.steps == SimSettings().settle_hold_steps and not quick.timeout
    assert legacy.steps == 240


def _cfg(**kw) -> EvalConfig:
    base = dict(policies=["sph"], difficulties=["easy"], episodes=1, progress=False,
                scene=SCENE, fill_rounds=2)  # fmt: skip
    return EvalConfig(**{**base, **kw})


def test_scene_cache_starts_every_episode_from_the_same_snapshot(tmp_path) -> None:
    cfg = _cfg()
    scenes = GeneratedScenes(SCENE, cfg.base_seed, cfg.fill_rounds, str(tmp_path / "scenes"))
    task = EpisodeTask("sph", "easy", 0, False)
    first, _ = run_one(cfg, scenes, task, None)
    snapshot = scenes.snapshot_path("easy", 0)
    assert snapshot.exists()
    mtime = snapshot.stat().st_mtime_ns
    again, _ = run_one(cfg, scenes, task, None)
    assert snapshot.stat().st_mtime_ns == mtime  # read, not rebuilt
    assert first.log_bytes() == again.log_bytes()  # deterministic from the snapshot
    with BulletClient("tiny") as a, BulletClient("tiny") as b:
        built = GeneratedScenes(SCENE, cfg.base_seed, cfg.fill_rounds).build(a, "easy", 0)
        restored = scenes.build(b, "easy", 0)
        assert built.ids == restored.ids
        assert [o.category for o in built.objects.values()] == [
            o.category for o in restored.objects.values()
        ]
        for oid in built.ids:
            np.testing.assert_allclose(built.pose(oid)[0], restored.pose(oid)[0], atol=1e-9)
    # another scene config never reads this snapshot
    other = GeneratedScenes(dataclasses.replace(SCENE, solver_iterations=40), cfg.base_seed,
                            cfg.fill_rounds, str(tmp_path / "scenes"))  # fmt: skip
    assert other.snapshot_path("easy", 0) != snapshot


def test_episode_logs_are_byte_identical_across_runs_with_the_speed_settings(tmp_path) -> None:
    cfg = _cfg(policies=["random"])
    task = EpisodeTask("random", "easy", 1, False)
    logs = []
    for k in range(2):
        scenes = GeneratedScenes(SCENE, cfg.base_seed, cfg.fill_rounds, str(tmp_path / f"s{k}"))
        logs.append(run_one(cfg, scenes, task, None)[0].log_bytes())
    assert logs[0] == logs[1]


def test_profiler_counts_the_steps_of_every_phase() -> None:
    cfg = _cfg()
    scenes = GeneratedScenes(SCENE, cfg.base_seed, cfg.fill_rounds)
    prof = PhaseProfiler()
    with prof.patched():
        result, _ = run_one(cfg, scenes, EpisodeTask("sph", "easy", 0, False), None)
    attempts = [r for r in result.records if r["event"] == "attempt"]
    logged = sum(r["steps"] + r["settle_steps"] for r in attempts)
    phases = ("approach", "lift", "press", "settle")
    assert sum(prof.stats[p].steps for p in phases if p in prof.stats) == logged
    assert prof.stats["build"].steps > 0 and prof.stats["settle"].calls == len(attempts)
    assert "| approach |" in prof.table()


def _beside_a_taller_box() -> tuple[list[BoxSpec], Approach]:
    """A flat box and, 1 mm beyond its +x side, a box 5 cm taller; the pick point is 1 cm
    inside that side, so a cup 3 cm above the face overlaps the taller box's side."""
    from priors.workspace import SUCTION_CUP_RADIUS

    half = PUDDING[0] / 2.0
    tall = (0.06, 0.06, PUDDING[2] + 0.05)
    specs = [BoxSpec(1, (0.0, 0.0, PUDDING[2] / 2.0), PUDDING),
             BoxSpec(2, (half + 0.031, 0.0, tall[2] / 2.0), tall)]  # fmt: skip
    point = np.array([half - SUCTION_CUP_RADIUS + 0.005, 0.0, PUDDING[2]])
    return specs, Approach(None, point, np.array([0.0, 0.0, 1.0]), 0.0, 0.03, False)


def test_a_cup_placed_into_a_neighbour_starts_further_out_and_meets_it_on_the_way() -> None:
    specs, plan = _beside_a_taller_box()
    outcomes = {}
    for fallback in (0.10, 0.0):
        with BulletClient("tiny") as client:
            world = build_box_world(client, specs, SCENE)
            for _ in range(60):
                client.stepSimulation()
            pick = PickConfig(prepick_fallback_clearance=fallback)
            cup = SuctionCup(client, pick, PARK)
            outcomes[fallback] = _execute(world, cup, 1, plan, world.pile_top(), pick)
    assert outcomes[0.0].outcome == COLLISION_AT_PREPICK
    assert outcomes[0.10].outcome == CONTACT_OTHER and outcomes[0.10].touched == [2]
