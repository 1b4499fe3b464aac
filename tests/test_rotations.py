"""``priors.rotations``: round trips and agreement with scipy, on random rotations."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from priors.rotations import (
    CORNER_SIGNS,
    box_corners,
    matrix_to_quat,
    quat_from_roll_pitch_yaw,
    quat_to_matrix,
    roll_pitch_yaw,
)

quats = st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(
    lambda q: np.linalg.norm(q) > 0.1
)


@settings(max_examples=60, deadline=None)
@given(quats)
def test_quat_to_matrix_matches_scipy_and_round_trips(q):
    q = np.asarray(q)
    r = quat_to_matrix(q)
    assert np.allclose(r, Rotation.from_quat(q).as_matrix(), atol=1e-12)
    back = matrix_to_quat(r)
    unit = q / np.linalg.norm(q)
    assert np.allclose(back, unit if unit[3] >= 0 else -unit, atol=1e-9) or np.isclose(
        abs(unit[3]), 0.0, atol=1e-9
    )
    assert np.allclose(quat_to_matrix(back), r, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(quats)
def test_euler_round_trip(q):
    q = np.asarray(q)
    rpy = roll_pitch_yaw(q)
    assert np.allclose(quat_to_matrix(quat_from_roll_pitch_yaw(rpy)), quat_to_matrix(q), atol=1e-7)
    if np.isclose(abs(rpy[1]), np.pi / 2, atol=1e-4):
        return  # gimbal lock: roll and yaw are not unique
    diff = np.angle(np.exp(1j * (rpy - Rotation.from_quat(q).as_euler("xyz"))))  # wrapped
    assert np.allclose(diff, 0.0, atol=1e-7)


def test_batched_shapes():
    q = Rotation.random(5, random_state=0).as_quat()
    assert quat_to_matrix(q).shape == (5, 3, 3)
    assert quat_to_matrix(q.reshape(5, 1, 4)).shape == (5, 1, 3, 3)
    assert matrix_to_quat(quat_to_matrix(q)).shape == (5, 4)
    assert roll_pitch_yaw(q).shape == (5, 3)


def test_box_corners_from_quats_and_matrices():
    q = Rotation.random(3, random_state=1).as_quat()
    c = np.array([[0.0, 0.0, 0.1], [0.2, -0.1, 0.05], [0.0, 0.3, 0.0]])
    e = np.array([[0.1, 0.2, 0.3], [0.05, 0.05, 0.1], [0.2, 0.1, 0.04]])
    a = box_corners(c, q, e)
    b = box_corners(c, quat_to_matrix(q), e)
    assert a.shape == (3, 8, 3) and np.allclose(a, b)
    assert np.allclose(a.mean(axis=1), c)
    for n in range(3):
        local = (a[n] - c[n]) @ quat_to_matrix(q[n])  # back into box axes
        assert np.allclose(local, CORNER_SIGNS * e[n] / 2)


def test_zero_quaternion_is_refused():
    with pytest.raises(ValueError, match="zero-norm"):
        quat_to_matrix(np.zeros(4))
