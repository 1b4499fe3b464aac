"""``best_seal`` for a detection (``labelkit.picking.sensed_contact``): the contact point
chosen on the depth image, and its place in the attempt and the closed loop.

Hand-placed boxes are rendered (TinyRenderer, 352 x 256, 4 mm a pixel at a 6 cm box's
top) without stepping the simulation. TinyRenderer rasterises half a pixel off the
intrinsics (+0.5 in u, -0.5 in v; EGL does not), so the sensed middle of a face is
2 mm off here.
"""

from __future__ import annotations

import json

import numpy as np

from generators.bullet import BulletClient
from generators.sim.config import SimConfig
from labelkit.closed_loop.config import EvalConfig
from labelkit.closed_loop.observation import observe
from labelkit.closed_loop.report import display_name
from labelkit.closed_loop.scenes import BoxScenes
from labelkit.evaluation import run_eval
from labelkit.picking.attempt import attempt_pick
from labelkit.picking.config import PickConfig, SimSettings
from labelkit.picking.outcomes import SUCCESS
from labelkit.picking.sensed_contact import sensed_aim
from labelkit.picking.suction import SuctionCup
from labelkit.picking.surface import SurfaceView
from labelkit.picking.targets import Target
from labelkit.picking.world import BoxSpec, build_box_world
from priors.workspace import ee_start_pose

SCENE = SimConfig(width=352, height=256, renderer="tiny")
PICK = PickConfig(point="best_seal")
CUP = PICK.cups()[0]  # SPB1 30: a 27 mm sealing line, 30 mm lip
LEVEL = np.array([0.0, 0.0, 0.0, 1.0])


def _observe(world):
    ee = ee_start_pose(SCENE.width, SCENE.height, SCENE.fov_y_deg)
    return observe(world, "easy-e0", 0, ee, (SCENE.width, SCENE.height), SCENE.fov_y_deg,
                   with_image=True, privileged=True)  # fmt: skip


def _view(obs, body: int | None) -> SurfaceView:
    mask = None if body is None else obs.frame.instances == body
    return SurfaceView(obs.frame.depth, obs.intrinsics, obs.cam_to_world, mask)


def _detection(center, extent, obs=None, instance: int = 0) -> Target:
    instances = None if obs is None else obs.frame.instances
    return Target(np.asarray(center, float), LEVEL, np.asarray(extent, float),
                  instances=instances, instance=instance)  # fmt: skip


NARROW = BoxSpec(1, (0.0, 0.0, 0.03), (0.034, 0.10, 0.06))
"""A box on its 34 mm side: the 27 mm line has 3.5 mm to spare each side."""


def test_a_detection_6_mm_off_a_narrow_face_is_aimed_back_onto_it_and_seals() -> None:
    believed = (0.006, 0.0, 0.03)  # the line would overhang the real face by 2.5 mm
    with BulletClient("tiny") as client:
        world = build_box_world(client, [NARROW], SCENE)
        obs = _observe(world)
        target = _detection(believed, NARROW.extent, obs, instance=1)
        contact = sensed_aim(_view(obs, 1), target, CUP, PICK)
        assert contact is not None and contact.passing > 0
        spare = NARROW.extent[0] / 2 - CUP.seal_radius  # 3.5 mm
        assert abs(contact.point[0]) <= spare  # the whole line on the real face
        assert abs(contact.point[2] - 0.06) < 0.002  # on the sensed top
        assert contact.clearance > 0.001
        cup = SuctionCup(client, PICK, np.array([0.0, 0.0, 0.6]))
        centred = attempt_pick(world, cup, target, np.array([0.0, 0.0, 0.6]),
                               PickConfig(), _view(obs, 1))  # fmt: skip
        assert centred.outcome != SUCCESS  # the face centre's line overhangs the edge
    with BulletClient("tiny") as client:
        world = build_box_world(client, [NARROW], SCENE)
        obs = _observe(world)
        target = _detection(believed, NARROW.extent, obs, instance=1)
        cup = SuctionCup(client, PICK, np.array([0.0, 0.0, 0.6]))
        result = attempt_pick(world, cup, target, np.array([0.0, 0.0, 0.6]), PICK,
                              _view(obs, 1))  # fmt: skip
        assert result.outcome == SUCCESS
        assert abs(result.pick_point[0]) <= NARROW.extent[0] / 2 - CUP.seal_radius


