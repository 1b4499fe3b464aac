"""``fit:ORDER``: degraded masks -> boxfit's oriented boxes -> an order, without ground truth.

The accuracy test renders one small generated scene (6 objects, TinyRenderer, 352 x 256:
at 176 x 128 a pixel is 8 mm on the table, too coarse for a 1 cm test); the degradation
tests run on hand-drawn label maps.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from generators.bullet import BulletClient
from generators.sim.config import SimConfig
from labelkit.closed_loop.config import EvalConfig
from labelkit.closed_loop.observation import observe, to_sample
from labelkit.closed_loop.perception import (
    FitPolicy,
    degrade_masks,
    detect,
    perception_rng,
    relabel,
    touching_pairs,
)
from labelkit.closed_loop.perception_config import PerceptionConfig, SimFitConfig
from labelkit.closed_loop.policies import make_policy
from labelkit.closed_loop.scenes import GeneratedScenes
from labelkit.config import load_config, to_dict
from labelkit.picking.targets import pose_error
from labelkit.picking.world import BoxSpec, build_box_world
from priors.workspace import ee_start_pose

SCENE = SimConfig(width=352, height=256, renderer="tiny", difficulty_objects={"easy": 6})


@pytest.fixture(scope="module")
def scene_obs():
    """(the observation without ground truth, the ground truth as sample records)."""
    with BulletClient("tiny") as client:
        world = GeneratedScenes(SCENE, 900_000, fill_rounds=12).build(client, "easy", 0)
        ee = ee_start_pose(SCENE.width, SCENE.height, SCENE.fov_y_deg)
        obs = observe(world, "easy-e0", 0, ee, (SCENE.width, SCENE.height), SCENE.fov_y_deg,
                      with_image=True, privileged=True)  # fmt: skip
    truth = {o.id: o for o in to_sample(obs, obs.objects, "truth").objects}
    return dataclasses.replace(obs, objects=None), truth


def _cfg(**perception) -> EvalConfig:
    return EvalConfig(scene=SCENE, perception=PerceptionConfig(**perception), progress=False)


def _true_id(obs, instances: np.ndarray, det: int) -> int:
    """The simulator id under detection ``det`` (test-side only; undegraded masks)."""
    (true,) = np.unique(obs.frame.instances[instances == det])
    return int(true)


def test_fit_sph_boxes_match_the_truth_for_well_visible_objects(scene_obs) -> None:
    obs, truth = scene_obs
    policy = make_policy("fit:sph", _cfg())
    plan = policy.plan(obs, np.random.default_rng(0))
    found = policy.last
    assert plan and all(t.object_id is None for t in plan)
    assert [t.label for t in plan] == [f"det{i}" for i in _order_ids(plan)]
    assert sorted(_order_ids(plan)) == sorted(int(i) for i in found.boxes.ids)
    # The boxes are in the simulator's world: the fitted table is z = 0, normal +z.
    info = found.info
    assert info.world_frame == "recorded"
    rot, t = info.cam_to_world[:3, :3], info.cam_to_world[:3, 3]
    normal_world = rot @ np.asarray(info.table_normal_cam)
    point_cam = -info.table_offset_m * np.asarray(info.table_normal_cam)  # on the plane
    assert abs(abs(normal_world[2]) - 1.0) < 1e-3
    assert abs((rot @ point_cam + t)[2]) < 2e-3
    # Well visible: at least 80 % of the silhouette seen and not cut by the image border.
    checked = 0
    for k, det in enumerate(found.boxes.ids):
        g = truth[_true_id(obs, found.instances, int(det))]
        if g.visibility < 0.8 or g.truncated:
            continue
        cm, deg = pose_error(found.boxes.centers[k], found.boxes.quats[k],
                             np.array(g.center_world), np.array(g.quat_world))  # fmt: skip
        assert cm <= 1.0 and deg <= 5.0, (g.id, cm, deg)
        checked += 1
    assert checked >= 3, f"only {checked} well-visible objects of {len(truth)}"


def _order_ids(plan) -> list[int]:
    return [int(t.label.removeprefix("det")) for t in plan]


def test_no_simulator_id_reaches_the_detections(scene_obs) -> None:
    obs, _ = scene_obs
    found = detect(obs, PerceptionConfig())
    k = int(found.instances.max())
    assert set(np.unique(found.instances)) == set(range(k + 1))
    assert set(found.boxes.ids.tolist()) | set(found.failed) == set(range(1, k + 1))
    # Relabelling depends on the image only: raster order of each mask's first pixel.
    labels = np.zeros((4, 6), np.uint16)
    labels[0, 4], labels[1, 1], labels[3, 0] = 12, 7, 3
    out = relabel(labels)
    assert (out[0, 4], out[1, 1], out[3, 0]) == (1, 2, 3)
    assert out.sum() == 6


def _blocks() -> np.ndarray:
    """Masks 1 and 2 touch (side by side), 3 touches 2 diagonally, 4 stands apart."""
    labels = np.zeros((40, 60), np.uint16)
    labels[5:15, 5:15] = 1
    labels[5:15, 15:25] = 2
    labels[15:20, 25:30] = 3
    labels[28:38, 40:55] = 4
    return labels


def _areas(labels: np.ndarray) -> dict[int, int]:
    ids, counts = np.unique(labels[labels > 0], return_counts=True)
    return dict(zip(ids.tolist(), counts.tolist(), strict=True))


def test_touching_pairs_include_diagonal_neighbours_only_when_adjacent() -> None:
    assert touching_pairs(_blocks()) == [(1, 2), (2, 3)]


def test_grow_and_erode_change_mask_areas_in_the_right_direction() -> None:
    labels, rng = _blocks(), np.random.default_rng(0)
    before = _areas(labels)
    grown = degrade_masks(labels, PerceptionConfig(grow_px=2), rng)
    eroded = degrade_masks(labels, PerceptionConfig(grow_px=-1), rng)
    assert all(_areas(grown)[i] > before[i] for i in before)
    assert np.array_equal(grown[labels > 0], labels[labels > 0])  # grows into background only
    assert all(_areas(eroded)[i] < before[i] for i in before)
    assert set(_areas(degrade_masks(labels, PerceptionConfig(grow_px=-3), rng))) == {1, 2, 4}


def test_drop_and_merge_with_certainty() -> None:
    labels, rng = _blocks(), np.random.default_rng(0)
    assert not degrade_masks(labels, PerceptionConfig(drop_p=1.0), rng).any()
    merged = degrade_masks(labels, PerceptionConfig(merge_q=1.0), rng)
    assert _areas(merged) == {1: 225, 4: 150}  # 1-2-3 chain into one mask, 4 apart
    assert np.array_equal(degrade_masks(labels, PerceptionConfig(), rng), labels)


def test_degradation_is_seeded_by_seed_scene_and_decision() -> None:
    labels = _blocks()
    cfg = PerceptionConfig(drop_p=0.5, merge_q=0.5, grow_px=1, seed=3)

    def masks(scene: str, decision: int, c: PerceptionConfig = cfg) -> np.ndarray:
        return degrade_masks(labels, c, perception_rng(c, scene, decision))

    assert np.array_equal(masks("hard-e1", 4), masks("hard-e1", 4))
    variants = {masks(s, d).tobytes() for s in ("hard-e1", "hard-e2") for d in range(6)}
    assert len(variants) > 1


def test_dropping_every_mask_gives_an_empty_plan(scene_obs) -> None:
    obs, _ = scene_obs
    policy = make_policy("fit:distance", _cfg(drop_p=1.0))
    assert policy.plan(obs, np.random.default_rng(0)) == []
    assert len(policy.last.boxes.ids) == 0


def test_registry_builds_fit_policies_and_refuses_bad_orders(scene_obs) -> None:
    vlm = make_policy("fit:vlm", _cfg())  # the offline labeller, on the detections' ids
    plan = vlm.plan(scene_obs[0], np.random.default_rng(0))
    assert sorted(_order_ids(plan)) == sorted(int(i) for i in vlm.last.boxes.ids)
    policy = make_policy("fit:sph", _cfg())
    assert isinstance(policy, FitPolicy) and policy.name == "fit:sph"
    assert policy.privileged is False and policy.uses_image is True
    assert make_policy("fit:random", _cfg()).name == "fit:random"
    with pytest.raises(ValueError, match="needs an order"):
        make_policy("fit", _cfg())
    with pytest.raises(ValueError, match="unknown order"):
        make_policy("fit:nope", _cfg())


def test_perception_table_loads_validates_and_round_trips() -> None:
    data = {"perception": {"grow_px": -2, "drop_p": 0.1, "fit": {"erosion_px": 1}}}
    cfg = load_config(EvalConfig, data)
    fit = cfg.perception.fit
    assert isinstance(fit, SimFitConfig) and fit.erosion_px == 1
    assert fit.inpaint_method == "none"  # the simulator's defaults under the override
    assert load_config(EvalConfig, to_dict(cfg)) == cfg
    for bad, field in (({"drop_p": 1.5}, "drop_p"), ({"merge_q": -0.1}, "merge_q"),
                       ({"grow_px": 1.5}, "grow_px"), ({"seed": -1}, "seed")):  # fmt: skip
        with pytest.raises(ValueError, match=field):
            PerceptionConfig(**bad)
    with pytest.raises(ValueError, match="voxel_m"):
        PerceptionConfig(fit={"voxel_m": 0.0})


def test_a_low_confidence_fit_is_not_aimed_at() -> None:
    # A tall and a flat box touching, merged into one detection (merge_q = 1): one box
    # cannot explain both tops, so the fit is flagged and left out of the plan.
    specs = [BoxSpec(1, (0.0, 0.0, 0.06), (0.08, 0.08, 0.12)),
             BoxSpec(2, (0.09, 0.0, 0.015), (0.10, 0.10, 0.03))]  # fmt: skip
    with BulletClient("tiny") as client:
        world = build_box_world(client, specs, SCENE)
        ee = ee_start_pose(SCENE.width, SCENE.height, SCENE.fov_y_deg)
        obs = observe(world, "easy-e0", 0, ee, (SCENE.width, SCENE.height), SCENE.fov_y_deg,
                      with_image=True, privileged=False)  # fmt: skip
    merged = detect(obs, PerceptionConfig(merge_q=1.0))
    assert len(merged.boxes.ids) == 0
    assert list(merged.failed.values())[0].startswith("low_confidence")
    separate = detect(obs, PerceptionConfig())
    assert len(separate.boxes.ids) == 2 and not separate.failed
