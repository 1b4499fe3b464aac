"""Box fitting against ground truth: the realistic-sensor test set (rendered, degraded),
and single boxes rendered by the closed loop's camera (leaning, flat, merged)."""

from __future__ import annotations

import math
import warnings
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from generators.bullet import BulletClient
from generators.real.boxfit import annotate_sample, fit_boxes
from generators.real.errors import RealDataError
from generators.real.frames import RealConfig, initial_objects
from generators.real.masks import InstanceMasks
from generators.real.metrics import UprightBox, box_errors, iou_upright
from generators.sim.config import SimConfig
from labelkit.closed_loop.observation import observe, to_sample
from labelkit.closed_loop.perception_config import SimFitConfig
from labelkit.picking.world import BoxSpec, build_box_world
from priors.workspace import ee_start_pose
from schemas.records import ObjectRecord
from tests.fixtures.sensor_scenes import (
    MaskModel,
    SensorModel,
    degrade,
    realistic_scenes,
    render_box_scene,
    upright_truth,
)

WIDTH, HEIGHT = 704, 512
MIN_VISIBILITY = 0.8
TARGETS = {"center_m": 0.005, "yaw_deg": 3.0, "extent_m": 0.005}
MIN_IOU = 0.7


@pytest.fixture(scope="module")
def scenes():
    return realistic_scenes(2, 14, WIDTH, HEIGHT, np.random.default_rng(7))


def _errors(objects: list[ObjectRecord], truth: list[ObjectRecord]) -> np.ndarray:
    """(M, 4): centre m, yaw deg, extent m, IoU for the visible ground-truth boxes."""
    rows = []
    for fit, gt in zip(objects, truth, strict=True):
        assert fit.id == gt.id
        if gt.visibility < MIN_VISIBILITY:
            continue
        assert fit.fit_quality is not None and fit.fit_quality.reason == ""
        e = box_errors(upright_truth(fit), upright_truth(gt))
        rows.append([e.center_m, e.yaw_deg, e.extent_m, e.iou])
    return np.array(rows)


def test_realistic_sensor_accuracy_meets_the_targets(scenes):
    cfg = RealConfig()
    errors = np.vstack([_errors(fit_boxes(s.sample, cfg)[0], s.truth) for s in scenes])
    assert len(errors) >= 20
    median = np.median(errors, axis=0)
    assert median[0] <= TARGETS["center_m"]
    assert median[1] <= TARGETS["yaw_deg"]
    assert median[2] <= TARGETS["extent_m"]
    assert median[3] >= MIN_IOU


def test_degradation_really_degrades(scenes):
    s = scenes[0].sample
    clean = render_box_scene(14, WIDTH, HEIGHT, np.random.default_rng(7), 0).sample
    assert 0.02 < 1 - (s.depth > 0).mean() < 0.4  # holes were punched
    assert (s.instances != clean.instances).any()  # masks moved
    both = (s.depth > 0) & (clean.depth > 0)
    assert 0 < np.abs(s.depth - clean.depth)[both].mean() < 0.005


def test_without_a_pose_boxes_come_out_in_the_table_frame(scenes):
    scene = scenes[0]
    sample = replace(scene.sample, cam_to_world=np.full((4, 4), np.nan))
    annotated, info = annotate_sample(sample, RealConfig())
    assert info.world_frame == "table" and math.isnan(info.up_angle_deg)
    # the workspace camera looks straight down at the world origin with x along world x,
    # so the table frame it builds is the world frame
    np.testing.assert_allclose(info.cam_to_world, scene.sample.cam_to_world, atol=0.01)
    np.testing.assert_allclose(annotated.cam_to_world, info.cam_to_world)
    assert np.isfinite(annotated.ee_pose).all()
    errors = _errors(annotated.objects, scene.truth)
    assert np.median(errors[:, 0]) <= TARGETS["center_m"]


def test_fit_is_reproducible_and_reports_quality(scenes):
    sample = scenes[1].sample
    cfg = RealConfig(inpaint_method="nearest")
    first, info = fit_boxes(sample, cfg)
    second, _ = fit_boxes(sample, cfg)
    assert [o.to_dict() for o in first] == [o.to_dict() for o in second]
    assert info.up_angle_deg < 1.0 and info.filled_fraction > 0 and info.num_failed == 0
    for obj in first:
        q = obj.fit_quality
        assert 0 < q.inlier_ratio <= 1 and 0 <= q.residual < 0.004 and 0 < q.visible_fraction <= 1
        assert q.num_points > 0 and abs(obj.euler_world[0]) < 0.05


