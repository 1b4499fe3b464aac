"""Hand-built scenes with known answers, attributes, the SPH order, config and imports."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from priors import (
    DEFAULT_ISOLATION_THRESHOLD,
    ISOLATION_SAFETY_MARGIN,
    PriorsConfig,
    compute_priors,
    object_attributes,
    prompt_attributes,
    sph_order,
)
from priors.workspace import SUCTION_CUP_RADIUS
from schemas.records import ObjectArrays, ObjectAttributes
from vlm_clients.prompt_text import ATTRIBUTE_KEYS, REACH_KEY

REPO = Path(__file__).resolve().parents[1]
EE_POSE = np.array([0.5, -0.4, 0.5, 0.0, 0.0, 0.0, 1.0])
IDENTITY = (0.0, 0.0, 0.0, 1.0)
CFG = PriorsConfig()


def scene(*boxes: tuple) -> ObjectArrays:
    """Boxes as (center xyz, quat xyzw, extents xyz); ids 1..N in order."""
    return ObjectArrays(
        ids=np.arange(1, len(boxes) + 1, dtype=np.int32),
        centers=np.array([b[0] for b in boxes], float),
        quats=np.array([b[1] for b in boxes], float),
        extents=np.array([b[2] for b in boxes], float),
    )


def quat(euler_xyz_deg) -> tuple:
    return tuple(Rotation.from_euler("xyz", euler_xyz_deg, degrees=True).as_quat())


# ----------------------------------------------------------------- hand-built scenes


def test_two_stacked_boxes():
    r = compute_priors(
        scene(
            ((0.0, 0.0, 0.05), IDENTITY, (0.2, 0.1, 0.1)),  # bottom, top face at z = 0.1
            ((0.03, 0.0, 0.125), IDENTITY, (0.1, 0.1, 0.05)),  # resting on it
        ),
        EE_POSE,
        CFG,
    )
    assert r.is_local_highest.tolist() == [False, True]
    assert r.blocked.tolist() == [[False, True], [False, False]]
    assert r.footprint_distances[0, 1] == 0.0
    assert r.is_isolated.tolist() == [False, False]
    np.testing.assert_allclose(r.z_max, [0.1, 0.15])


def test_touching_neighbours_do_not_block():
    """A tall box face to face beside a short one, and an equal-height neighbour."""
    r = compute_priors(
        scene(
            ((0.0, 0.0, 0.025), IDENTITY, (0.1, 0.1, 0.05)),
            ((0.1, 0.0, 0.1), IDENTITY, (0.1, 0.1, 0.2)),  # touches box 1 at x = 0.05
            ((-0.1, 0.0, 0.025), IDENTITY, (0.1, 0.1, 0.05)),  # touches at x = -0.05
        ),
        EE_POSE,
        CFG,
    )
    assert r.is_local_highest.all()
    assert r.footprint_distances[0, 1] == 0.0 and r.footprint_distances[0, 2] == 0.0
    assert r.footprint_distances[1, 2] == pytest.approx(0.1)
    assert not r.is_isolated.any()


def test_box_leaning_on_another():
    """A plank tilted 35 degrees rests on the top-left edge of a cube and overhangs it."""
    theta = math.radians(35.0)
    direction = np.array([math.cos(theta), 0.0, math.sin(theta)])  # plank's long axis
    normal = np.array([-math.sin(theta), 0.0, math.cos(theta)])  # plank's thickness axis
    contact = np.array([-0.05, 0.0, 0.1])  # the cube's top-left edge
    plank_center = contact + 0.02 * direction + 0.01 * normal
    r = compute_priors(
        scene(
            ((0.0, 0.0, 0.05), IDENTITY, (0.1, 0.1, 0.1)),
            (tuple(plank_center), quat((0.0, -35.0, 0.0)), (0.3, 0.08, 0.02)),
        ),
        EE_POSE,
        CFG,
    )
    assert r.is_local_highest.tolist() == [False, True]
    np.testing.assert_allclose(r.tilt_deg, [0.0, 35.0], atol=1e-9)
    assert r.rotation_class.tolist() == ["small", "large"]


def test_box_leaning_against_a_side_does_not_block_it():
    """A plank leaning towards a tall box, its top end 1 mm short of the box's face."""
    theta = math.radians(60.0)
    top_end = np.array([-0.051, 0.0, 0.15])
    plank_center = top_end - 0.1 * np.array([math.cos(theta), 0.0, math.sin(theta)])
    r = compute_priors(
        scene(
            ((0.0, 0.0, 0.15), IDENTITY, (0.1, 0.1, 0.3)),
            (tuple(plank_center), quat((0.0, -60.0, 0.0)), (0.2, 0.08, 0.001)),
        ),
        EE_POSE,
        CFG,
    )
    assert r.is_local_highest.tolist() == [True, True]
    assert 0.0 < r.footprint_distances[0, 1] < 0.001


