"""The physics labeller: exact scene rebuilds, grounded rankings, stored outcomes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from generators.sim.config import SimConfig
from generators.sim.generate import generate_scene_samples
from labelkit.physics.config import PhysicsConfig
from labelkit.physics.labeller import ReplayMismatch, check_replay, replay
from labelkit.physics.rank import FORMAT, rank_state, sample_rng
from labelkit.physics.trial import box_state
from labelkit.picking.world import BoxSpec

PARK = np.array([0.3, -0.3, 0.5])


def _bridge() -> list[BoxSpec]:
    """A plank (id 3) lying across two standing boxes (ids 1 and 2), and a loose box (4)."""
    support = (0.06, 0.06, 0.10)
    plank = (0.26, 0.08, 0.03)
    return [
        BoxSpec(1, (-0.08, 0.0, 0.05), support, mass=0.3),
        BoxSpec(2, (0.08, 0.0, 0.05), support, mass=0.3),
        BoxSpec(3, (0.0, 0.0, 0.10 + 0.015), plank, mass=0.2),
        BoxSpec(4, (0.0, 0.22, 0.02), (0.09, 0.07, 0.04), mass=0.1),
    ]


def _scene() -> SimConfig:
    return SimConfig(object_set="primitives", renderer="tiny", width=64, height=48)


def _rank(cfg: PhysicsConfig, order: list[int]):
    state = box_state(_bridge())
    return rank_state(
        state,
        lambda s: list(order),
        PARK,
        cfg,
        _scene(),
        sample_rng(cfg, "bridge"),
        first_sph=order,
    )


def test_plank_across_two_boxes_comes_first():
    # The prior puts the supports first; the physics labeller must put the plank on top
    # before both of them.
    cfg = PhysicsConfig(top_m=3, random_m=0, audit_k=0)
    result = _rank(cfg, [1, 2, 3, 4])
    assert sorted(result.ranking) == [1, 2, 3, 4]
    ranking = result.ranking
    assert ranking.index(3) < ranking.index(1) and ranking.index(3) < ranking.index(2)
    outcomes = {t.trial.target: t.trial for t in result.tried}
    assert outcomes[3].success and not outcomes[3].disturbing
    for support in (1, 2):  # a support either cannot be picked or drags the plank with it
        assert not outcomes[support].success or outcomes[support].disturbing


def test_ranking_is_deterministic_and_outcomes_are_json():
    cfg = PhysicsConfig(top_m=2, random_m=1, audit_k=0)
    a, b = _rank(cfg, [1, 2, 3, 4]), _rank(cfg, [1, 2, 3, 4])
    assert a.ranking == b.ranking and a.to_json(cfg) == b.to_json(cfg)
    doc = json.loads(a.to_json(cfg))
    assert doc["format"] == FORMAT and doc["search"] == "one_step"
    assert {o["id"] for o in doc["outcomes"]} | set(doc["untried"]) == {1, 2, 3, 4}
    assert all(o["depth"] == 0 for o in doc["outcomes"])


def test_greedy_search_continues_from_the_state_a_pick_leaves():
    cfg = PhysicsConfig(search="greedy", depth=2, top_m=2, random_m=0, audit_k=0, extend=1)
    result = _rank(cfg, [3, 4, 1, 2])
    assert sorted(result.ranking) == [1, 2, 3, 4]
    assert result.ranking[0] == 3
    depths = {t.depth for t in result.tried}
    assert depths == {0, 1}
    assert all(t.trial.target != 3 for t in result.tried if t.depth == 1)  # 3 is gone


def test_no_success_among_candidates_extends_in_sph_order():
    # Supports first and one candidate: the support fails, so the next objects are tried.
    cfg = PhysicsConfig(top_m=1, random_m=0, audit_k=0, extend=3)
    result = _rank(cfg, [1, 3, 2, 4])
    tried = [t.trial.target for t in result.tried]
    assert tried[0] == 1 and len(tried) >= 2
    assert result.ranking[0] == next(t.trial.target for t in result.tried if t.trial.success)


def _stored(sample) -> dict:
    return {
        "sample_id": sample.sample_id,
        "objects": [
            {"id": o.id, "center_world": o.center_world, "quat_world": o.quat_world}
            for o in sample.objects
        ],
    }


def test_replay_rebuilds_the_stored_poses_exactly():
    scene = SimConfig(
        object_set="primitives", renderer="tiny", width=64, height=48, states_per_scene=3,
        difficulty_objects={"easy": 6, "moderate": 8, "hard": 10},
    )  # fmt: skip
    samples = list(generate_scene_samples(scene, "easy", 0, 1234))
    states = dict(replay(scene, "easy", 1234, [s.step for s in samples]))
    assert sorted(states) == [s.step for s in samples]
    for sample in samples:
        state = states[sample.step]
        check_replay(state, _stored(sample))  # within 1e-6
        stored = {o.id: np.asarray(o.center_world) for o in sample.objects}
        worst = max(float(np.abs(b.center - stored[b.object_id]).max()) for b in state.bodies)
        assert worst <= 1e-6
    moved = _stored(samples[-1])
    moved["objects"][0]["center_world"] = tuple(
        np.asarray(moved["objects"][0]["center_world"]) + 1e-4
    )
    with pytest.raises(ReplayMismatch, match="differs from the stored poses"):
        check_replay(states[samples[-1].step], moved)


CONFIG = """
[generate]
seed = 3
samples = {{ easy = 2 }}
{source}
[generate.sim]
width = 64
height = 48
renderer = "tiny"
states_per_scene = 2
difficulty_objects = {{ easy = 5, moderate = 6, hard = 8 }}