def test_unfittable_objects_are_kept_with_a_reason(scenes):
    sample = scenes[0].sample
    target = sample.objects[0]
    depth = sample.depth.copy()
    depth[sample.instances == target.id] = 0.0
    empty = replace(target, id=999, visible_px=0)
    broken = replace(sample, depth=depth, objects=[*sample.objects, empty])
    objects, info = fit_boxes(broken, RealConfig(inpaint_method="none"))
    by_id = {o.id: o for o in objects}
    assert len(objects) == len(broken.objects)
    assert by_id[target.id].fit_quality.reason == "no valid depth in mask"
    assert by_id[999].fit_quality.reason == "empty mask"
    assert all(math.isnan(x) for x in by_id[target.id].center_world)
    assert info.num_failed == 2


def test_frame_level_problems_raise(scenes):
    sample = scenes[0].sample
    with pytest.raises(RealDataError, match="differ in size"):
        fit_boxes(replace(sample, instances=sample.instances[:-1]), RealConfig())
    bad = sample.depth.copy()
    bad[0, 0] = np.nan
    with pytest.raises(RealDataError, match="NaN"):
        fit_boxes(replace(sample, depth=bad), RealConfig())
    with pytest.raises(RealDataError, match="intrinsics"):
        fit_boxes(replace(sample, intrinsics=np.zeros((3, 3))), RealConfig())


def test_no_table_plane_keeps_every_object():
    scene = render_box_scene(3, 160, 120, np.random.default_rng(3), 0)
    sample = scene.sample
    everything = np.where(sample.depth > 0, sample.instances, 0)
    everything[everything == 0] = sample.objects[0].id  # no pixel left for the table
    objects, info = fit_boxes(replace(sample, instances=everything), RealConfig())
    assert info.reason.startswith("no table plane")
    assert len(objects) == 3 and all(o.fit_quality.reason == info.reason for o in objects)


def test_iou_of_known_boxes():
    a = UprightBox(np.array([0.0, 0.0, 0.5]), 0.0, np.array([2.0, 1.0, 1.0]))
    assert iou_upright(a, a) == pytest.approx(1.0)
    shifted = UprightBox(np.array([1.0, 0.0, 0.5]), 0.0, np.array([2.0, 1.0, 1.0]))
    assert iou_upright(a, shifted) == pytest.approx(1 / 3)
    turned = UprightBox(np.array([0.0, 0.0, 0.5]), math.pi / 2, np.array([1.0, 1.0, 1.0]))
    square = UprightBox(np.array([0.0, 0.0, 0.5]), 0.0, np.array([1.0, 1.0, 1.0]))
    assert iou_upright(turned, square) == pytest.approx(1.0)
    diamond = UprightBox(np.array([0.0, 0.0, 0.5]), math.pi / 4, np.array([1.0, 1.0, 1.0]))
    assert iou_upright(diamond, square) == pytest.approx(
        (2 * math.sqrt(2) - 2) / (4 - 2 * math.sqrt(2))
    )
    lifted = UprightBox(np.array([0.0, 0.0, 1.0]), 0.0, np.array([1.0, 1.0, 1.0]))
    assert iou_upright(lifted, square) == pytest.approx(1 / 3)


def test_degrade_is_a_pure_function_of_the_generator():
    scene = render_box_scene(4, 160, 120, np.random.default_rng(5), 0)
    a = degrade(scene, np.random.default_rng(9), SensorModel(), MaskModel())
    b = degrade(scene, np.random.default_rng(9), SensorModel(), MaskModel())
    np.testing.assert_array_equal(a.sample.depth, b.sample.depth)
    np.testing.assert_array_equal(a.sample.instances, b.sample.instances)


# --- leaning boxes, rendered by the closed loop's camera (352 x 256, TinyRenderer) ---

LEAN_SCENE = SimConfig(width=352, height=256, renderer="tiny")
GELATIN = (0.089, 0.073, 0.030)


def _leaning(extent, lean_deg: float, yaw_deg: float = 20.0, xy=(0.0, 0.0)) -> BoxSpec:
    """A box turned ``lean_deg`` about its x axis, its lowest edge on the table (z = 0)."""
    rot = Rotation.from_euler("zx", [yaw_deg, lean_deg], degrees=True)
    half = 0.5 * np.asarray(extent)
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    lowest = float(((signs * half) @ rot.as_matrix().T)[:, 2].min())
    return BoxSpec(1, (xy[0], xy[1], -lowest), tuple(extent), tuple(rot.as_quat()))


