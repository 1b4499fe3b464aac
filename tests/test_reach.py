"""Reachability: the attribute, SPH's last place for unreachable objects, the prompt's
out-of-reach list, and what a file of an older minor schema version lacks."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from priors import PriorsConfig, compute_priors, object_attributes, prompt_attributes, sph_order
from priors.workspace import WORKSPACE_HALF_EXTENT, in_workspace
from schemas.arrow import SCHEMA_VERSION, missing_since
from schemas.records import ObjectArrays, ObjectRecord
from vlm_clients.config import RenderConfig
from vlm_clients.prompt_text import build_prompt_text, prompt_version

EE_POSE = np.array([0.5, -0.4, 0.5, 0.0, 0.0, 0.0, 1.0])
FLAT = (0.0, 0.0, 0.0, 1.0)
CRACKER = (0.0717, 0.1636, 0.2138)  # large: criterion 1 when isolated


def scene(*boxes) -> ObjectArrays:
    centers, quats, extents = zip(*boxes, strict=True)
    return ObjectArrays(
        ids=np.arange(1, len(boxes) + 1, dtype=np.int32),
        centers=np.array(centers, dtype=np.float64),
        quats=np.array(quats, dtype=np.float64),
        extents=np.array(extents, dtype=np.float64),
    )


def pile_and_a_stray(stray_x: float) -> ObjectArrays:
    """A small stack of two boxes near the robot and a lone, large, flat cracker box."""
    return scene(
        ((0.1, -0.1, 0.05), FLAT, (0.2, 0.1, 0.1)),  # 1: under 2
        ((0.1, -0.1, 0.125), FLAT, (0.1, 0.1, 0.05)),  # 2: topmost, small, on 1
        ((stray_x, 0.2, CRACKER[2] / 2), FLAT, CRACKER),  # 3: isolated and large
    )


def test_workspace_membership():
    pts = np.array([[0.0, 0.0, 0.0], [0.35, -0.35, 0.1], [0.351, 0.0, 0.0], [0.0, 0.0, -0.03]])
    assert in_workspace(pts).tolist() == [True, True, False, False]


def test_sph_puts_an_unreachable_isolated_large_box_last():
    inside = compute_priors(pile_and_a_stray(-0.2), EE_POSE, PriorsConfig())
    assert inside.reachable.all() and inside.is_isolated[2]
    assert sph_order(pile_and_a_stray(-0.2), EE_POSE, PriorsConfig()).tolist()[0] == 3
    stray = pile_and_a_stray(-(WORKSPACE_HALF_EXTENT + 0.05))  # on the table, outside W
    r = compute_priors(stray, EE_POSE, PriorsConfig())
    assert r.reachable.tolist() == [True, True, False]
    assert r.is_isolated[2] and r.size_class[2] == "large"  # criterion 1 would pick it first
    assert sph_order(stray, EE_POSE, PriorsConfig()).tolist() == [2, 1, 3]
    assert [a.reachable for a in object_attributes(r)] == [True, True, False]


def test_a_pick_face_past_the_approach_limit_is_unreachable():
    tilted = tuple(Rotation.from_euler("x", 40.0, degrees=True).as_quat())  # face 40 deg
    objects = scene(
        ((0.0, 0.0, 0.1), tilted, (0.1, 0.1, 0.1)), ((0.2, 0.0, 0.05), FLAT, (0.1,) * 3)
    )
    assert compute_priors(objects, EE_POSE, PriorsConfig()).reachable.tolist() == [True, True]
    strict = PriorsConfig(reach_max_tilt_deg=30.0)
    assert compute_priors(objects, EE_POSE, strict).reachable.tolist() == [False, True]
    assert sph_order(objects, EE_POSE, strict).tolist()[-1] == 1


def test_the_prompt_lists_the_unreachable_ids():
    r = compute_priors(pile_and_a_stray(-0.42), EE_POSE, PriorsConfig())
    text = build_prompt_text(prompt_attributes(r), 704, 512)
    assert '"out_of_reach": [3]' in text
    assert '"reachable": false' in text and '"reachable": true' in text
    assert "<reachable>" in text
    # Annotations without the attribute (schema 2.0) give the prompt without the section.
    old = [{k: v for k, v in a.items() if k != "reachable"} for a in prompt_attributes(r)]
    old_text = build_prompt_text(old, 704, 512)
    assert "out_of_reach" not in old_text and "reachable" not in old_text
    assert len(prompt_version(RenderConfig())) == 12


def test_a_2_0_record_reads_with_reachable_unknown():
    obj = {
        "id": 1, "category": "sugar_box", "center_world": [0, 0, 0.05], "quat_world": [0, 0, 0, 1],
        "euler_world": [0, 0, 0], "extent": [0.1] * 3, "center_cam": [0, 0, 0.95],
        "bbox_2d": [0, 0, 1, 1], "visible_px": 1, "visibility": 1.0, "truncated": False,
        "fit_quality": None,
        "attributes": {
            "is_isolated": True, "is_local_highest": True, "size": "large", "box_area": "small",
            "rotation_degree": 0.0, "rotation_class": "small",
            "relative_position_to_robot": 0.5, "min_footprint_distance": 0.1, "z_max": 0.1,
        },
    }  # fmt: skip
    assert ObjectRecord.from_dict(obj).attributes.reachable is None
    assert SCHEMA_VERSION == "2.4"
    assert any("reachable" in line for line in missing_since("2.0"))
    assert [x for x in missing_since("2.1") if "fit_flags" in x] == []
    assert any("reachable" in line for line in missing_since("2.1"))
    assert missing_since(SCHEMA_VERSION) == [] and missing_since("1.0") == []


def test_the_new_priors_field_leaves_config_hashes_alone():
    from labelkit.config import HASH_IF_SET, config_hash
    from priors.config import HASH_IF_SET_METADATA

    assert dict(HASH_IF_SET) == HASH_IF_SET_METADATA
    assert config_hash(PriorsConfig()) == config_hash(PriorsConfig(reach_max_tilt_deg=60.0))
    assert config_hash(PriorsConfig()) != config_hash(PriorsConfig(reach_max_tilt_deg=45.0))


def test_the_card_counts_unreachable_objects_and_first_picks():
    from labelkit.card import CardStats, render_card
    from labelkit.card_stats import ReachCounts

    def obj(i, reachable):
        return {"id": i, "attributes": {"reachable": reachable}}

    hard = ReachCounts()
    hard.add_sample([obj(1, True), obj(2, False), obj(3, True)], [1, 3, 2])
    hard.add_sample([obj(1, False), obj(2, True)], [1, 2])
    hard.add_sample([obj(1, None), {"id": 2, "attributes": None}], [1, 2])  # schema 2.0
    assert (hard.objects, hard.unreachable, hard.first_picks, hard.first_unreachable) == (
        5, 2, 2, 1,
    )  # fmt: skip
    stats = CardStats(
        counts={"train/hard": 3}, objects_per_sample=[3, 2, 2], agreement=[1.0, 1.0, 1.0],
        category_counts={"box": 7}, labelers=["offline"], prompt_versions=["x"],
        schema_version=SCHEMA_VERSION, reach={"hard": hard, "easy": ReachCounts()},
    )  # fmt: skip
    card = render_card(stats, has_example=False)
    assert "## Reach" in card and "| hard | 5 | 2 (40.0%) | 2 | 1 (50.0%) |" in card
    assert card.index("| easy | 0 |") < card.index("| hard | 5 |")  # in difficulty order
    stats.reach = {}
    assert "## Reach" not in render_card(stats, has_example=False)


def test_info_says_what_a_2_0_folder_lacks():
    from labelkit.manifest import format_manifest

    old = format_manifest({"stage": "annotate", "schema_version": "2.0", "shards": {}}, "ann")
    assert "lacks" in old and "reachable" in old
    new = format_manifest({"stage": "annotate", "schema_version": SCHEMA_VERSION, "shards": {}})
    assert "lacks" not in new