[label]
[[label.labelers]]
name = "offline"
provider = "offline"
samples = 2

[[label.labelers]]
name = "physics"
provider = "physics"
samples = 1

[label.physics]
top_m = 2
random_m = 1
audit_k = 1

[aggregate]
val_samples = 0

[build]
workers = 1
"""


def _labelkit(*args: str) -> subprocess.CompletedProcess:
    code = "import sys; from labelkit.cli import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=600
    )


def test_build_stores_physics_outcomes_in_the_label_rows(tmp_path: Path):
    cfg = tmp_path / "physics.toml"
    cfg.write_text(CONFIG.format(source=""))
    out = tmp_path / "out"
    run = _labelkit("build", str(cfg), "--out", str(out))
    assert run.returncode == 0, run.stderr
    rows = pq.read_table(next((out / "label" / "data").glob("*.parquet"))).to_pylist()
    physics = [r for r in rows if r["labeler"] == "physics"]
    assert len(physics) == 2 and all(r["valid"] and r["model"] == "physics-sim" for r in physics)
    for row in physics:
        doc = json.loads(row["raw_text"])
        assert doc["format"] == FORMAT
        offline_first = {r["ranking"][0] for r in rows if r["labeler"] == "offline"
                         and r["sample_id"] == row["sample_id"]}  # fmt: skip
        tried = {o["id"] for o in doc["outcomes"]}
        assert offline_first <= tried  # the audit's picks were tried
        assert set(row["ranking"]) == tried | set(doc["untried"])
    bench = pq.read_table(next((out / "benchmark" / "data").rglob("*.parquet")), columns=["labels"])
    labelers = {lab["labeler"] for labels in bench.column("labels").to_pylist() for lab in labels}
    assert labelers == {"offline", "physics"}
    card = (out / "benchmark" / "README.md").read_text()
    assert "### Physics audit" in card and "| offline |" in card
    audit = json.loads((out / "benchmark" / "label_audit.json").read_text())
    assert "offline" in json.dumps(audit)


def test_real_frames_are_refused_with_exit_2(tmp_path: Path):
    cfg = tmp_path / "real.toml"
    cfg.write_text(CONFIG.format(source=f'source = "real"\nreal_dir = "{tmp_path}"'))
    out = tmp_path / "out"
    run = _labelkit("build", str(cfg), "--out", str(out))
    assert run.returncode == 2
    assert "physics labeller works on simulated scenes only" in run.stderr
    assert "Traceback" not in run.stderr and not out.exists()


def test_plan_counts_the_physics_core_seconds(tmp_path: Path):
    cfg = tmp_path / "physics.toml"
    cfg.write_text(CONFIG.format(source=""))
    run = _labelkit("build", str(cfg), "--out", str(tmp_path / "out"), "--plan")
    assert run.returncode == 0, run.stderr
    line = next(x for x in run.stdout.splitlines() if x.strip().startswith("physics"))
    assert "core-hours" in line and "easy" in line and "core-s per sample" in line
    assert not (tmp_path / "out").exists()


def test_greedy_ranking_keeps_objects_a_pick_knocked_away():
    from labelkit.physics.rank import _complete

    assert _complete([3, 1], [1, 2, 3, 4]) == [3, 1, 2, 4]
    assert _complete([], [2, 1]) == [2, 1]
