"""The real sample frames in ../shared/assets/real: import, inpainting, table planes, boxes."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from generators.real.boxfit import fit_boxes
from generators.real.frames import ImportStats, RealConfig, import_frames, write_categories
from generators.real.inpaint import inpaint_depth

ASSETS = Path(__file__).resolve().parents[1].parent / "shared" / "assets" / "real"
pytestmark = pytest.mark.skipif(not ASSETS.is_dir(), reason="shared real assets not present")

MAX_UP_ANGLE_DEG = 3.0
"""Table normal vs the recorded pose's world up."""
BOX_EXTENT_RANGE_M = (0.02, 0.32)
"""The box-shaped objects of the M2T2 frames are 3 - 30 cm on every side."""
# Box-shaped objects of the M2T2 frames (seen in rgb.png): the Cheez-It and granola boxes.
# In frame 01 the granola box (109) hangs in the gripper, not on the table.
M2T2_BOXES = {"00": {101: "box", 102: "box"}, "01": {101: "box", 109: "box"}}
M2T2_ON_TABLE = {"00": (101, 102), "01": (101,)}


@pytest.fixture(scope="module")
def m2t2(tmp_path_factory):
    root = ASSETS / "m2t2"
    categories = tmp_path_factory.mktemp("m2t2") / "categories.json"
    write_categories(categories, M2T2_BOXES)
    cfg = RealConfig(layout="m2t2", categories_path=str(categories), inpaint_method="opencv")
    return [(s, *fit_boxes(s, cfg)) for s in import_frames(root, cfg)]


def test_m2t2_frames_import_with_pose_masks_and_categories(m2t2):
    assert len(m2t2) == 2
    for sample, _, _ in m2t2:
        assert sample.depth.shape == (720, 1280) and sample.rgb.shape == (720, 1280, 3)
        assert np.isfinite(sample.cam_to_world).all() and np.isfinite(sample.ee_pose).all()
        ids = sorted(o.id for o in sample.objects)
        assert ids == list(range(101, 113))  # all 12 masks, table / robot / ground excluded
        assert sum(o.category == "box" for o in sample.objects) == 2


def test_m2t2_table_plane_agrees_with_the_recorded_pose(m2t2):
    for _, objects, info in m2t2:
        assert info.reason == "" and info.world_frame == "recorded"
        assert info.up_angle_deg <= MAX_UP_ANGLE_DEG
        assert info.table_inlier_ratio > 0.3
        assert len(objects) == 12  # every mask accounted for, fitted or with a reason
        assert all(o.fit_quality is not None for o in objects)


def test_m2t2_boxes_are_plausible(m2t2):
    lo, hi = BOX_EXTENT_RANGE_M
    for (sample, objects, info), frame in zip(m2t2, ("00", "01"), strict=True):
        by_id = {o.id: o for o in objects}
        table_z = _table_height_world(info)
        for obj_id in M2T2_ON_TABLE[frame]:
            obj = by_id[obj_id]
            assert obj.fit_quality.reason == "", obj.fit_quality.reason
            assert all(lo <= e <= hi for e in obj.extent), obj.extent
            # resting on the table: the box's bottom is at the table's height in world
            bottom = obj.center_world[2] - obj.extent[2] / 2
            assert bottom == pytest.approx(table_z, abs=0.01)
        assert sample.objects[0].visible_px > 0


def _table_height_world(info) -> float:
    n = np.array(info.table_normal_cam)
    point_cam = -info.table_offset_m * n
    return float((info.cam_to_world[:3, :3] @ point_cam + info.cam_to_world[:3, 3])[2])


def test_m2t2_published_folders_read_like_the_converted_ones():
    """depth.npy (metres) + meta_data.pkl as NVlabs publishes them == depth.png (mm) + meta.json."""
    cfg = RealConfig(layout="m2t2")
    stats = ImportStats()
    published = list(import_frames(ASSETS / "m2t2-published", cfg, stats))
    converted = list(import_frames(ASSETS / "m2t2", cfg))
    assert stats.frames == 2 and stats.skipped == [] and stats.ids_out_of_range == 0
    assert [s.sample_id for s in published] == [
        "real-easy-s0000000-t00-00",
        "real-easy-s0000001-t00-01",
    ]
    for pub, conv in zip(published, converted, strict=True):
        assert pub.sample_id == conv.sample_id and pub.difficulty == "easy"  # 12 objects
        np.testing.assert_allclose(pub.intrinsics, conv.intrinsics, atol=1e-3)
        np.testing.assert_allclose(pub.cam_to_world, conv.cam_to_world, atol=1e-4)
        np.testing.assert_allclose(pub.ee_pose, conv.ee_pose, atol=1e-4)
        assert np.abs(pub.depth - conv.depth).max() <= 0.0005 + 1e-6  # mm rounding
        assert [o.id for o in pub.objects] == [o.id for o in conv.objects]
        np.testing.assert_array_equal(pub.instances, conv.instances)


