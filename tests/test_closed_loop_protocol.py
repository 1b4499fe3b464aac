"""The paper's closed-loop protocol: 6D approach, physical covered picks, refusals counted
once, every object in reach at the start, both success rules, the replanning study.

Hand-built box scenes (TinyRenderer, nothing rendered), lifts lowered to save steps.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

from generators.bullet import BulletClient
from generators.sim.config import SimConfig
from labelkit.closed_loop.config import EvalConfig
from labelkit.closed_loop.episode import (
    PLAN_EXHAUSTED,
    _entries,
    _next_entry,
    _State,
    run_episode,
)
from labelkit.closed_loop.scenes import BoxScenes, GeneratedScenes
from labelkit.evaluation import run_eval
from labelkit.picking.attempt import attempt_pick
from labelkit.picking.config import PickConfig, SimSettings
from labelkit.picking.outcomes import CONTACT_OTHER, DROPPED, NOT_EXPOSED, SUCCESS, SURFACE_TILT
from labelkit.picking.suction import SuctionCup
from labelkit.picking.targets import targets_from_ids
from labelkit.picking.world import BoxSpec, build_box_world
from priors.workspace import WORKSPACE_HALF_EXTENT
from tests.fixtures.closed_loop import PUDDING, FixedOrder, _cfg

PARK = np.array([0.3, -0.3, 0.5])


def _tilted(angle_deg: float) -> list[BoxSpec]:
    """A static wedge (mass 0) whose top face is tilted ``angle_deg`` about world x, and a
    pudding box (id 2) lying on that face, both with high friction so it stays."""
    a = math.radians(angle_deg)
    quat = (math.sin(a / 2.0), 0.0, 0.0, math.cos(a / 2.0))
    normal = np.array([0.0, -math.sin(a), math.cos(a)])
    wedge_c = np.array([0.0, 0.0, 0.05])
    wedge_ext = (0.2, 0.2, 0.04)
    box_c = wedge_c + normal * (wedge_ext[2] / 2.0 + PUDDING[2] / 2.0 + 0.0005)
    return [
        BoxSpec(1, tuple(wedge_c), wedge_ext, quat, mass=0.0, friction=1.0),
        BoxSpec(2, tuple(box_c), PUDDING, quat, mass=0.187, friction=1.0),
    ]


def _pick_once(specs, target: int, pick: PickConfig, settle_steps: int = 60):
    scene = SimConfig(width=64, height=48, renderer="tiny")
    with BulletClient("tiny") as client:
        world = build_box_world(client, specs, scene)
        for _ in range(settle_steps):
            client.stepSimulation()
        before = world.positions()
        cup = SuctionCup(client, pick, PARK)
        result = attempt_pick(world, cup, target, PARK, pick)
        for _ in range(120):
            client.stepSimulation()
        after = world.positions()
        return result, before, after


def test_face_tilted_40_degrees_is_picked_along_its_normal() -> None:
    pick = PickConfig(lift_height=0.3)
    result, _, _ = _pick_once(_tilted(40.0), 2, pick)
    assert result.outcome == SUCCESS
    assert result.tilt_deg == pytest.approx(40.0, abs=1.0)  # the approach axis's tilt
    assert result.touched == [2]
    # The vertical-only cup refuses the same face before moving.
    vertical = PickConfig(lift_height=0.3, approach="vertical", max_surface_tilt_deg=25.0)
    refused, _, _ = _pick_once(_tilted(40.0), 2, vertical)
    assert refused.outcome == SURFACE_TILT and refused.steps == 0


def test_approach_beyond_the_reach_limit_is_refused() -> None:
    pick = PickConfig(lift_height=0.3, max_approach_tilt_deg=30.0)
    result, _, _ = _pick_once(_tilted(40.0), 2, pick)
    assert result.outcome == SURFACE_TILT


def _covered() -> list[BoxSpec]:
    """Box 1 flat; box 2 leans over its middle, one end on the table (after settling)."""
    a = math.radians(15.0)
    lean = (0.0, math.sin(a / 2.0), 0.0, math.cos(a / 2.0))
    return [BoxSpec(1, (0.0, 0.0, PUDDING[2] / 2.0), PUDDING),
            BoxSpec(2, (0.04, 0.0, 0.06), (0.12, 0.05, 0.03), lean, mass=0.2)]  # fmt: skip


def test_covered_object_chosen_by_a_policy_is_attempted_and_lifts_its_cover() -> None:
    pick = PickConfig(lift_height=0.25)
    result, before, after = _pick_once(_covered(), 1, pick, settle_steps=240)
    assert result.outcome == CONTACT_OTHER and result.covered
    assert result.touched == [2] and result.steps > 0  # the robot moved: no free refusal
    assert result.rise > 0.1  # suction sealed on the cover and lifted it...
    assert after[2][2] < before[2][2] + 0.02  # ...and let it go: it fell back on the scene
    # (where it lands is chaotic: a box dropped from 18 cm on a box may stay or slide off)
    episode = _run(_covered(), FixedOrder([1, 2]), _cfg(sim=SimSettings()))
    first = [r for r in episode.records if r["event"] == "attempt"][0]
    assert first["target"] == 1 and first["executed"] and first["outcome"] == CONTACT_OTHER
    assert first["touched"] == [2] and first["rise"] > 0.1
    # The optional pre-check refuses the same pick without motion.
    refusing = PickConfig(lift_height=0.25, refuse_not_exposed=True)
    refused, _, _ = _pick_once(_covered(), 1, refusing, settle_steps=240)
    assert refused.outcome == NOT_EXPOSED and refused.steps == 0
    stopping = PickConfig(lift_height=0.25, on_wrong_contact="stop")
    pressed, _, _ = _pick_once(_covered(), 1, stopping, settle_steps=240)
    assert pressed.outcome == CONTACT_OTHER and pressed.rise == 0.0


def test_a_wrong_grip_with_bin_leaves_the_scene() -> None:
    # The cup seals on the cover (box 2) instead of box 1 and carries it away: out of the
    # scene, logged as a wrong pick, neither a success nor a residual (rc).
    import dataclasses

    cfg = _cfg(sim=SimSettings())
    cfg = dataclasses.replace(cfg, pick=dataclasses.replace(cfg.pick, on_wrong_contact="bin"))
    result, _, after = _pick_once(_covered(), 1, cfg.pick, settle_steps=240)
    assert result.outcome == CONTACT_OTHER and result.binned and result.object == 2
    assert 2 not in after and 1 in after
    episode = _run(_covered(), FixedOrder([1, 2]), cfg)
    first = [r for r in episode.records if r["event"] == "attempt"][0]
    assert first["outcome"] == CONTACT_OTHER and first["binned"] == 2
    assert first["residuals"] == []
    targets = [r["target"] for r in episode.records if r["event"] == "attempt"]
    assert 2 not in targets  # gone: never offered again
    assert episode.metrics.wrong_picks == 1 and episode.metrics.rc == 0


def test_covered_object_pulled_out_from_under_its_cover_moves_it() -> None:
    # Box 2 rests on box 1's far end, outside the cup's footprint: the pick succeeds and
    # box 2 loses its support.
    scene = [BoxSpec(1, (0.0, 0.0, PUDDING[2] / 2.0), PUDDING),
             BoxSpec(2, (0.08, 0.0, PUDDING[2] + 0.02), (0.07, 0.07, 0.04))]  # fmt: skip
    episode = _run(scene, FixedOrder([1, 2]))
    first = [r for r in episode.records if r["event"] == "attempt"][0]
    assert first["outcome"] == SUCCESS and first["od_cm"] >= 0.5


def _run(specs, policy, cfg: EvalConfig | None = None):
    cfg = cfg or _cfg()
    with BulletClient("tiny") as client:
        world = build_box_world(client, specs, cfg.scene)
        return run_episode(world, policy, cfg, np.random.default_rng(0), {}, "easy-e0")


def test_refused_object_is_not_offered_again_until_it_moves() -> None:
    specs = [*_tilted(40.0), BoxSpec(3, (0.2, 0.2, PUDDING[2] / 2.0), PUDDING)]
    cfg = _cfg(pick=PickConfig(lift_height=0.25, approach="vertical"))
    result = _run(specs, FixedOrder([2, 3]), cfg)
    attempts = [(r["target"], r["outcome"]) for r in result.records if r["event"] == "attempt"]
    assert attempts == [(2, SURFACE_TILT), (3, SUCCESS)]  # 2 is refused once, not twice
    assert result.metrics.refusals == 1 and result.metrics.executed == 1
    assert result.metrics.sr == pytest.approx(50.0)  # a refusal is one failed attempt
    assert result.metrics.end_reason == PLAN_EXHAUSTED

    with BulletClient("tiny") as client:
        world = build_box_world(client, specs, cfg.scene)
        truth = world.arrays()
        plan = _entries(targets_from_ids([2, 3], truth), truth)
        state = _State(plan=plan, refused={2: world.pose(2)})
        assert _next_entry(world, state, cfg) == 1  # object 3
        centre, quat = world.pose(2)
        client.resetBasePositionAndOrientation(
            world.objects[2].body_id, (centre + [0.003, 0, 0]).tolist(), quat.tolist()
        )
        assert _next_entry(world, state, cfg) == 1  # 3 mm: still the same pose
        client.resetBasePositionAndOrientation(
            world.objects[2].body_id, (centre + [0.01, 0, 0]).tolist(), quat.tolist()
        )
        assert _next_entry(world, state, cfg) == 0  # moved 1 cm: object 2 offered again


def test_generated_episode_starts_with_every_object_in_reach() -> None:
    scene = SimConfig(width=64, height=48, renderer="tiny", difficulty_objects={"easy": 24})
    cfg = _cfg(scene=scene, sim=SimSettings(settle_min_steps=60))
    source = GeneratedScenes(scene, cfg.base_seed, fill_rounds=12)
    with BulletClient("tiny") as client:
        world = source.build(client, "easy", 0)
        assert sorted(world.ids) == list(range(1, 25))
        result = run_episode(world, FixedOrder([]), cfg, np.random.default_rng(0), {}, "e")
        start = result.records[0]
        assert start["spill"] == 0 and start["n0"] == 24 and start["objects_built"] == 24
        for p in world.positions().values():
            assert max(abs(p[0]), abs(p[1])) <= WORKSPACE_HALF_EXTENT


def _tall_box() -> list[BoxSpec]:
    """A cracker box standing on end: its centre is 0.105 m under the face the cup takes."""
    return [BoxSpec(1, (0.0, 0.0, 0.105), (0.06, 0.158, 0.21), mass=0.411)]


@pytest.mark.parametrize(
    ("rule", "specs", "expected"),
    [
        ("physical", [BoxSpec(1, (0.0, 0.0, PUDDING[2] / 2.0), PUDDING)], SUCCESS),
        ("paper", [BoxSpec(1, (0.0, 0.0, PUDDING[2] / 2.0), PUDDING)], SUCCESS),
        ("physical", _tall_box(), SUCCESS),
        ("paper", _tall_box(), DROPPED),  # the paper's 0.05 m test fails a tall box
    ],
)
def test_success_rules(rule: str, specs, expected: str) -> None:
    result, _, _ = _pick_once(specs, 1, PickConfig(lift_height=0.35, success_rule=rule))
    assert result.outcome == expected
    if rule == "paper":
        assert (result.ee_to_object < 0.05) == (expected == SUCCESS)


def test_results_say_which_rule_made_them(tmp_path) -> None:
    cfg = _cfg(pick=PickConfig(lift_height=0.25, success_rule="paper"))
    scenes = BoxScenes({"easy": [[BoxSpec(1, (0.0, 0.0, 0.02), PUDDING)]]}, cfg.scene)
    run_eval(cfg, tmp_path, scenes=scenes)
    (row,) = json.loads((tmp_path / "results.json").read_text())
    assert row["success_rule"] == "paper" and row["approach"] == "normal"
    assert {"refusals", "executed"} <= set(row)
    assert "success rule: paper" in (tmp_path / "results.md").read_text()
    assert (tmp_path / "failures.png").read_bytes().startswith(b"\x89PNG\r\n\x1a\n")


def test_replanning_study_writes_table_two_and_reuses_cells(tmp_path, monkeypatch) -> None:
    from labelkit.studies import replanning, settings_registry

    config = tmp_path / "study.toml"
    config.write_text(
        "[study.replanning]\nintervals = [1, 2]\n\n[eval]\npolicies = ['distance']\n"
        "difficulties = ['easy']\nepisodes = 1\nprogress = false\n"
    )
    calls = []

    def fake_run_eval(cfg, out):
        calls.append(cfg.interval)
        return _FakeReport(cfg.interval)

    monkeypatch.setattr(replanning, "run_eval", fake_run_eval)
    args = argparse.Namespace(config=config, out=tmp_path / "out", mode=None, workers=None,
                              overrides=[], study_settings=settings_registry())  # fmt: skip
    assert replanning.main(args) == 0
    assert calls == [1, 2]
    table = json.loads((tmp_path / "out" / "replanning.json").read_text())
    assert [r["Interval"] for r in table["rows"]] == [1, 2]
    assert table["rows"][1]["SR easy (%)"] == 80.0
    assert table["rows"][1]["LD tail easy"] is None  # a cell without it still tabulates
    for name in ("replanning.md", "replanning.csv", "replanning.png"):
        assert (tmp_path / "out" / name).stat().st_size > 0
    assert replanning.main(args) == 0
    assert calls == [1, 2]  # the rerun reused both cells


class _FakeRow:
    def __init__(self, interval: int) -> None:
        self.interval = interval

    def to_json(self) -> dict:
        return {"sr": 100.0 - 10.0 * self.interval, "ld": float(self.interval),
                "privileged": True}  # fmt: skip


class _FakeReport:
    def __init__(self, interval: int) -> None:
        self.rows = [_FakeRow(interval)]


def test_renders_print_no_vendor_line() -> None:
    # In a child process, as from the CLI: pytest's fd capture hides sys.stdout's fd.
    import os
    import subprocess
    import sys
    from pathlib import Path

    code = (
        "from generators.bullet import BulletClient\n"
        "from generators.sim.config import SimConfig\n"
        "from labelkit.closed_loop.observation import render\n"
        "from labelkit.picking.world import BoxSpec, build_box_world\n"
        "with BulletClient('auto') as c:\n"
        "    w = build_box_world(c, [BoxSpec(1, (0, 0, 0.02), (0.1, 0.1, 0.04))], SimConfig())\n"
        "    for _ in range(3):\n"
        "        render(w, 64, 48, 42.0)\n"
        "print('done')\n"
    )
    root = str(Path(__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr[-500:]
    assert done.stdout == "done\n"
    assert "ven =" not in done.stderr


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"approach": "sideways"}, "approach"),
        ({"max_approach_tilt_deg": 95.0}, "max_approach_tilt_deg"),
        ({"success_rule": "lenient"}, "success_rule"),
        ({"on_wrong_contact": "ignore"}, "on_wrong_contact"),
        ({"press_depth": -0.01}, "press_depth"),
    ],
)
def test_pick_config_rejects_bad_protocol_fields(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        PickConfig(**kwargs)


def test_ld_tail_ignores_objects_picked_between_plans() -> None:
    from labelkit.closed_loop.metrics import episode_metrics, plan_tail

    assert plan_tail([5, 6, 7, 8, 9], [7, 8, 9]) == [7, 8, 9]
    plans = [[5, 6, 7, 8, 9], [7, 9, 8]]
    m = episode_metrics([], plans, [0.01], n0=5, spill=0, end_reason="cleared")
    assert m.ld == 4.0  # two deletions (the picks) and two substitutions (the swap)
    assert m.ld_tail == 2.0  # [7, 8, 9] -> [7, 9, 8]
