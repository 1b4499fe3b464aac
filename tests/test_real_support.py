"""Real box fits of held, stacked, concave and leaning objects (splatted solids)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from generators.real.boxfit import fit_boxes
from generators.real.frames import RealConfig
from generators.real.solids import Solid, render_solids

CFG = RealConfig(inpaint_method="none")
HEIGHT_TOL_M = 0.01


def _fit(solids, cfg=CFG, **view):
    sample = render_solids(solids, **view)
    objects, info = fit_boxes(sample, cfg)
    assert info.reason == ""
    return {o.id: o for o in objects}, sample


def _bottom(obj) -> float:
    rot = Rotation.from_quat(obj.quat_world).as_matrix()
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    corners = np.asarray(obj.center_world) + (signs * 0.5 * np.asarray(obj.extent)) @ rot.T
    return float(corners[:, 2].min())


def test_a_box_on_the_table_rests_on_it():
    objects, _ = _fit([Solid("box", (0.0, 0.0, 0.05), (0.2, 0.15, 0.10))])
    box = objects[1]
    assert box.extent[2] == pytest.approx(0.10, abs=HEIGHT_TOL_M)
    assert _bottom(box) == pytest.approx(0.0, abs=0.005)
    assert "off_table" not in box.fit_flags and "held" not in box.fit_flags


def test_a_hanging_box_gets_its_true_height_and_is_held():
    hanging = Solid("box", (0.0, 0.0, 0.25), (0.16, 0.10, 0.10), held=True)
    objects, _ = _fit([hanging])
    box = objects[1]
    assert box.extent[2] == pytest.approx(0.10, abs=HEIGHT_TOL_M)  # not 0.30: not down to the table
    assert _bottom(box) == pytest.approx(0.20, abs=HEIGHT_TOL_M)
    assert {"held", "off_table"} <= set(box.fit_flags)
    assert "held by the robot" in box.fit_quality.note


def test_a_hanging_box_not_named_held_is_seen_to_hang():
    objects, _ = _fit([Solid("box", (0.0, 0.0, 0.25), (0.16, 0.10, 0.10))])
    box = objects[1]
    assert box.extent[2] == pytest.approx(0.10, abs=HEIGHT_TOL_M)
    assert box.fit_flags == ("off_table",)


def test_a_box_on_a_box_gets_its_own_height():
    lower = Solid("box", (0.0, 0.0, 0.05), (0.30, 0.20, 0.10))
    upper = Solid("box", (0.02, 0.0, 0.13), (0.12, 0.08, 0.06))
    objects, _ = _fit([lower, upper])
    assert objects[1].extent[2] == pytest.approx(0.10, abs=HEIGHT_TOL_M)
    assert objects[2].extent[2] == pytest.approx(0.06, abs=HEIGHT_TOL_M)  # not 0.16
    assert _bottom(objects[2]) == pytest.approx(0.10, abs=HEIGHT_TOL_M)
    assert "off_table" in objects[2].fit_flags and "off_table" not in objects[1].fit_flags
    assert "rests on object 1" in objects[2].fit_quality.note


@pytest.mark.parametrize("view", [{}, {"eye": (0.0, -0.01, 0.9)}], ids=["oblique", "top-down"])
def test_a_bowl_gets_its_rim_height_for_every_seed(view):
    bowl = Solid("bowl", (0.0, 0.0, 0.0), (0.10, 0.15, 0.055))
    sample = render_solids([bowl], **view)
    heights = []
    for seed in range(10):
        objects, _ = fit_boxes(sample, RealConfig(inpaint_method="none", seed=seed))
        heights.append(objects[0].extent[2])
    assert max(heights) - min(heights) <= 0.005
    assert np.median(heights) == pytest.approx(0.055, abs=HEIGHT_TOL_M)


@pytest.mark.parametrize("tilt_deg", [10.0, 15.0])
def test_a_leaning_box_gets_its_tilt(tilt_deg):
    rot = Rotation.from_euler("xyz", [tilt_deg, 0.0, 20.0], degrees=True)
    extent = np.array([0.20, 0.15, 0.05])
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    lift = -float(
        ((signs * extent / 2) @ rot.as_matrix().T)[:, 2].min()
    )  # lowest edge on the table
    box = Solid("box", (0.0, 0.0, lift), tuple(extent), tuple(rot.as_quat()))
    objects, _ = _fit([box])
    fit = objects[1]
    axis = Rotation.from_quat(fit.quat_world).as_matrix()[:, 2]
    error = math.degrees(math.acos(abs(float(axis @ rot.as_matrix()[:, 2]))))
    assert error <= 5.0
    fit_tilt = math.degrees(math.acos(abs(axis[2])))
    assert fit_tilt == pytest.approx(tilt_deg, abs=5.0)
    assert fit.extent[2] == pytest.approx(0.05, abs=HEIGHT_TOL_M)


def test_level_boxes_stay_level():
    objects, _ = _fit([Solid("box", (0.0, 0.0, 0.04), (0.18, 0.12, 0.08))])
    axis = Rotation.from_quat(objects[1].quat_world).as_matrix()[:, 2]
    assert math.degrees(math.acos(abs(axis[2]))) < 1.0
