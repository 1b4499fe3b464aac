"""Mask formats: COCO RLE codec, stacks, label images, folders, SAM JSON, npz, SAM wiring."""

from __future__ import annotations

import json
import sys
import types

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from generators.real.errors import RealDataError
from generators.real.masks import (
    _counts_from_string,
    _counts_to_string,
    masks_from_stack,
    read_masks,
    rle_decode,
    rle_encode,
    run_sam,
)

FULL_RANGE = (1, 65535)


@pytest.mark.parametrize(
    ("text", "counts"),
    [
        ("532", [5, 3, 2]),  # small counts are one character each: chr(48 + c)
        ("1112", [1, 1, 1, 3]),  # from the 4th count on, the delta to counts[i-2] is stored
        ("222O", [2, 2, 2, 1]),  # a delta of -1: 31 + 48 = 'O', sign bit 0x10 set
    ],
)
def test_compressed_counts_known_vectors(text, counts):
    assert _counts_from_string(text) == counts
    assert _counts_to_string(counts) == text


def test_rle_is_column_major_and_starts_with_zeros():
    rle = {"size": [2, 3], "counts": [1, 2, 3]}  # F-order: 0, 1, 1, 0, 0, 0
    mask = rle_decode(rle)
    assert mask.tolist() == [[False, True, False], [True, False, False]]


@settings(max_examples=60, deadline=None)
@given(arrays(bool, st.tuples(st.integers(1, 17), st.integers(1, 23))))
def test_rle_round_trip(mask):
    rle = rle_encode(mask)
    assert isinstance(rle["counts"], str)
    np.testing.assert_array_equal(rle_decode(rle), mask)


def test_rle_wrong_total_is_rejected():
    with pytest.raises(ValueError, match="sum"):
        rle_decode({"size": [2, 2], "counts": [1, 1]})


def test_stack_paints_small_masks_over_large_ones():
    big = np.zeros((6, 6), bool)
    big[:, :] = True
    small = np.zeros((6, 6), bool)
    small[2:4, 2:4] = True
    found = masks_from_stack(np.stack([small, big]), ids=[7, 3])
    assert found.ids == (7, 3)
    assert (found.labels[2:4, 2:4] == 7).all()
    assert (found.labels == 3).sum() == 32


def test_label_image_keeps_only_the_id_range(tmp_path):
    labels = np.zeros((5, 6), np.uint8)
    labels[0, :] = 2  # table
    labels[2, 1:3] = 101
    labels[3, 4] = 255
    cv2.imwrite(str(tmp_path / "seg.png"), labels)
    found = read_masks(tmp_path / "seg.png", "label", "f0", (101, 255))
    assert found.ids == (101, 255)
    assert found.labels.dtype == np.uint16 and (found.labels[0] == 0).all()


def test_folder_ids_from_file_names_and_sam_json(tmp_path):
    folder = tmp_path / "masks"
    folder.mkdir()
    a = np.zeros((8, 9), np.uint8)
    a[1:3, 1:4] = 255
    b = np.zeros((8, 9), np.uint8)
    b[5:7, 5:8] = 1
    cv2.imwrite(str(folder / "mask_004.png"), a)
    cv2.imwrite(str(folder / "mask_012.png"), b)
    found = read_masks(folder, "auto", "f0", FULL_RANGE)
    assert found.ids == (4, 12)
    assert (found.labels == 4).sum() == 6 and (found.labels == 12).sum() == 6

    anns = [{"segmentation": rle_encode(m > 0), "area": int((m > 0).sum())} for m in (a, b)]
    (tmp_path / "sam.json").write_text(json.dumps({"annotations": anns}))
    sam = read_masks(tmp_path / "sam.json", "auto", "f0", FULL_RANGE)
    assert sam.ids == (1, 2)
    np.testing.assert_array_equal(sam.labels == 1, a > 0)


def test_npz_stack_keeps_an_empty_mask_listed(tmp_path):
    stack = np.zeros((2, 4, 5), bool)
    stack[0, 1:3, 1:3] = True
    np.savez(tmp_path / "m.npz", masks=stack, ids=np.array([5, 9]))
    found = read_masks(tmp_path / "m.npz", "auto", "f0", FULL_RANGE)
    assert found.ids == (5, 9)
    assert (found.labels == 9).sum() == 0


def test_foreground_components_drop_specks(tmp_path):
    fg = np.zeros((20, 20), np.uint8)
    fg[2:8, 2:8] = 255
    fg[12:18, 10:19] = 255
    fg[0, 19] = 255  # a one-pixel speck
    cv2.imwrite(str(tmp_path / "fg.png"), fg)
    found = read_masks(tmp_path / "fg.png", "foreground", "f0", FULL_RANGE, min_area_px=4)
    assert found.ids == (1, 2)
    assert found.labels[0, 19] == 0


def test_corrupt_mask_png_names_the_frame(tmp_path):
    (tmp_path / "seg.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    with pytest.raises(RealDataError, match="'f7'.*corrupt"):
        read_masks(tmp_path / "seg.png", "label", "f7", FULL_RANGE)


def test_sam_without_package_or_checkpoint_says_what_to_do(tmp_path, monkeypatch):
    rgb = np.zeros((8, 8, 3), np.uint8)
    with pytest.raises(RealDataError, match="does not exist.*never"):
        run_sam(rgb, tmp_path / "missing.pth", "vit_b", 1, 1.0, "f0")
    ckpt = tmp_path / "sam.pth"
    ckpt.write_bytes(b"weights")
    monkeypatch.setitem(sys.modules, "segment_anything", None)  # import fails
    with pytest.raises(RealDataError, match="segment_anything"):
        run_sam(rgb, ckpt, "vit_b", 1, 1.0, "f0")


def test_sam_automatic_mask_generator_is_called_and_filtered(tmp_path, monkeypatch):
    ckpt = tmp_path / "sam.pth"
    ckpt.write_bytes(b"weights")
    seen = {}

    class FakeGenerator:
        def __init__(self, model):
            seen["model"] = model

        def generate(self, image):
            seen["shape"] = image.shape
            obj = np.zeros(image.shape[:2], bool)
            obj[2:5, 2:6] = True
            table = np.ones(image.shape[:2], bool)
            speck = np.zeros(image.shape[:2], bool)
            speck[0, 0] = True
            return [{"segmentation": m} for m in (table, obj, speck)]

    fake = types.ModuleType("segment_anything")
    fake.sam_model_registry = {"vit_b": lambda checkpoint: ("model", checkpoint)}
    fake.SamAutomaticMaskGenerator = FakeGenerator
    monkeypatch.setitem(sys.modules, "segment_anything", fake)
    found = run_sam(np.zeros((10, 12, 3), np.uint8), ckpt, "vit_b", 2, 0.5, "f0")
    assert seen["model"] == ("model", str(ckpt)) and seen["shape"] == (10, 12, 3)
    assert found.ids == (1,) and (found.labels == 1).sum() == 12