def _render_boxes(specs: list[BoxSpec]):
    """(sample with the rendered depth / masks and boxfit's input records, truth by id)."""
    with BulletClient("tiny") as client:
        world = build_box_world(client, specs, LEAN_SCENE)
        ee = ee_start_pose(LEAN_SCENE.width, LEAN_SCENE.height, LEAN_SCENE.fov_y_deg)
        obs = observe(world, "easy-e0", 0, ee, (LEAN_SCENE.width, LEAN_SCENE.height),
                      LEAN_SCENE.fov_y_deg, with_image=True, privileged=True)  # fmt: skip
    truth = to_sample(obs, obs.objects, "truth")
    ids = tuple(int(i) for i in np.unique(truth.instances) if i)
    objects = initial_objects(InstanceMasks(truth.instances, ids), truth.depth, {})
    return replace(truth, objects=objects), {o.id: o for o in truth.objects}


def _up_axis(quat) -> np.ndarray:
    """The box's most upward axis, world frame, pointing up."""
    rot = Rotation.from_quat(quat).as_matrix()
    i = int(np.argmax(np.abs(rot[2])))
    return rot[:, i] * np.sign(rot[2, i])


def _up_error_deg(fit: ObjectRecord, truth: ObjectRecord) -> float:
    cos = float(np.clip(_up_axis(fit.quat_world) @ _up_axis(truth.quat_world), -1.0, 1.0))
    return math.degrees(math.acos(cos))


@pytest.mark.parametrize("lean", [30.0, 50.0])
def test_a_leaning_box_is_fitted_leaning(lean):
    sample, truth = _render_boxes([_leaning((0.12, 0.09, 0.06), lean)])
    (fit,), _ = fit_boxes(sample, SimFitConfig())
    assert fit.fit_quality.reason == ""
    assert _up_error_deg(fit, truth[1]) < 3.0  # the 20-degree gate fitted it level: 30 / 40 off
    assert np.linalg.norm(np.subtract(fit.center_world, truth[1].center_world)) < 0.01
    assert fit.fit_quality.confidence >= SimFitConfig().confidence_floor
    assert "low_confidence" not in fit.fit_flags


def test_a_flat_gelatin_box_is_not_fitted_on_its_side():
    sample, truth = _render_boxes([_leaning(GELATIN, 0.0, yaw_deg=35.0, xy=(0.1, 0.05))])
    (fit,), _ = fit_boxes(sample, SimFitConfig())
    assert _up_error_deg(fit, truth[1]) < 3.0
    assert fit.extent[2] == pytest.approx(GELATIN[2], abs=0.004)
    assert sorted(fit.extent[:2]) == pytest.approx(sorted(GELATIN[:2]), abs=0.008)


def test_a_fit_below_the_confidence_floor_is_flagged():
    # Two touching boxes of different heights under one mask (a merged detection): one
    # box cannot show the camera both tops, so it explains too few of the points.
    tall = BoxSpec(1, (0.0, 0.0, 0.06), (0.08, 0.08, 0.12))
    flat = BoxSpec(2, (0.09, 0.0, 0.015), (0.10, 0.10, 0.03))
    sample, _ = _render_boxes([tall, flat])
    merged = np.where(sample.instances > 0, 1, 0).astype(np.uint16)
    objects = initial_objects(InstanceMasks(merged, (1,)), sample.depth, {})
    (fit,), _ = fit_boxes(replace(sample, instances=merged, objects=objects), SimFitConfig())
    assert fit.fit_quality.reason == ""
    assert fit.fit_quality.confidence < SimFitConfig().confidence_floor
    assert "low_confidence" in fit.fit_flags
    # each box alone is explained
    separate, _ = fit_boxes(sample, SimFitConfig())
    assert all(o.fit_quality.confidence >= 0.9 for o in separate)
    assert not any("low_confidence" in o.fit_flags for o in separate)


def test_a_selection_without_points_gates_to_nothing_without_a_warning():
    # a footprint whose pixels all straddle depth edges selects nothing: no median is taken
    from generators.real.fitframe import FitFrame, gated_points

    depth = np.ones((8, 8), np.float32)
    k = np.array([[100.0, 0, 4], [0, 100.0, 4], [0, 0, 1]])
    frame = FitFrame(depth, depth > 0, np.zeros((8, 8), np.uint16), k, None, np.eye(4),
                     np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), None)  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        points = gated_points(np.zeros((4, 4), bool), 2, 2, frame, RealConfig())
    assert points.shape == (0, 3)