def ring_scene(count: int, radius: float, tangential: float, radial: float) -> ObjectArrays:
    boxes = [((0.0, 0.0, 0.025), IDENTITY, (0.1, 0.1, 0.05))]
    for k in range(count):
        a = 2 * math.pi * k / count
        center = (radius * math.cos(a), radius * math.sin(a), 0.025)
        boxes.append((center, quat((0.0, 0.0, math.degrees(a))), (radial, tangential, 0.05)))
    return scene(*boxes)


def test_ring_of_boxes_around_an_isolated_one():
    # Twelve boxes at radius 0.3: neighbours are mirror images across the bisector at
    # 15 degrees, so their gap is twice the inner corner's distance to that line.
    objects = ring_scene(12, radius=0.3, tangential=0.13, radial=0.06)
    gap = 2.0 * (0.27 * math.sin(math.radians(15)) - 0.065 * math.cos(math.radians(15)))
    r = compute_priors(objects, EE_POSE, CFG)
    np.testing.assert_allclose(r.min_footprint_distance[1:], gap, rtol=1e-9)
    assert gap < CFG.isolation_threshold
    assert r.is_isolated.tolist() == [True] + [False] * 12
    assert r.is_local_highest.all()
    looser = compute_priors(objects, EE_POSE, PriorsConfig(isolation_threshold=0.9 * gap))
    assert looser.is_isolated.all()


def test_box_under_a_tilted_lid():
    small = ((0.0, 0.0, 0.02), IDENTITY, (0.06, 0.06, 0.04))
    lid = ((0.0, 0.0, 0.12), quat((10.0, 0.0, 0.0)), (0.3, 0.3, 0.01))
    r = compute_priors(scene(small, lid), EE_POSE, CFG)
    assert r.is_local_highest.tolist() == [False, True]
    assert r.footprint_distances[0, 1] == 0.0  # nested footprints
    np.testing.assert_allclose(r.tilt_deg, [0.0, 10.0], atol=1e-9)
    assert r.rotation_class.tolist() == ["small", "small"]
    # The same lid moved aside no longer covers the box.
    aside = ((0.3, 0.0, 0.12), lid[1], lid[2])
    r = compute_priors(scene(small, aside), EE_POSE, CFG)
    assert r.is_local_highest.tolist() == [True, True]


def test_upside_down_box_has_the_same_priors():
    upright = scene(((0.0, 0.0, 0.05), IDENTITY, (0.2, 0.1, 0.1)))
    flipped = scene(((0.0, 0.0, 0.05), (1.0, 0.0, 0.0, 0.0), (0.2, 0.1, 0.1)))
    a, b = compute_priors(upright, EE_POSE, CFG), compute_priors(flipped, EE_POSE, CFG)
    assert b.tilt_deg[0] == 0.0 and a.tilt_deg[0] == 0.0
    np.testing.assert_allclose(b.footprint_area, a.footprint_area)
    np.testing.assert_allclose(b.z_max, a.z_max)


def test_lone_object_and_empty_scene():
    r = compute_priors(scene(((0.0, 0.0, 0.05), IDENTITY, (0.1, 0.1, 0.1))), EE_POSE, CFG)
    assert r.min_footprint_distance[0] == math.inf
    assert r.is_isolated[0] and r.is_local_highest[0]
    empty = ObjectArrays(
        ids=np.zeros(0, np.int32),
        centers=np.zeros((0, 3)),
        quats=np.zeros((0, 4)),
        extents=np.zeros((0, 3)),
    )
    assert compute_priors(empty, EE_POSE, CFG).count == 0
    assert sph_order(empty, EE_POSE, CFG).shape == (0,)


# ------------------------------------------------------------------------ attributes


