"""Closed-loop evaluator: known-answer picks on hand-built scenes, metrics, determinism.

Scenes are box primitives built directly with ``BulletClient`` (TinyRenderer, tiny image
sizes) so every test knows its answer; lifts are lowered to 0.25 m to save steps.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from generators.bullet import BulletClient
from labelkit.closed_loop.config import EvalConfig
from labelkit.closed_loop.episode import CLEARED, run_episode
from labelkit.closed_loop.metrics import levenshtein, summarize
from labelkit.closed_loop.policies import POLICIES, make_policy
from labelkit.closed_loop.run import EpisodeTask, run_one
from labelkit.closed_loop.scenes import BoxScenes, stacked_boxes
from labelkit.evaluation import run_eval
from labelkit.picking.config import PickConfig, SimSettings
from labelkit.picking.outcomes import CONTACT_OTHER, NOT_EXPOSED, SUCCESS
from labelkit.picking.world import BoxSpec, build_box_world
from tests.fixtures.closed_loop import PUDDING, FixedOrder, _cfg


def _episode(specs: list[BoxSpec], policy, cfg: EvalConfig | None = None):
    cfg = cfg or _cfg()
    with BulletClient("tiny") as client:
        world = build_box_world(client, specs, cfg.scene)
        return run_episode(world, policy, cfg, np.random.default_rng(0), {"test": 1}, "easy-e0")


def _attempts(result) -> list[dict]:
    return [r for r in result.records if r["event"] == "attempt"]


def _flat(oid: int, x: float, y: float, level: int = 0, mass: float = 0.187) -> BoxSpec:
    z = PUDDING[2] * (level + 0.5) + 0.001 * level
    return BoxSpec(oid, (x, y, z), PUDDING, mass=mass)


def test_isolated_box_is_picked_first_try() -> None:
    result = _episode([_flat(1, 0.05, -0.05)], FixedOrder([1]))
    (attempt,) = _attempts(result)
    assert attempt["outcome"] == SUCCESS
    assert attempt["touched"] == [1]
    assert result.metrics.sr == 100.0 and result.metrics.end_reason == CLEARED
    assert result.metrics.rc == 0 and result.metrics.od == 0.0


def test_covered_box_fails_first_and_succeeds_after_its_cover() -> None:
    scene = [_flat(1, 0.0, 0.0), _flat(2, 0.01, 0.0, level=1)]  # box 2 lies on box 1
    under_first = _episode(scene, FixedOrder([1, 2]))
    first = _attempts(under_first)[0]
    assert first["target"] == 1
    assert first["outcome"] != SUCCESS or first["od_cm"] > 0.0
    assert first["outcome"] == CONTACT_OTHER  # the cup meets the cover, not box 1
    assert first["executed"] and first["covered"]
    refusing = _cfg(pick=PickConfig(lift_height=0.25, refuse_not_exposed=True))
    assert _attempts(_episode(scene, FixedOrder([1, 2]), refusing))[0]["outcome"] == NOT_EXPOSED

    cover_first = _episode(scene, FixedOrder([2, 1]))
    outcomes = [(a["target"], a["outcome"]) for a in _attempts(cover_first)]
    assert outcomes == [(2, SUCCESS), (1, SUCCESS)]
    assert cover_first.metrics.sr == 100.0
    assert under_first.metrics.sr < cover_first.metrics.sr


def test_partly_covered_box_picked_first_disturbs_its_neighbour() -> None:
    # Box 2 rests on box 1's far end; box 1's centre is exposed, so the pick succeeds
    # but drags box 2 (it loses its support).
    scene = [_flat(1, 0.0, 0.0), BoxSpec(2, (0.08, 0.0, 0.0383 + 0.02), (0.07, 0.07, 0.04))]
    first = _attempts(_episode(scene, FixedOrder([1, 2])))[0]
    assert first["target"] == 1 and first["outcome"] == SUCCESS
    assert first["od_cm"] >= 0.5  # box 2 moved by at least the 5 mm threshold


def test_object_knocked_out_of_the_workspace_is_residual() -> None:
    # A tall box stands on the outer end of a flat box at the workspace edge; lifting
    # the flat box topples it past |x| = WORKSPACE_HALF_EXTENT. The tower's weight 5.5 cm
    # off the cup peels a real cup (seal_lost: test_seal.py) and a lift ramped up at an
    # arm's acceleration leaves the tower standing; the residual is the point here, so
    # the cup's seal is rigid and the lift starts at full speed, jerking the base.
    base = BoxSpec(1, (0.29, 0.0, 0.019), (0.14, 0.09, 0.038))
    tower = BoxSpec(2, (0.345, 0.0, 0.038 + 0.088 + 0.001), (0.045, 0.092, 0.176), mass=0.5)
    cfg = _cfg(pick=PickConfig(lift_height=0.25, seal="rigid", lift_accel=0.0))
    result = _episode([base, tower], FixedOrder([1, 2]), cfg)
    first = _attempts(result)[0]
    assert first["outcome"] == SUCCESS
    assert first["residuals"] == [2]
    assert result.metrics.rc == 1 and result.metrics.spill == 0
    assert result.metrics.left == 1


def test_initial_spill_is_not_action_residual() -> None:
    result = _episode([_flat(1, 0.0, 0.0), _flat(2, 0.42, 0.0)], FixedOrder([1]))
    start = result.records[0]
    assert start["spill"] == 1 and start["spill_ids"] == [2] and start["n0"] == 1
    assert result.metrics.rc == 0 and result.metrics.succ == 1


@pytest.mark.parametrize(
    ("a", "b", "expected"),
    [
        ([], [], 0),
        ([1, 2, 3], [1, 2, 3], 0),
        ([1, 2, 3], [2, 3], 1),  # the first pick removed
        ([1, 2, 3, 4], [2, 1, 3, 4], 2),  # a swap is two substitutions
        ([1, 2, 3], [3, 2, 1], 2),
        ([5, 6, 7, 8, 9], [7, 8, 9], 2),  # two picks between replans
        ([1, 2, 3], [4, 5, 6], 3),
        ([1, 2], [], 2),
    ],
)
def test_levenshtein_known_pairs(a: list[int], b: list[int], expected: int) -> None:
    assert levenshtein(a, b) == expected
    assert levenshtein(b, a) == expected


def test_summarize_mean_and_sample_std() -> None:
    s = summarize([1.0, 2.0, 3.0, float("inf")])
    assert s.mean == pytest.approx(2.0) and s.std == pytest.approx(1.0)
    assert summarize([4.0]).std == 0.0


def test_episode_log_is_deterministic() -> None:
    specs = stacked_boxes(np.random.default_rng(3), stacks=2, height=2, offset=0.05)
    cfg = _cfg(policies=["random"])
    scenes = BoxScenes({"easy": [specs]}, cfg.scene)
    task = EpisodeTask("random", "easy", 0, frames=False)
    first, _ = run_one(cfg, scenes, task, out_dir=None)
    second, _ = run_one(cfg, scenes, task, out_dir=None)
    assert first.log_bytes() == second.log_bytes()
    assert b"seconds" not in first.log_bytes()  # wall-clock timings stay out of the log
    assert len(first.plan_seconds) >= 1


def test_replanning_interval_follows_the_remaining_plan() -> None:
    specs = [_flat(i + 1, -0.2 + 0.13 * i, 0.1) for i in range(4)]
    every = _episode(specs, make_policy("distance"), _cfg(interval=1))
    rarely = _episode(specs, make_policy("distance"), _cfg(interval=3))
    plans = lambda r: [p["plan"] for p in r.records if p["event"] == "plan"]  # noqa: E731
    assert len(plans(every)) == 4
    assert len(plans(rarely)) == 2  # after 3 picks, one replan for the last object
    assert rarely.metrics.ld == pytest.approx(levenshtein(*plans(rarely)))
    assert [a["target"] for a in _attempts(every)] == [a["target"] for a in _attempts(rarely)]


def test_policy_registry_builds_every_builtin_and_rejects_unknown() -> None:
    for name in ("sph", "random", "distance", "height"):
        policy = make_policy(name)
        assert policy.privileged and not policy.uses_image
    assert set(POLICIES) >= {"sph", "random", "distance", "vlm", "model"}
    with pytest.raises(ValueError, match="unknown policy"):
        make_policy("oracle")
    with pytest.raises(ValueError, match="checkpoint"):
        make_policy("model")


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"interval": 0}, "interval"),
        ({"episodes": -1}, "episodes"),
        ({"difficulties": ["extreme"]}, "difficulties"),
        ({"policies": []}, "policies"),
        ({"disturbance_threshold": 0.0}, "disturbance_threshold"),
    ],
)
def test_eval_config_rejects_bad_fields(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        _cfg(**kwargs)


def test_sub_configs_reject_bad_fields() -> None:
    with pytest.raises(ValueError, match="lift_fraction"):
        PickConfig(lift_fraction=1.5)
    with pytest.raises(ValueError, match="settle_max_steps"):
        SimSettings(settle_min_steps=240, settle_hold_steps=24, settle_max_steps=100)


def _suite(episodes: int, stacks: int, height: int) -> tuple[EvalConfig, BoxScenes]:
    """Stacked clutter: columns of boxes 12 cm apart, tops shifted up to 7 cm (partial
    covers, neighbours touching). Lifts and settles are shortened to save steps."""
    cfg = _cfg(
        policies=["sph", "random"],
        episodes=episodes,
        pick=PickConfig(lift_height=0.15, lift_above_pile=0.05),
        sim=SimSettings(settle_min_steps=120),
    )
    specs = [
        stacked_boxes(np.random.default_rng(s), stacks, height, offset=0.07, spacing=0.12)
        for s in range(episodes)
    ]
    return cfg, BoxScenes({"easy": specs}, cfg.scene)


def _compare(tmp_path, episodes: int, stacks: int, height: int) -> dict:
    cfg, scenes = _suite(episodes, stacks, height)
    report = run_eval(cfg, tmp_path, scenes=scenes)
    rows = {r["policy"]: r for r in json.loads((tmp_path / "results.json").read_text())}
    assert [r.policy for r in report.rows] == ["sph", "random"]
    return rows


def test_gt_sph_beats_random_on_stacked_clutter(tmp_path) -> None:
    # 4 scenes of 4 two-box columns. Measured: SR 94% (SPH) vs 71% (random), OD 0.2 vs
    # 0.5 cm. Margins: SR at least 10 points higher, OD at most 0.7 x random's.
    rows = _compare(tmp_path, episodes=4, stacks=4, height=2)
    assert rows["sph"]["sr"] >= rows["random"]["sr"] + 10.0
    assert rows["sph"]["od"] <= 0.7 * rows["random"]["od"]
    for name in ("results.md", "results.csv", "config.json"):
        assert (tmp_path / name).stat().st_size > 0
    logs = sorted((tmp_path / "episodes").rglob("*.jsonl"))
    assert len(logs) == 8
    fields = {"policy", "difficulty", "sr", "rc", "od", "succ", "fail", "ld", "fps"}
    assert set(rows["sph"]) >= fields


@pytest.mark.slow
def test_gt_sph_beats_random_on_more_stacked_clutter(tmp_path) -> None:
    # 12 scenes like the fast test's: per-episode SR spread ~15 points gives a standard
    # error of the difference of ~6 points; the 10-point margin is under half the gap
    # measured on the first 4 scenes (23 points).
    rows = _compare(tmp_path, episodes=12, stacks=4, height=2)
    assert rows["sph"]["sr"] >= rows["random"]["sr"] + 10.0
    assert rows["sph"]["od"] < rows["random"]["od"]


class BiggestVisibleFirst:
    """An image-based test policy: objects by visible pixels in the instance mask."""

    name = "pixels"
    privileged = False
    uses_image = True

    def __init__(self) -> None:
        self.seen: list = []

    def plan(self, obs, rng) -> list[int]:
        assert obs.objects is None and obs.frame is not None
        self.seen.append(obs)
        ids, counts = np.unique(obs.frame.instances, return_counts=True)
        keep = ids > 0
        return [int(i) for i in ids[keep][np.argsort(-counts[keep], kind="stable")]]


def test_image_policy_sees_the_render_and_frames_are_written(tmp_path) -> None:
    from labelkit.closed_loop.frames import FrameWriter
    from labelkit.closed_loop.observation import to_sample

    specs = [_flat(1, -0.1, 0.0), BoxSpec(2, (0.12, 0.05, 0.02), (0.06, 0.05, 0.04))]
    cfg = _cfg()
    policy = BiggestVisibleFirst()
    with BulletClient("tiny") as client:
        world = build_box_world(client, specs, cfg.scene)
        rng = np.random.default_rng(0)
        result = run_episode(world, policy, cfg, rng, {}, "easy-e0", FrameWriter(tmp_path))
        obs = policy.seen[0]
        assert obs.frame.rgb.shape == (48, 64, 3) and obs.frame.depth.dtype == np.float32
        assert {1, 2} <= set(np.unique(obs.frame.instances).tolist())
    sample = to_sample(obs, _arrays(specs), "t")
    assert [o.id for o in sample.objects] == [1, 2]
    assert all(o.visible_px > 0 and 0.0 < o.visibility <= 1.0 for o in sample.objects)
    assert [a["target"] for a in _attempts(result)] == [1, 2]  # the bigger box first
    assert sorted(p.name for p in tmp_path.glob("*.png")) == ["d000.png", "d001.png"]
    assert sample.rgb.shape == (48, 64, 3) and sample.ee_pose.shape == (7,)


def _arrays(specs: list[BoxSpec]):
    from schemas.records import ObjectArrays

    return ObjectArrays(
        ids=np.array([s.object_id for s in specs], dtype=np.int32),
        centers=np.array([s.center for s in specs]),
        quats=np.array([s.quat for s in specs]),
        extents=np.array([s.extent for s in specs]),
        categories=tuple(s.category for s in specs),
    )


@pytest.mark.slow
def test_worker_processes_give_the_same_logs(tmp_path) -> None:
    specs = [stacked_boxes(np.random.default_rng(s), 2, 2, 0.05) for s in range(2)]
    outputs = []
    for workers in (1, 2):
        cfg = _cfg(policies=["random", "distance"], episodes=2, workers=workers)
        out = tmp_path / f"w{workers}"
        run_eval(cfg, out, scenes=BoxScenes({"easy": specs}, cfg.scene))
        outputs.append({p.relative_to(out): p.read_bytes() for p in out.rglob("*.jsonl")})
    assert outputs[0] == outputs[1] and len(outputs[0]) == 4


def test_vlm_policy_with_the_offline_labeller_ranks_every_object() -> None:
    specs = [_flat(1, -0.15, 0.0), _flat(2, 0.0, 0.1), _flat(3, 0.12, -0.1)]
    cfg = _cfg(policies=["vlm"])
    policy = make_policy("vlm", cfg)
    assert policy.name == "vlm:offline" and policy.uses_image and policy.privileged
    first = _episode(specs, policy, cfg)
    plans = [r["plan"] for r in first.records if r["event"] == "plan"]
    assert sorted(plans[0]) == [1, 2, 3]
    assert first.metrics.succ == 3
    assert _episode(specs, make_policy("vlm", cfg), cfg).log_bytes() == first.log_bytes()
    with pytest.raises(ValueError, match="no such labeller"):
        make_policy("vlm:gpt-4o", cfg)
