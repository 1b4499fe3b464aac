"""Real frames through generate -> annotate -> label -> aggregate: split, difficulty, held
objects, fit flags, ``info`` and ``show --boxes`` (tiny splatted frames, through the CLI)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from generators.real.solids import Solid, render_solids
from labelkit.cli import main

# frame "a": 1 object (easy with easy_max_objects = 1); "b": 2 objects (moderate), the
# second hanging in the gripper and named in the frame's metadata.
FRAMES = {
    "a": [Solid("box", (0.05, 0.02, 0.04), (0.16, 0.10, 0.08))],
    "b": [
        Solid("box", (-0.08, 0.0, 0.05), (0.18, 0.12, 0.10)),
        Solid("box", (0.12, 0.05, 0.25), (0.14, 0.09, 0.08), held=True),
    ],
}
DIFFICULTY = {"a": "easy", "b": "moderate"}
IMPORT = [
    "--set", "real.easy_max_objects=1", "--set", "real.moderate_max_objects=2",
    "--set", "real.inpaint_method=\"none\"",
]  # fmt: skip


def write_frames(root: Path) -> None:
    """The solids' frames in the generic layout (rgb.png, depth.npy, masks.png, JSON side files)."""
    for name, solids in FRAMES.items():
        sample = render_solids(solids, sample_id=f"real-easy-s0000000-t00-{name}")
        d = root / name
        d.mkdir(parents=True)
        cv2.imwrite(str(d / "rgb.png"), cv2.cvtColor(sample.rgb, cv2.COLOR_RGB2BGR))
        np.save(d / "depth.npy", sample.depth.astype(np.float32))
        cv2.imwrite(str(d / "masks.png"), sample.instances.astype(np.uint16))
        k = sample.intrinsics
        (d / "intrinsics.json").write_text(
            json.dumps({"fx": k[0, 0], "fy": k[1, 1], "cx": k[0, 2], "cy": k[1, 2]})
        )
        held = [i + 1 for i, s in enumerate(solids) if s.held]
        pose = {"cam_to_world": sample.cam_to_world.tolist(), "held": held}
        (d / "cam_to_world.json").write_text(json.dumps(pose))


def run(*args) -> int:
    return main([str(a) for a in args])


def build(tmp: Path, *aggregate_args: str) -> Path:
    frames = tmp / "frames"
    if not frames.is_dir():
        write_frames(frames)
    out = tmp / "out"
    if not (out / "labels").is_dir():
        assert run("generate", "--out", out / "scenes", "--from-real", frames, *IMPORT) == 0
        assert run("annotate", out / "scenes", "--out", out / "annotated", *IMPORT) == 0
        assert (
            run("label", out / "annotated", "--out", out / "labels", "--provider", "offline") == 0
        )
    bench = tmp / f"bench{len(aggregate_args)}"
    assert run("aggregate", out / "labels", "--out", bench, *aggregate_args) == 0
    return bench