@pytest.mark.parametrize("method", ["nearest", "colorization"])
def test_phoxi_bins_inpaint_and_give_a_level_bin_floor(method):
    cfg = RealConfig(layout="gqcnn_phoxi", inpaint_method=method)
    samples = list(import_frames(ASSETS / "gqcnn_phoxi", cfg))
    assert len(samples) == 3
    sample = samples[0]
    assert sample.rgb.shape == (386, 516, 3)  # 1032 x 772 colour resized to the depth
    holes = sample.depth == 0
    filled = inpaint_depth(sample.depth, sample.rgb, method)
    assert filled.filled_fraction == pytest.approx(holes.mean())
    assert (filled.depth > 0).all()
    assert 0.4 < float(np.median(filled.depth[holes])) < 1.4
    _, info = fit_boxes(sample, RealConfig(layout="gqcnn_phoxi", inpaint_method="none"))
    assert info.up_angle_deg <= MAX_UP_ANGLE_DEG


def test_uoc_tabletop_without_pose_builds_a_table_frame():
    cfg = RealConfig(layout="uoc", inpaint_method="colorization", min_objects=0)
    samples = list(import_frames(ASSETS / "uoc_demo", cfg))
    assert len(samples) == 3 and all(s.objects == [] for s in samples)
    sample = samples[0]
    assert np.isnan(sample.cam_to_world).all()
    objects, info = fit_boxes(sample, cfg)
    assert objects == [] and info.world_frame == "table" and info.reason == ""
    assert 0 < info.filled_fraction < 0.3
    t_wc = info.cam_to_world
    np.testing.assert_allclose(t_wc[:3, :3].T @ t_wc[:3, :3], np.eye(3), atol=1e-9)
    # the camera looks down at the table from above: it is above z = 0, looking down
    assert t_wc[2, 3] > 0.2 and t_wc[2, 2] < -0.5
    assert info.table_residual_m < 0.005 and not math.isnan(info.table_offset_m)


# --- the fit check on the frames as NVlabs publishes them -------------------------------

PUBLISHED = ASSETS / "m2t2-published"
HELD_ID = {"01": 109}
"""M2T2 names the object in the gripper in meta_data.pkl (object_label 'obj_9')."""


@pytest.fixture(scope="module")
def graded():
    from generators.real.boxfit import annotate_sample
    from generators.real.fitcheck import check_fit

    cfg = RealConfig(layout="m2t2")
    out = []
    for sample in import_frames(PUBLISHED, cfg):
        fitted, info = annotate_sample(sample, cfg)
        checks = {
            o.id: check_fit(
                sample, o, info.table_normal_cam, info.table_offset_m, info.cam_to_world
            )
            for o in fitted.objects
        }
        out.append((sample.sample_id.rsplit("-", 1)[-1], fitted, checks))
    return out


def test_m2t2_fits_pass_the_point_check(graded):
    grades = [c.grade for _, _, checks in graded for c in checks.values()]
    assert len(grades) == 24
    assert grades.count("good") >= 20
    for _, fitted, checks in graded:  # every fit that is not good says why
        for obj in fitted.objects:
            if checks[obj.id].grade != "good":
                assert {"points_above_box", "mostly_inpainted"} & set(obj.fit_flags), obj.id


def test_m2t2_held_object_is_marked_and_not_in_the_order(graded):
    from labelkit.stages.annotate import annotate_objects, scene_sph_order
    from priors import PriorsConfig

    for frame, fitted, _ in graded:
        held = [o.id for o in fitted.objects if "held" in o.fit_flags]
        assert held == ([HELD_ID[frame]] if frame in HELD_ID else [])
        objects = annotate_objects(fitted.objects, np.asarray(fitted.ee_pose), PriorsConfig())
        order = scene_sph_order(objects, np.asarray(fitted.ee_pose), PriorsConfig())
        assert sorted(order) == sorted(o.id for o in fitted.objects if o.id not in held)
    frame01 = {o.id: o for o in graded[1][1].objects}
    assert frame01[109].extent[2] < 0.12  # hangs 23 cm up: not a 0.31 m box down to the table


@pytest.mark.slow
def test_m2t2_fits_do_not_depend_on_the_ransac_seed():
    from generators.real.fitcheck import box_corners

    corners: dict[tuple[str, int], list[np.ndarray]] = {}
    for seed in range(10):
        cfg = RealConfig(layout="m2t2", seed=seed)
        for sample in import_frames(PUBLISHED, cfg):
            for o in fit_boxes(sample, cfg)[0]:
                corners.setdefault((sample.sample_id, o.id), []).append(
                    np.sort(box_corners(o), axis=0)
                )
    for key, stack in corners.items():
        arr = np.stack(stack)  # (10, 8, 3) sorted corner coordinates
        assert float(np.max(arr.max(axis=0) - arr.min(axis=0))) <= 0.005, key
