"""Importing real frames: layouts, file formats, resizing, categories and bad input."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from generators.real.errors import RealDataError
from generators.real.frames import (
    ImportStats,
    RealConfig,
    discover_frames,
    import_frames,
    import_shard,
    list_frames,
    write_categories,
)
from generators.real.readers import read_intrinsics, read_pose

W, H = 32, 24
K = np.array([[40.0, 0.0, 15.5], [0.0, 40.0, 11.5], [0.0, 0.0, 1.0]])


def _write_frame(root, name, *, rgb_scale=1, depth_fmt="png", masks="label", labels=None):
    """A tiny generic-layout frame: a 0.8 m plane with one 'object' patch."""
    folder = root / name
    folder.mkdir(parents=True)
    rng = np.random.default_rng(len(name))
    rgb = rng.integers(0, 255, (H * rgb_scale, W * rgb_scale, 3), dtype=np.uint8)
    cv2.imwrite(str(folder / "rgb.png"), rgb)
    depth = np.full((H, W), 0.8, np.float32)
    depth[8:14, 10:20] = 0.75
    if depth_fmt == "png":
        cv2.imwrite(str(folder / "depth.png"), np.round(depth / 1e-3).astype(np.uint16))
    else:
        np.save(folder / "depth.npy", depth)
    if labels is None:
        labels = np.zeros((H, W), np.uint16)
        labels[8:14, 10:20] = 3
    if masks == "label":
        cv2.imwrite(str(folder / "masks.png"), labels)
    return folder


def _intrinsics(root, **extra):
    data = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], **extra}
    (root / "intrinsics.json").write_text(json.dumps(data))


def test_generic_layout_imports_frames_in_natural_order(tmp_path):
    _intrinsics(tmp_path)
    for name in ("frame10", "frame2"):
        _write_frame(tmp_path, name)
    samples = list(import_frames(tmp_path, RealConfig()))
    assert [s.sample_id for s in samples] == [
        "real-easy-s0000000-t00-frame2",
        "real-easy-s0000001-t00-frame10",
    ]
    assert [f.name for f in discover_frames(tmp_path, RealConfig())] == ["frame2", "frame10"]
    s = samples[0]
    assert s.source == "real" and s.rgb.shape == (H, W, 3) and s.depth.dtype == np.float32
    assert s.depth[10, 12] == pytest.approx(0.75)
    np.testing.assert_allclose(s.intrinsics, K)
    assert np.isnan(s.cam_to_world).all() and np.isnan(s.ee_pose).all()  # no pose recorded
    (obj,) = s.objects
    assert obj.id == 3 and obj.category == "unknown" and obj.visible_px == 60
    assert obj.bbox_2d == (10.0, 8.0, 20.0, 14.0) and obj.visibility == 1.0
    assert all(math.isnan(x) for x in obj.extent) and obj.fit_quality is None


def test_rgb_at_twice_the_depth_resolution_is_resized_and_k_scaled(tmp_path):
    _write_frame(tmp_path, "a", rgb_scale=2, depth_fmt="npy")
    # intrinsics calibrated for the 2x image: K must be scaled down to the depth image
    big = {"K": [[80.0, 0, 31.5], [0, 80.0, 23.5], [0, 0, 1]], "width": 2 * W, "height": 2 * H}
    (tmp_path / "intrinsics.json").write_text(json.dumps(big))
    (s,) = import_frames(tmp_path, RealConfig())
    assert s.rgb.shape == (H, W, 3)
    np.testing.assert_allclose(s.intrinsics, K)


def test_masks_at_rgb_resolution_are_resized_to_the_depth(tmp_path):
    labels = np.zeros((2 * H, 2 * W), np.uint16)
    labels[16:28, 20:40] = 5
    _write_frame(tmp_path, "a", rgb_scale=2, labels=labels)
    _intrinsics(tmp_path)
    (s,) = import_frames(tmp_path, RealConfig())
    assert s.instances.shape == (H, W) and (s.instances == 5).sum() == 60


def test_categories_file_per_frame_and_shared(tmp_path):
    _intrinsics(tmp_path)
    labels = np.zeros((H, W), np.uint16)
    labels[2:6, 2:6] = 1
    labels[10:14, 10:14] = 2
    _write_frame(tmp_path, "a", labels=labels)
    _write_frame(tmp_path, "b", labels=labels)
    write_categories(tmp_path / "categories.json", {"*": {1: "box"}, "b": {2: "bag"}})
    a, b = import_frames(tmp_path, RealConfig())
    assert [o.category for o in a.objects] == ["box", "unknown"]
    assert [o.category for o in b.objects] == ["box", "bag"]
    write_categories(tmp_path / "categories.json", {"*": {1: "cracker_box"}})
    with pytest.raises(RealDataError, match="cracker_box"):
        list(import_frames(tmp_path, RealConfig()))


def test_intrinsics_formats(tmp_path):
    phoxi = {
        "_cy": 191.75,
        "_cx": 255.5,
        "_fy": 552.5,
        "_height": 386,
        "_fx": 552.5,
        "_width": 516,
        "_K": 0,
    }
    (tmp_path / "p.intr").write_text(json.dumps(phoxi))
    intr = read_intrinsics(tmp_path / "p.intr", "f")
    assert intr.size == (516, 386) and intr.k[0, 2] == 255.5 and intr.k[1, 1] == 552.5
    (tmp_path / "c.yaml").write_text("image_width: 64\nimage_height: 48\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
                                      "  data: [50, 0, 32, 0, 51, 24, 0, 0, 1]\n")  # fmt: skip
    ros = read_intrinsics(tmp_path / "c.yaml", "f")
    assert ros.size == (64, 48) and ros.k[1, 1] == 51
    (tmp_path / "u.json").write_text(
        json.dumps({"fx": 612.9, "fy": 613.1, "x_offset": 322.5, "y_offset": 248.1})
    )
    assert read_intrinsics(tmp_path / "u.json", "f").k[1, 2] == 248.1
    (tmp_path / "bad.json").write_text(json.dumps({"focal": 3}))
    with pytest.raises(RealDataError, match="'f'.*fx, fy, cx, cy"):
        read_intrinsics(tmp_path / "bad.json", "f")


def test_tf_pose_and_its_inverse(tmp_path):
    rot = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    rows = "\n".join(" ".join(str(v) for v in r) for r in rot)
    (tmp_path / "c.tf").write_text(f"phoxi\nworld\n0.1 0.2 0.9\n{rows}\n")
    pose = read_pose(tmp_path / "c.tf", "f")
    np.testing.assert_allclose(pose[:3, :3], rot)
    np.testing.assert_allclose(pose[:3, 3], [0.1, 0.2, 0.9])
    (tmp_path / "w.tf").write_text(f"world\nphoxi\n0.1 0.2 0.9\n{rows}\n")
    np.testing.assert_allclose(read_pose(tmp_path / "w.tf", "f") @ pose, np.eye(4), atol=1e-12)
    (tmp_path / "skew.json").write_text(json.dumps({"cam_to_world": (2 * np.eye(4)).tolist()}))
    with pytest.raises(RealDataError, match="rigid"):
        read_pose(tmp_path / "skew.json", "f")


def test_missing_intrinsics_names_the_frame(tmp_path):
    _write_frame(tmp_path, "f01")
    with pytest.raises(RealDataError, match="'f01'.*no intrinsics"):
        list(import_frames(tmp_path, RealConfig()))


def test_mask_of_another_size_is_an_error(tmp_path):
    _intrinsics(tmp_path)
    _write_frame(tmp_path, "f01", labels=np.ones((H + 3, W), np.uint16))
    with pytest.raises(RealDataError, match="'f01'.*masks are 32x27 but depth is 32x24"):
        list(import_frames(tmp_path, RealConfig()))


def test_corrupt_rgb_png(tmp_path):
    _intrinsics(tmp_path)
    folder = _write_frame(tmp_path, "f01")
    (folder / "rgb.png").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00garbage")
    with pytest.raises(RealDataError, match="'f01'.*cannot decode rgb.*corrupt"):
        list(import_frames(tmp_path, RealConfig()))


@pytest.mark.parametrize(("value", "match"), [(-0.5, "negative"), (np.nan, None)])
def test_nan_is_missing_and_negative_depth_is_an_error(tmp_path, value, match):
    _intrinsics(tmp_path)
    folder = _write_frame(tmp_path, "f01", depth_fmt="npy")
    depth = np.load(folder / "depth.npy")
    depth[0, :4] = value
    np.save(folder / "depth.npy", depth)
    if match:
        with pytest.raises(RealDataError, match=f"'f01'.*{match}"):
            list(import_frames(tmp_path, RealConfig()))
    else:
        (s,) = import_frames(tmp_path, RealConfig())
        assert (s.depth[0, :4] == 0).all() and np.isfinite(s.depth).all()


def test_no_masks_says_what_to_provide_and_none_imports_without_objects(tmp_path):
    _intrinsics(tmp_path)
    _write_frame(tmp_path, "f01", masks=None)
    with pytest.raises(
        RealDataError, match="'f01' has no masks.*sam_checkpoint.*mask_format='none'"
    ):
        list(import_frames(tmp_path, RealConfig()))
    with pytest.raises(RealDataError, match="'f01'.*0 object.*min_objects = 1"):
        list(import_frames(tmp_path, RealConfig(mask_format="none")))
    (s,) = import_frames(tmp_path, RealConfig(mask_format="none", min_objects=0))
    assert s.objects == [] and not s.instances.any()


def test_empty_input_folder(tmp_path):
    with pytest.raises(RealDataError, match="no frames"):
        list(import_frames(tmp_path, RealConfig()))


@pytest.mark.parametrize(
    ("field", "value"),
    [("layout", "kinect"), ("mask_format", "polygons"), ("inpaint_method", "magic"), ("erosion_px", -1),
     ("max_depth_m", 0.05), ("face_max_tilt_deg", 95.0), ("id_min", 0), ("voxel_m", 0.0)],
)  # fmt: skip
def test_config_rejects_bad_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field.split("_")[0]):
        RealConfig(**{field: value})


def test_frame_missing_a_file_is_skipped_warned_and_counted(tmp_path, caplog):
    _intrinsics(tmp_path)
    for name in ("a", "b", "c"):
        _write_frame(tmp_path, name)
    (tmp_path / "b" / "rgb.png").unlink()
    (tmp_path / "c" / "masks.png").unlink()
    stats = ImportStats()
    with caplog.at_level("WARNING", logger="generators.real"):
        samples = list(import_frames(tmp_path, RealConfig(), stats))
    assert [s.sample_id for s in samples] == ["real-easy-s0000000-t00-a"]
    assert stats.frames == 1 and stats.skipped == ["b: no rgb", "c: no masks"]
    assert stats.to_dict()["skipped_frames"] == 2
    assert "skipping frame 'b': no rgb" in caplog.text
    assert [f.name for f in list_frames(tmp_path, RealConfig())] == ["a", "b", "c"]


def test_shard_reads_only_its_frames_and_keeps_indices(tmp_path):
    _intrinsics(tmp_path)
    for name in ("f1", "f2", "f3"):
        _write_frame(tmp_path, name)
    (tmp_path / "f1" / "depth.png").unlink()
    stats = ImportStats()
    (s,) = import_shard(tmp_path, RealConfig(), 1, 1, stats)
    assert s.sample_id == "real-easy-s0000001-t00-f2" and stats.frames == 1
    (s,) = import_shard(tmp_path, RealConfig(), 0, 2, stats)  # f1 (skipped) and f2
    assert stats.skipped == ["f1: no depth"]


def test_mask_ids_outside_the_id_range_are_dropped_warned_and_counted(tmp_path, caplog):
    _intrinsics(tmp_path)
    labels = np.zeros((H, W), np.uint16)
    labels[8:14, 10:20] = 3
    labels[0:4, 0:4] = 900
    _write_frame(tmp_path, "f01", labels=labels)
    stats = ImportStats()
    with caplog.at_level("WARNING", logger="generators.real"):
        (s,) = import_frames(tmp_path, RealConfig(id_max=500), stats)
    assert [o.id for o in s.objects] == [3] and not (s.instances == 900).any()
    assert stats.ids_out_of_range == 1 and stats.frames_with_ids_out_of_range == 1
    assert "outside id_range [1, 500]" in caplog.text


def test_frame_without_objects_or_too_small_is_refused(tmp_path):
    _intrinsics(tmp_path)
    _write_frame(tmp_path, "f01", labels=np.zeros((H, W), np.uint16))
    with pytest.raises(RealDataError, match="'f01'.*0 object.*min_objects"):
        list(import_frames(tmp_path, RealConfig()))
    with pytest.raises(RealDataError, match="'f01'.*32x24, smaller than min_image_px = 30"):
        list(import_frames(tmp_path, RealConfig(min_image_px=30, min_objects=0)))


@pytest.mark.parametrize(
    ("count", "difficulty"),
    [(1, "easy"), (30, "easy"), (31, "moderate"), (48, "moderate"), (49, "hard")],
)
def test_difficulty_comes_from_the_object_count(count, difficulty):
    assert RealConfig().difficulty_for(count) == difficulty
    assert RealConfig(difficulty="hard").difficulty_for(count) == "hard"
    assert RealConfig(easy_max_objects=2, moderate_max_objects=3).difficulty_for(3) in (
        "easy", "moderate"
    )  # fmt: skip


def test_frame_with_many_objects_is_hard_and_its_name_is_made_safe(tmp_path):
    _intrinsics(tmp_path)
    labels = np.zeros((H, W), np.uint16)
    labels.reshape(-1)[: 50 * 4] = np.repeat(np.arange(1, 51), 4)
    _write_frame(tmp_path, "scan 7", labels=labels)
    (s,) = import_frames(tmp_path, RealConfig())
    assert s.difficulty == "hard" and len(s.objects) == 50
    assert s.sample_id == "real-hard-s0000000-t00-scan_7" and s.scene_id == "real-hard-s0000000"


def test_a_bool_depth_map_is_refused_not_read_as_metres(tmp_path):
    from generators.real.readers import read_depth

    np.save(tmp_path / "depth.npy", np.ones((4, 4), bool))
    with pytest.raises(RealDataError, match="'00'.*depth.npy holds bool values; expected numbers"):
        read_depth(tmp_path / "depth.npy", "00", 1e-3)


def test_a_non_numeric_focal_length_is_reported_as_such(tmp_path):
    path = tmp_path / "k.json"
    path.write_text(json.dumps({"fx": "abc", "fy": 500, "cx": 16, "cy": 12}))
    with pytest.raises(RealDataError, match="k.json: fx is 'abc'; expected a number"):
        read_intrinsics(path, "00")
    path.write_text(json.dumps({"fx": "500.5", "fy": 500, "cx": 16, "cy": 12}))
    assert read_intrinsics(path, "00").k[0, 0] == 500.5  # a number written as text