def test_a_taller_neighbour_under_the_lip_is_kept_out_of_the_cups_way() -> None:
    low = BoxSpec(1, (0.0, 0.0, 0.02), (0.08, 0.08, 0.04))
    tall = BoxSpec(2, (0.06, 0.0, 0.04), (0.04, 0.08, 0.08))  # touches low's +x side
    with BulletClient("tiny") as client:
        obs = _observe(build_box_world(client, [low, tall], SCENE))
    for body in (1, None):  # with the mask and by depth alone
        target = _detection((0.02, 0.0, 0.02), low.extent, obs, 1 if body else 0)
        contact = sensed_aim(_view(obs, body), target, CUP, PICK)
        assert contact is not None
        # the lip (15 mm) stays clear of the tall box's side at x = 0.04
        assert contact.point[0] <= 0.04 - CUP.lip_radius + 0.0015
        assert abs(contact.point[2] - 0.04) < 0.002


def test_a_face_narrower_than_the_line_or_unseen_gives_no_contact_point() -> None:
    pen = BoxSpec(1, (0.0, 0.0, 0.01), (0.02, 0.10, 0.02))  # 20 mm against a 27 mm line
    with BulletClient("tiny") as client:
        obs = _observe(build_box_world(client, [pen], SCENE))
    assert (
        sensed_aim(_view(obs, 1), _detection((0, 0, 0.01), pen.extent, obs, 1), CUP, PICK) is None
    )
    blind = SurfaceView(np.zeros_like(obs.frame.depth), obs.intrinsics, obs.cam_to_world)
    assert sensed_aim(blind, _detection((0, 0, 0.01), (0.06, 0.1, 0.02)), CUP, PICK) is None


def test_without_a_mask_the_face_sensed_about_the_believed_centre_holds_the_line() -> None:
    box = BoxSpec(1, (0.0, 0.0, 0.02), (0.10, 0.10, 0.04))
    with BulletClient("tiny") as client:
        obs = _observe(build_box_world(client, [box], SCENE))
    believed = _detection((0.03, 0.0, 0.02), (0.04, 0.04, 0.04))  # a small box's belief
    contact = sensed_aim(_view(obs, None), believed, CUP, PICK)
    assert contact is not None
    x, y = contact.point[:2]
    assert 0.01 <= x <= 0.05 - CUP.seal_radius + 0.0021  # near the belief, the line on the face
    assert abs(y) <= 0.02
    again = sensed_aim(_view(obs, None), believed, CUP, PICK)
    assert np.array_equal(contact.point, again.point)  # deterministic


def test_without_a_mask_a_belief_12_mm_off_a_narrow_face_is_aimed_onto_it() -> None:
    low = BoxSpec(2, (0.05, 0.0, 0.015), (0.06, 0.10, 0.03))  # a lower neighbour, touching
    with BulletClient("tiny") as client:
        obs = _observe(build_box_world(client, [NARROW, low], SCENE))
    believed = _detection((0.012, 0.0, 0.03), NARROW.extent)  # its line half off the face
    contact = sensed_aim(_view(obs, None), believed, CUP, PICK)
    assert contact is not None
    assert abs(contact.point[0]) <= NARROW.extent[0] / 2 - CUP.seal_radius
    assert abs(contact.point[2] - 0.06) < 0.002


def test_a_fit_policy_under_best_seal_aims_at_sensed_points_in_the_closed_loop(tmp_path) -> None:
    specs = [NARROW, BoxSpec(2, (0.12, 0.05, 0.025), (0.07, 0.05, 0.05))]
    cfg = EvalConfig(
        policies=["fit:sph"],
        difficulties=["easy"],
        episodes=1,
        scene=SCENE,
        pick=PickConfig(lift_height=0.15, lift_above_pile=0.05, point="best_seal"),
        sim=SimSettings(settle_min_steps=60),
        progress=False,
    )
    report = run_eval(cfg, tmp_path, scenes=BoxScenes({"easy": [specs]}, cfg.scene))
    assert [r.framework for r in report.rows] == ["Fit+SPH, best-seal contact"]
    assert "contact point: best_seal" in (tmp_path / "results.md").read_text()
    log = next((tmp_path / "episodes").rglob("*.jsonl"))
    attempts = [json.loads(line) for line in log.read_text().splitlines()]
    attempts = [r for r in attempts if r["event"] == "attempt"]
    assert attempts
    believed = np.array([r["believed_point"] for r in attempts])
    aimed = np.array([r["pick_point"] for r in attempts])
    assert np.any(np.linalg.norm(aimed - believed, axis=1) > 1e-4)  # not the face centre
    assert sum(r["outcome"] == SUCCESS for r in attempts) == 2


def test_a_best_seal_row_is_named_so_never_as_the_papers_face_centre_row() -> None:
    assert display_name("fit:sph", False, "none", "best_seal") == "Fit+SPH, best-seal contact"
    assert (display_name("fit:sph", False, "surface", "best_seal")
            == "Fit+SPH, surface pick, best-seal contact")  # fmt: skip
    assert display_name("sph", True, "surface", "best_seal") == "GT+SPH, best-seal contact"
    assert display_name("sph", True, "none", "face_centre") == "GT+SPH"
