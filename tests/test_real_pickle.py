"""The restricted unpickler of real-frame side files: plain data and numpy arrays only."""

from __future__ import annotations

import collections
import json
import os
import pickle

import cv2
import numpy as np
import pytest

from generators.real.errors import RealDataError
from generators.real.frames import RealConfig, import_frames
from generators.real.safe_pickle import UnsafePickleError, load_restricted


class _Payload:
    def __reduce__(self):
        return (os.system, ("echo owned",))


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_plain_data_and_numpy_arrays_round_trip(protocol):
    value = {
        "K": np.eye(3),
        "pose": np.arange(16, dtype=np.float32).reshape(4, 4),
        "ids": [1, 2, (3, 4)],
        "name": "obj_9",
        "scale": np.float64(0.001),
        "none": None,
        "flag": True,
    }
    back = load_restricted(pickle.dumps(value, protocol=protocol))
    assert back.keys() == value.keys() and back["ids"] == [1, 2, (3, 4)]
    np.testing.assert_array_equal(back["pose"], value["pose"])
    assert back["pose"].dtype == np.float32 and back["scale"] == 0.001


@pytest.mark.parametrize(
    "value",
    [
        _Payload(),
        {"ok": 1, "bad": [_Payload()]},
        os.system,
        collections.OrderedDict(a=1),
        np.array([1, "x", None], dtype=object),
        {"arr": np.ma.masked_array([1, 2], mask=[0, 1])},
        {1, 2},
    ],
    ids=[
        "reduce-os.system",
        "nested",
        "function",
        "ordereddict",
        "object-array",
        "ndarray-subclass",
        "set",
    ],
)
def test_anything_else_is_refused(value):
    with pytest.raises(UnsafePickleError):
        load_restricted(pickle.dumps(value))


def test_garbage_and_truncated_streams_are_refused():
    with pytest.raises(UnsafePickleError, match="not a readable pickle"):
        load_restricted(b"not a pickle")
    with pytest.raises(UnsafePickleError):
        load_restricted(pickle.dumps({"a": np.eye(3)})[:-5])


def test_a_malicious_meta_file_is_refused_with_the_frame_named(tmp_path):
    folder = tmp_path / "00"
    folder.mkdir()
    cv2.imwrite(str(folder / "rgb.png"), np.zeros((24, 32, 3), np.uint8))
    np.save(folder / "depth.npy", np.full((24, 32), 0.8, np.float32))
    seg = np.zeros((24, 32), np.uint8)
    seg[5:10, 5:10] = 101
    cv2.imwrite(str(folder / "seg.png"), seg)
    (folder / "meta_data.pkl").write_bytes(pickle.dumps({"intrinsics": _Payload()}))
    with pytest.raises(
        RealDataError,
        match=r"'00'.*refusing intrinsics file meta_data.pkl.*posix.system|'00'.*refusing",
    ):
        list(import_frames(tmp_path, RealConfig(layout="m2t2")))
    k = np.array([[40.0, 0, 15.5], [0, 40.0, 11.5], [0, 0, 1]])
    meta = {
        "intrinsics": k,
        "camera_pose": np.eye(4),
        "ee_pose": np.eye(4),
        "label_map": {"obj_1": 101},
    }
    (folder / "meta_data.pkl").write_bytes(pickle.dumps(meta))
    (s,) = import_frames(tmp_path, RealConfig(layout="m2t2"))
    assert s.sample_id.endswith("-00") and [o.id for o in s.objects] == [101]
    np.testing.assert_allclose(s.intrinsics, k)
    assert json.dumps(s.ee_pose.tolist())  # a 7-vector from the 4x4