@pytest.mark.parametrize(
    ("extents", "size", "box_area_flat"),
    [
        ((0.0717, 0.1636, 0.2138), "large", "large"),  # cracker box
        ((0.0452, 0.0921, 0.1762), "large", "large"),  # sugar box
        ((0.0383, 0.0897, 0.1130), "small", "small"),  # pudding box
        ((0.0298, 0.0727, 0.0894), "small", "small"),  # gelatin box
        ((0.0573, 0.0834, 0.1015), "small", "small"),  # potted meat can
    ],
)
def test_ycb_classes(extents, size, box_area_flat):
    # Lying flat: the shortest edge is vertical, so the top face is the largest face.
    e = sorted(extents, reverse=True)
    r = compute_priors(scene(((0.0, 0.0, e[2] / 2), IDENTITY, tuple(e))), EE_POSE, CFG)
    assert r.size_class[0] == size
    assert r.box_area_class[0] == box_area_flat
    np.testing.assert_allclose(r.top_face_area[0], e[0] * e[1])
    np.testing.assert_allclose(r.footprint_area[0], e[0] * e[1])


def test_box_area_depends_on_the_face_up():
    sugar_standing = ((0.0, 0.0, 0.0881), IDENTITY, (0.0452, 0.0921, 0.1762))
    r = compute_priors(scene(sugar_standing), EE_POSE, CFG)
    assert r.box_area_class[0] == "small"
    assert r.top_face_area[0] == pytest.approx(0.0452 * 0.0921)


def test_rotation_and_distance_attributes():
    objects = scene(
        ((0.5, -0.1, 0.05), quat((0.0, 0.0, 70.0)), (0.1, 0.1, 0.1)),  # yaw only
        ((0.2, -0.4, 0.05), quat((25.0, 0.0, 0.0)), (0.1, 0.1, 0.1)),
        ((0.0, 0.0, 0.05), quat((0.0, 50.0, 0.0)), (0.1, 0.1, 0.1)),  # 40 from its x axis
    )
    r = compute_priors(objects, EE_POSE, CFG)
    np.testing.assert_allclose(r.rotation_degree, [0.0, 25.0, 40.0], atol=1e-9)
    assert r.rotation_class.tolist() == ["small", "large", "large"]
    np.testing.assert_allclose(r.relative_position_to_robot, [0.3, 0.3, math.hypot(0.5, 0.4)])


def test_prompt_and_record_attributes():
    objects = scene(
        ((0.0, 0.0, 0.05), IDENTITY, (0.2, 0.1, 0.1)),
        ((0.03, 0.0, 0.125), IDENTITY, (0.1, 0.1, 0.05)),
    )
    r = compute_priors(objects, EE_POSE, CFG)
    rows = prompt_attributes(r)
    assert tuple(rows[0]) == ATTRIBUTE_KEYS + (REACH_KEY,)  # the prompt template's order
    assert rows[1] == {
        "id": 2,
        "is_isolated": False,
        "is_local_highest": True,
        "size": "small",
        "box_area": "small",
        "rotation_degree": "small",
        "relative_position_to_robot": pytest.approx(math.hypot(0.47, 0.4)),
        "reachable": True,
    }
    assert all(type(v) in (int, bool, str, float) for row in rows for v in row.values())
    records = object_attributes(r)
    assert isinstance(records[0], ObjectAttributes)
    assert records[0].is_local_highest is False and records[0].size == "large"
    assert records[0].z_max == pytest.approx(0.1)


def test_the_label_stage_builds_the_same_prompt_rows_from_stored_attributes():
    """Annotations store ``ObjectAttributes`` as dicts; the label stage's rows from them
    equal ``prompt_attributes`` of the live result, and an object without a box is left
    out."""
    import dataclasses

    from labelkit.stages.label import attributes_for_prompt

    objects = scene(
        ((0.0, 0.0, 0.05), IDENTITY, (0.2, 0.1, 0.1)),
        ((0.03, 0.0, 0.125), IDENTITY, (0.1, 0.1, 0.05)),
    )
    r = compute_priors(objects, EE_POSE, CFG)
    stored = [
        {"id": int(i), "attributes": dataclasses.asdict(a)}
        for i, a in zip(r.ids, object_attributes(r), strict=True)
    ]
    stored.append({"id": 9, "attributes": None})
    assert attributes_for_prompt(stored) == prompt_attributes(r)


def test_ee_pose_is_validated():
    with pytest.raises(ValueError, match="ee_pose"):
        compute_priors(scene(((0, 0, 0.05), IDENTITY, (0.1, 0.1, 0.1))), EE_POSE[:3], CFG)


def test_bad_boxes_are_rejected():
    with pytest.raises(ValueError, match="extents"):
        compute_priors(scene(((0, 0, 0.05), IDENTITY, (0.1, 0.0, 0.1))), EE_POSE, CFG)
    with pytest.raises(ValueError, match="quats"):
        compute_priors(scene(((0, 0, 0.05), (0, 0, 0, 0), (0.1, 0.1, 0.1))), EE_POSE, CFG)


