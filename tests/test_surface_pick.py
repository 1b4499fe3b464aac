"""The surface pick (``labelkit.picking.surface``, ``PickConfig.refine``): the aim read
from the depth image, its fallbacks, the policies it applies to and its rows.

The geometry tests render hand-placed boxes (TinyRenderer, 352 x 256, about 2.6 mm a
pixel on the table) without stepping the simulation, so a box can be tilted in the air.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from generators.bullet import BulletClient
from generators.sim.config import SimConfig
from labelkit.cli import main
from labelkit.closed_loop.config import EvalConfig
from labelkit.closed_loop.observation import observe
from labelkit.closed_loop.policies import make_policy, refine_mode
from labelkit.closed_loop.report import display_name, policy_group
from labelkit.closed_loop.scenes import BoxScenes
from labelkit.evaluation import run_eval
from labelkit.picking.approach import pick_face
from labelkit.picking.config import PickConfig, SimSettings
from labelkit.picking.surface import (
    BELIEVED,
    MIN_POINTS,
    SURFACE,
    SurfaceView,
    refine_face,
    split_refine,
)
from labelkit.picking.world import BoxSpec, build_box_world
from priors.rotations import quat_to_matrix
from priors.workspace import ee_start_pose
from tests.fixtures import one_line_error

SCENE = SimConfig(width=352, height=256, renderer="tiny")
SEAL_RADIUS = PickConfig().cups()[0].seal_radius  # the default cup's sealing line
REACH = PickConfig().max_approach_tilt_deg


def _quat_x(deg: float) -> np.ndarray:
    """(4,) xyzw: a rotation of ``deg`` degrees about world x."""
    h = math.radians(deg) / 2.0
    return np.array([math.sin(h), 0.0, 0.0, math.cos(h)])


def _observe(specs: list[BoxSpec]):
    """The first observation of the boxes as placed (no simulation step)."""
    with BulletClient("tiny") as client:
        world = build_box_world(client, specs, SCENE)
        ee = ee_start_pose(SCENE.width, SCENE.height, SCENE.fov_y_deg)
        return observe(world, "easy-e0", 0, ee, (SCENE.width, SCENE.height), SCENE.fov_y_deg,
                       with_image=True, privileged=True)  # fmt: skip


def _view(obs, mask=None) -> SurfaceView:
    return SurfaceView(obs.frame.depth, obs.intrinsics, obs.cam_to_world, mask)


def _top(center, quat, extent) -> tuple[np.ndarray, np.ndarray]:
    return pick_face(np.asarray(center), np.asarray(quat), np.asarray(extent))


@pytest.mark.parametrize(("true_tilt", "believed_tilt"), [(0.0, 20.0), (30.0, 10.0)])
def test_a_believed_box_2_cm_off_and_20_degrees_wrong_is_refined_onto_the_true_face(
    true_tilt, believed_tilt
) -> None:
    extent = (0.10, 0.10, 0.04)
    center, quat = np.array([0.05, 0.02, 0.12]), _quat_x(true_tilt)
    obs = _observe([BoxSpec(1, tuple(center), extent, tuple(quat))])
    true_point, true_normal = _top(center, quat, extent)
    believed_center = center + np.array([0.02, 0.0, 0.0])
    believed_point, believed_normal = _top(believed_center, _quat_x(believed_tilt), extent)
    mask = obs.frame.instances == 1
    for view in (_view(obs, mask), _view(obs)):  # with the mask and by depth continuity
        aim = refine_face(view, believed_point, believed_normal, SEAL_RADIUS, REACH)
        assert aim.source == SURFACE and aim.points >= MIN_POINTS
        off_plane = abs(float(np.dot(aim.point - true_point, true_normal)))
        turn = math.degrees(math.acos(min(1.0, float(np.dot(aim.normal, true_normal)))))
        assert off_plane < 0.003 and turn < 3.0
        # the point stays on the face, about the believed centre's pixel (2 cm aside)
        rot = quat_to_matrix(quat)
        local = rot.T @ (aim.point - true_point)
        assert abs(local[0]) < extent[0] / 2 and abs(local[1]) < extent[1] / 2
        assert aim.turn_deg > 15.0 and aim.shift_cm > 0.0
        record = aim.to_json()
        assert record["refine_source"] == SURFACE
        assert record["refine_turn_deg"] == pytest.approx(aim.turn_deg)


def test_a_window_on_an_edge_with_a_mask_keeps_to_the_targets_pixels() -> None:
    low = BoxSpec(1, (0.0, 0.0, 0.02), (0.06, 0.08, 0.04))
    high = BoxSpec(2, (0.06, 0.0, 0.03), (0.06, 0.08, 0.06))  # touches low's +x side
    obs = _observe([low, high])
    point = np.array([0.027, 0.0, 0.04])  # 3 mm inside low's edge
    normal = np.array([0.0, 0.0, 1.0])
    k = obs.intrinsics
    col = int(k[0, 2] + point[0] * k[0, 0] / (obs.cam_to_world[2, 3] - point[2]))
    row = int(k[1, 2])
    window = obs.frame.instances[row - 3 : row + 4, col - 3 : col + 4]
    assert {1, 2} <= set(np.unique(window).tolist())  # the ring's window straddles the edge
    mask = obs.frame.instances == 1
    aim = refine_face(_view(obs, mask), point, normal, SEAL_RADIUS, REACH)
    assert aim.source == SURFACE
    assert abs(aim.point[2] - 0.04) < 0.002
    assert math.degrees(math.acos(min(1.0, aim.normal[2]))) < 2.0
    assert aim.points <= int(window[mask[row - 3 : row + 4, col - 3 : col + 4]].size)


def test_too_few_valid_points_fall_back_to_the_believed_face() -> None:
    obs = _observe([BoxSpec(1, (0.0, 0.0, 0.02), (0.06, 0.08, 0.04))])
    point, normal = np.array([0.0, 0.0, 0.04]), np.array([0.0, 0.0, 1.0])
    nothing = np.zeros_like(obs.frame.instances, dtype=bool)
    aim = refine_face(_view(obs, nothing), point, normal, SEAL_RADIUS, REACH)
    assert aim.source == BELIEVED and "depths at the face centre" in aim.reason
    assert np.array_equal(aim.point, point) and aim.shift_cm == 0.0 and aim.turn_deg == 0.0
    sliver = np.zeros_like(nothing)  # a 2 x 2 mask: a centre, too few for a plane
    h, w = sliver.shape
    sliver[h // 2 - 1 : h // 2 + 1, w // 2 - 1 : w // 2 + 1] = True
    aim = refine_face(_view(obs, sliver), point, normal, SEAL_RADIUS, REACH)
    assert aim.source == BELIEVED and "points in the ring's window" in aim.reason
    aim = refine_face(_view(obs), np.array([5.0, 0.0, 0.04]), normal, SEAL_RADIUS, REACH)
    assert aim.source == BELIEVED and aim.reason == "outside the image"


def test_the_refine_suffix_names_its_own_row_and_privileged_policies_ignore_refine() -> None:
    assert split_refine("fit:sph+surface") == ("fit:sph", "surface")
    assert split_refine("fit:sph+none") == ("fit:sph", "none")
    assert split_refine("model:runs/a+b.pt") == ("model:runs/a+b.pt", None)
    surface = EvalConfig(pick=PickConfig(refine="surface"), progress=False)
    sph = make_policy("sph", surface)
    assert refine_mode(sph, surface) == "none"  # privileged: the setting is ignored
    with pytest.raises(ValueError, match="image policies"):
        make_policy("sph+surface", surface)
    with pytest.raises(ValueError, match="refine"):
        PickConfig(refine="cloud")
    fit = make_policy("fit:sph+none", surface)
    assert fit.name == "fit:sph+none" and refine_mode(fit, surface) == "none"
    assert refine_mode(make_policy("fit:sph", surface), surface) == "surface"
    assert refine_mode(make_policy("fit:sph", EvalConfig()), EvalConfig()) == "none"
    assert display_name("fit:sph", False) == "Fit+SPH"
    assert display_name("fit:sph+surface", False) == "Fit+SPH, surface pick"
    assert display_name("fit:sph", False, "surface") == "Fit+SPH, surface pick"
    assert display_name("fit:sph+none", False, "surface") == "Fit+SPH"
    assert display_name("sph", True, "surface") == "GT+SPH"
    assert policy_group("fit:sph+surface", False) == policy_group("fit:sph", False)


def test_a_fit_sph_run_holds_both_rows_and_logs_the_refined_aim(tmp_path) -> None:
    specs = [
        BoxSpec(1, (0.0, 0.0, 0.02), (0.06, 0.08, 0.04)),
        BoxSpec(2, (0.12, 0.05, 0.025), (0.07, 0.05, 0.05)),
    ]
    cfg = EvalConfig(
        policies=["sph", "fit:sph", "fit:sph+surface"],
        difficulties=["easy"],
        episodes=1,
        scene=SCENE,
        pick=PickConfig(lift_height=0.15, lift_above_pile=0.05),
        sim=SimSettings(settle_min_steps=60),
        progress=False,
    )
    report = run_eval(cfg, tmp_path, scenes=BoxScenes({"easy": [specs]}, cfg.scene))
    names = [r.framework for r in report.rows]
    assert names == ["GT+SPH", "Fit+SPH", "Fit+SPH, surface pick"]
    assert "Fit+SPH, surface pick" in (tmp_path / "results.md").read_text()
    logs = {p.parent.parent.name: p for p in (tmp_path / "episodes").rglob("*.jsonl")}
    records = {k: [json.loads(line) for line in p.read_text().splitlines()]
               for k, p in logs.items()}  # fmt: skip
    surface = [r for r in records["fit_sph_surface"] if r["event"] == "attempt"]
    plain = [r for r in records["fit_sph"] if r["event"] == "attempt"]
    gt = [r for r in records["sph"] if r["event"] == "attempt"]
    assert surface and plain and gt
    assert all(r["refine_source"] == SURFACE for r in surface)
    assert all(r["refine_turn_deg"] is not None and r["refine_shift_cm"] is not None
               for r in surface)  # fmt: skip
    assert all(r["refine_source"] == BELIEVED and r["refine_shift_cm"] == 0.0 for r in plain)
    assert all("refine_source" not in r for r in gt)  # privileged: unchanged records
    assert records["fit_sph_surface"][0]["refine"] == "surface"
    assert records["fit_sph"][0]["refine"] == "none"
    assert report.rows[2].values["sr"].mean > 0.0


def test_labelkit_eval_refuses_a_refine_suffix_on_a_privileged_policy(tmp_path, capsys) -> None:
    out = tmp_path / "e"
    assert main(["eval", "--policy", "sph+surface", "--episodes", "1", "--out", str(out)]) == 2
    one_line_error(capsys, "--policy sph+surface: the +surface suffix is for image policies")
    assert main(["eval", "--set", "pick.refine=cloud", "--out", str(out)]) == 2
    one_line_error(capsys, "pick.refine must be one of ('none', 'surface')")
    assert not out.exists()