@pytest.fixture(scope="module")
def tmp(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("real-export")


@pytest.fixture(scope="module")
def bench(tmp) -> Path:
    return build(tmp)


def test_one_shard_of_mixed_difficulty_exports_each_row_under_its_own_folder(bench):
    files = sorted(p.relative_to(bench).as_posix() for p in bench.rglob("*.parquet"))
    assert files == ["data/test/easy/shard-00000.parquet", "data/test/moderate/shard-00000.parquet"]
    for path in files:
        table = pq.read_table(bench / path, columns=["sample_id", "difficulty", "split"])
        for row in table.to_pylist():
            assert row["split"] == "test"
            assert row["difficulty"] == path.split("/")[2]
            assert row["difficulty"] == DIFFICULTY[row["sample_id"].rsplit("-", 1)[-1]]


def test_held_object_is_flagged_and_left_out_of_the_order(bench):
    table = pq.read_table(bench / "data/test/moderate/shard-00000.parquet")
    row = table.to_pylist()[0]
    by_id = {o["id"]: o for o in row["objects"]}
    assert "held" in by_id[2]["fit_flags"] and "held" not in by_id[1]["fit_flags"]
    assert by_id[2]["attributes"] is None
    assert row["order"] == [1]
    assert np.isnan(row["order_scores"][1]) and np.isfinite(row["order_scores"][0])
    assert by_id[2]["extent"][2] == pytest.approx(0.08, abs=0.01)


def test_test_split_loads_as_a_test_split_with_hf_datasets(bench):
    datasets = pytest.importorskip("datasets")
    card = (bench / "README.md").read_text()
    assert "split: test" in card
    assert "## Fit flags (real frames)" in card and "| held | 1 |" in card
    assert "real-moderate-s0000001-t00-b:2 (held, off_table)" in card
    loaded = datasets.load_dataset(str(bench), cache_dir=str(bench.parent / "hf-cache"))
    assert list(loaded) == ["test"]
    assert loaded["test"].num_rows == 2


def test_resplit_puts_real_frames_into_train_and_val(tmp, bench):
    other = build(tmp, "--set", 'real_split="resplit"', "--set", "val_samples=1")
    splits = {p.relative_to(other).parts[1] for p in other.rglob("*.parquet")}
    assert splits == {"train", "val"}


def test_info_lists_sample_ids_fit_flags_and_import_stats(tmp, bench, capsys):
    assert run("info", tmp / "out") == 0
    text = capsys.readouterr().out
    assert "real-easy-s0000000-t00-a" in text and "real-moderate-s0000001-t00-b" in text
    assert "skipped frames   0" in text
    assert "fit flags" in text and "held 1" in text
    assert run("info", bench) == 0
    assert "held 1" in capsys.readouterr().out


def test_show_boxes_draws_every_object(bench, tmp):
    out = tmp / "show.png"
    assert run("show", bench, "real-moderate-s0000001-t00-b", "--out", out, "--beside") == 0
    from labelkit.show import box_wireframes
    from schemas.io import read_sample

    sample = read_sample(bench, "real-moderate-s0000001-t00-b")
    drawn = box_wireframes(sample)
    assert sorted(drawn) == [1, 2]
    image = cv2.imread(str(out))[-sample.height :]  # below the title and legend strip
    assert image.shape[1] == 2 * sample.width  # the box view beside the mask view
    plain = tmp / "plain.png"
    assert run("show", bench, sample.sample_id, "--out", plain, "--no-boxes") == 0
    mask_view = cv2.imread(str(plain))
    box_view = image[:, sample.width :]
    for corners in drawn.values():  # every object's wireframe is drawn where it projects
        u, v = np.rint(corners.mean(axis=0)).astype(int)
        assert 0 <= u < sample.width and 0 <= v < sample.height
        edges = cv2.absdiff(box_view, cv2.cvtColor(sample.rgb, cv2.COLOR_RGB2BGR)).max(axis=2) > 0
        x0, y0 = np.floor(corners.min(axis=0)).astype(int)
        x1, y1 = np.ceil(corners.max(axis=0)).astype(int)
        assert edges[max(y0, 0) : y1 + 1, max(x0, 0) : x1 + 1].sum() > 50
    assert mask_view.shape[1] == sample.width


def test_show_an_annotate_folder_draws_its_fitted_boxes(tmp):
    out = tmp / "annotated.png"
    assert run("show", tmp / "out" / "annotated", "--out", out) == 0
    assert cv2.imread(str(out)) is not None


def test_records_of_schema_2_0_still_read():
    from schemas.records import ObjectRecord

    old = {
        "id": 3, "category": "box", "center_world": [0, 0, 0.05], "quat_world": [0, 0, 0, 1],
        "euler_world": [0, 0, 0], "extent": [0.1, 0.1, 0.1], "center_cam": [0, 0, 1],
        "bbox_2d": [0, 0, 10, 10], "visible_px": 100, "visibility": 1.0, "truncated": False,
        "fit_quality": {"inlier_ratio": 0.5, "residual": 0.001, "visible_fraction": 1.0,
                        "num_points": 90, "reason": ""},
        "attributes": None,
    }  # fmt: skip
    obj = ObjectRecord.from_dict(old)
    assert obj.fit_flags == () and obj.fit_quality.note == "" and not obj.held
    assert ObjectRecord.from_dict({**old, "fit_flags": None}).fit_flags == ()
    assert ObjectRecord.from_dict(obj.to_dict()) == obj