# ----------------------------------------------------------------------------- SPH


def clutter(rng: np.random.Generator, n: int) -> ObjectArrays:
    return ObjectArrays(
        ids=rng.permutation(np.arange(10, 10 + n)).astype(np.int32),
        centers=np.c_[rng.uniform(-0.3, 0.3, (n, 2)), rng.uniform(0.0, 0.2, n)],
        quats=Rotation.random(n, random_state=rng.integers(1 << 31)).as_quat(),
        extents=rng.uniform(0.03, 0.2, (n, 3)),
    )


def test_sph_is_a_permutation_and_first_pick_is_topmost():
    rng = np.random.default_rng(7)
    for _ in range(200):
        objects = clutter(rng, int(rng.integers(1, 30)))
        order = sph_order(objects, EE_POSE, CFG)
        assert sorted(order.tolist()) == sorted(objects.ids.tolist())
        r = compute_priors(objects, EE_POSE, CFG)
        first = int(np.flatnonzero(objects.ids == order[0])[0])
        assert r.is_local_highest[first]


def test_sph_sort_key():
    far = 0.33  # inside the workspace W (|y| <= 0.35 m): reachable
    objects = scene(
        ((-0.2, 0.3, 0.05), IDENTITY, (0.2, 0.1, 0.1)),  # 1: under 2
        ((-0.2, 0.3, 0.125), IDENTITY, (0.1, 0.1, 0.05)),  # 2: topmost, small, on 1
        ((0.1, -far, 0.11), IDENTITY, (0.0717, 0.1636, 0.2138)),  # 3: isolated, large
        ((0.3, 0.1, 0.05), quat((30.0, 0.0, 0.0)), (0.05, 0.05, 0.05)),  # 4: tilted, near
        ((0.3, 0.25, 0.025), IDENTITY, (0.05, 0.05, 0.05)),  # 5: flat, a bit farther
        ((0.3, 0.25, 0.025), IDENTITY, (0.05, 0.05, 0.05)),  # 6: coincides with 5
    )
    r = compute_priors(objects, EE_POSE, CFG)
    assert r.is_isolated.tolist() == [False, False, True, True, False, False]
    assert r.is_local_highest.tolist() == [False, True, True, True, True, True]
    # 3 (criterion 1) first; then topmost small tilts by distance (5, 6 tie -> id; 2);
    # then the topmost tilted 4; then the covered 1.
    assert sph_order(objects, EE_POSE, CFG).tolist() == [3, 5, 6, 2, 4, 1]


def test_sph_does_not_depend_on_input_order():
    rng = np.random.default_rng(3)
    objects = clutter(rng, 25)
    perm = rng.permutation(25)
    shuffled = ObjectArrays(
        ids=objects.ids[perm],
        centers=objects.centers[perm],
        quats=objects.quats[perm],
        extents=objects.extents[perm],
    )
    np.testing.assert_array_equal(
        sph_order(objects, EE_POSE, CFG), sph_order(shuffled, EE_POSE, CFG)
    )


# ---------------------------------------------------------------------------- config


def test_default_threshold_derives_from_the_cup():
    assert DEFAULT_ISOLATION_THRESHOLD == SUCTION_CUP_RADIUS + ISOLATION_SAFETY_MARGIN
    assert CFG.isolation_threshold == DEFAULT_ISOLATION_THRESHOLD


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("isolation_threshold", 0.0),
        ("isolation_threshold", -0.01),
        ("size_large_min_volume", math.nan),
        ("box_area_large_min", math.inf),
        ("rotation_small_max_deg", 90.0),
        ("rotation_small_max_deg", True),
        ("box_area_large_min", "0.01"),
    ],
)
def test_config_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        PriorsConfig(**{field: value})


# --------------------------------------------------------------------------- imports

_BLOCKED_IMPORT = """
import importlib, pkgutil, sys
for name in ("pybullet", "pybullet_data", "torch", "httpx", "cv2", "open3d"):
    sys.modules[name] = None  # any import of these now raises ImportError
import priors
for module in pkgutil.iter_modules(priors.__path__):
    importlib.import_module("priors." + module.name)
print(len(list(pkgutil.iter_modules(priors.__path__))))
"""


def test_priors_imports_without_simulator_network_or_torch():
    done = subprocess.run(
        [sys.executable, "-c", _BLOCKED_IMPORT],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert int(done.stdout.strip()) >= 7
