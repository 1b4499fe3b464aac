"""The perception-aware pick: aims at the plan's believed boxes, and a suction seal that
forms and holds only for physical reasons (``labelkit.picking.seal``)."""

from __future__ import annotations

import dataclasses
import math
import random

import numpy as np
import pytest

from generators.bullet import BulletClient
from generators.sim.config import SimConfig
from labelkit.closed_loop.config import LIVE_PICK
from labelkit.picking.attempt import attempt_pick
from labelkit.picking.config import PickConfig
from labelkit.picking.outcomes import MISSED, NO_SEAL, SEAL_LOST, SUCCESS
from labelkit.picking.suction import SuctionCup
from labelkit.picking.targets import Target
from labelkit.picking.world import BoxSpec, build_box_world

PARK = np.array([0.3, -0.3, 0.5])
SCENE = SimConfig(width=64, height=48, renderer="tiny")
PICK = PickConfig(lift_height=0.3)
LEVEL = (0.0, 0.0, 0.0, 1.0)


def _pick(specs, aim, pick: PickConfig = PICK, move=None):
    """Build, settle, optionally move object 1 by ``move`` (3,) m, attempt ``aim`` (an id,
    a ``Target``, or a callable of the world giving one)."""
    with BulletClient("tiny") as client:
        world = build_box_world(client, specs, SCENE)
        for _ in range(120):
            client.stepSimulation()
        target = aim(world) if callable(aim) else aim
        if move is not None:
            body = world.objects[1].body_id
            pos, quat = client.getBasePositionAndOrientation(body)
            client.resetBasePositionAndOrientation(body, list(np.add(pos, move)), quat)
        cup = SuctionCup(client, pick, PARK)
        return attempt_pick(world, cup, target, PARK, pick)


def _as_planned(world) -> Target:
    """Object 1 as a plan made now believes it."""
    center, quat = world.pose(1)
    return Target(center, quat, world.objects[1].extent, 1)


def _box(extent, mass=0.2, center=(0.0, 0.0)) -> BoxSpec:
    return BoxSpec(1, (center[0], center[1], extent[2] / 2.0), extent, LEVEL, mass=mass)


def test_a_pick_aimed_at_a_stale_pose_misses_an_object_that_moved_3_cm() -> None:
    specs = [_box((0.045, 0.09, 0.04))]
    stale = _pick(specs, _as_planned, move=(0.03, 0.0, 0.0))
    assert stale.outcome in (MISSED, NO_SEAL) and not stale.success
    assert stale.outcome == MISSED or stale.reason == "off_face"
    live = _pick(specs, _as_planned, dataclasses.replace(PICK, aim="live"), (0.03, 0.0, 0.0))
    assert live.outcome == SUCCESS  # the same plan, aimed at the truth, picks it


def test_a_cup_on_a_box_edge_does_not_seal() -> None:
    # The believed box is 4 cm off in x: the cup's centre lands 5 mm inside the edge, its
    # 13.5 mm sealing line hangs 8.5 mm over it.
    specs = [_box((0.09, 0.09, 0.04))]

    def off(world):
        t = _as_planned(world)
        return dataclasses.replace(t, center=t.center + [0.04, 0.0, 0.0])

    result = _pick(specs, off)
    assert (result.outcome, result.reason) == (NO_SEAL, "off_face")
    assert result.object == 1
    rigid = _pick(specs, off, dataclasses.replace(PICK, seal="rigid"))
    assert rigid.outcome == SUCCESS  # the earlier cup sealed on any contact


def test_a_face_narrower_than_the_cup_does_not_seal() -> None:
    # A 1.8 cm wide top face under the cup's 2.7 cm sealing line, aimed at its centre.
    result = _pick([_box((0.10, 0.018, 0.05), mass=0.1)], 1)
    assert (result.outcome, result.reason) == (NO_SEAL, "narrow_face")


def test_a_face_tilted_past_the_bellows_reach_does_not_seal() -> None:
    # The plan believes the box level; it is tilted 20 degrees about x, beyond the
    # atan(6 mm / 28.5 mm) = 11.9 degrees the bellows conform to.
    a = math.radians(20.0)
    tilt = (math.sin(a / 2.0), 0.0, 0.0, math.cos(a / 2.0))
    wedge = BoxSpec(2, (0.0, 0.0, 0.03), (0.25, 0.25, 0.02), tilt, mass=0.0, friction=1.0)
    normal = np.array([0.0, -math.sin(a), math.cos(a)])
    centre = np.array([0.0, 0.0, 0.03]) + normal * (0.01 + 0.02 + 0.0005)
    box = BoxSpec(1, tuple(centre), (0.12, 0.12, 0.04), tilt, mass=0.2, friction=1.0)

    def level(world):
        t = _as_planned(world)
        return dataclasses.replace(t, quat=np.array(LEVEL))

    result = _pick([box, wedge], level, dataclasses.replace(PICK, approach="vertical"))
    assert (result.outcome, result.reason) == (NO_SEAL, "tilted")
    along = _pick([box, wedge], _as_planned)  # along the true normal: it seals
    assert along.outcome == SUCCESS


def test_a_heavy_box_picked_far_off_its_centre_peels_and_at_its_centre_holds() -> None:
    # 0.5 kg, 24 x 10 cm top face. 9 cm off its centre of mass the weight's moment
    # (0.44 N m) exceeds what the lip balances, (20.7 N - 4.9 N) x 15 mm = 0.24 N m.
    specs = [_box((0.24, 0.10, 0.05), mass=0.5)]

    def off(world):
        t = _as_planned(world)
        return dataclasses.replace(t, center=t.center + [0.09, 0.0, 0.0])

    peeled = _pick(specs, off)
    assert (peeled.outcome, peeled.reason) == (SEAL_LOST, "moment")
    assert _pick(specs, _as_planned).outcome == SUCCESS


def test_a_load_beyond_the_vacuum_force_pulls_off() -> None:
    # 2.5 kg hanging from a 20.7 N cup: 24.5 N of weight.
    result = _pick([_box((0.12, 0.12, 0.05), mass=2.5)], _as_planned)
    assert (result.outcome, result.reason) == (SEAL_LOST, "pull")


def test_a_false_positive_detection_is_attempted_and_ends_missed() -> None:
    specs = [_box((0.09, 0.09, 0.04), center=(0.15, 0.0))]
    ghost = Target(np.array([-0.1, 0.1, 0.02]), np.array(LEVEL), np.array([0.08, 0.08, 0.04]))
    result = _pick(specs, ghost)
    assert result.outcome == MISSED and result.target is None and result.object is None
    assert result.steps > 1  # the robot moved: an executed attempt


def test_a_detection_is_named_after_the_attempt_by_what_the_cup_sealed_on() -> None:
    specs = [_box((0.09, 0.09, 0.04), center=(0.15, 0.0))]

    def detection(world):
        t = _as_planned(world)
        return dataclasses.replace(t, object_id=None, center=t.center + [0.01, 0.0, 0.0])

    result = _pick(specs, detection)
    assert result.outcome == SUCCESS and result.target is None and result.object == 1


def test_the_pick_draws_no_random_numbers(monkeypatch) -> None:
    def refuse(*args, **kwargs):
        raise AssertionError("the pick drew a random number")

    specs = [_box((0.24, 0.10, 0.05), mass=0.5)]
    with BulletClient("tiny") as client:
        world = build_box_world(client, specs, SCENE)
        for _ in range(60):
            client.stepSimulation()
        target = _as_planned(world)
        cup = SuctionCup(client, PICK, PARK)
        for name in ("default_rng", "random", "rand", "randn", "uniform", "normal"):
            monkeypatch.setattr(np.random, name, refuse)
        monkeypatch.setattr(random, "random", refuse)
        assert attempt_pick(world, cup, target, PARK, PICK).outcome == SUCCESS


@pytest.mark.parametrize("field", ["suction_force", "rim_compliance"])
def test_seal_parameters_are_validated(field) -> None:
    with pytest.raises(ValueError, match=field):
        PickConfig(**{field: -1.0})
    with pytest.raises(ValueError, match="aim"):
        PickConfig(aim="nowhere")


def test_live_pick_settings_restore_the_earlier_cup() -> None:
    cfg = PickConfig(**LIVE_PICK)
    assert (cfg.aim, cfg.seal, cfg.lift_accel) == ("live", "rigid", 0.0)


def _slab(deg: float):
    """A 12 x 12 cm box resting on a static wedge tilted ``deg`` about x, and a plan
    that believes it level."""
    a = math.radians(deg)
    tilt = (math.sin(a / 2.0), 0.0, 0.0, math.cos(a / 2.0))
    wedge = BoxSpec(2, (0.0, 0.0, 0.03), (0.25, 0.25, 0.02), tilt, mass=0.0, friction=1.0)
    normal = np.array([0.0, -math.sin(a), math.cos(a)])
    centre = np.array([0.0, 0.0, 0.03]) + normal * (0.01 + 0.02 + 0.0005)
    box = BoxSpec(1, tuple(centre), (0.12, 0.12, 0.04), tilt, mass=0.2, friction=1.0)

    def level(world):
        return dataclasses.replace(_as_planned(world), quat=np.array(LEVEL))

    return [box, wedge], level


def test_the_documented_tilt_tolerance_is_the_measured_one() -> None:
    # The default cup (SPB1 30: 15 mm lip, 13.5 mm sealing line, 6 mm stroke) seals up to
    # atan(6 / 28.5) = 11.9 degrees: 11.5 seals, 12.5 does not.
    cup = PICK.cups()[0]
    assert cup.name == "SPB1-30" and 11.5 < cup.tilt_tolerance_deg() < 12.5
    vertical = dataclasses.replace(PICK, approach="vertical")
    assert _pick(*_slab(11.5), vertical).outcome == SUCCESS
    result = _pick(*_slab(12.5), vertical)
    assert (result.outcome, result.reason) == (NO_SEAL, "tilted")


def test_a_cup_too_large_for_a_narrow_face_is_not_chosen() -> None:
    # A 4 cm wide top face: the SPB1 50's 45 mm sealing line overhangs it, the SPB1 20's
    # 18 mm line fits.
    specs = [_box((0.12, 0.04, 0.04), mass=0.1)]
    tool = dataclasses.replace(PICK, tool=["SPB1-50", "SPB1-20"])
    result = _pick(specs, _as_planned, tool)
    assert result.outcome == SUCCESS and result.cup == "SPB1-20"
    alone = _pick(specs, _as_planned, dataclasses.replace(PICK, tool=["SPB1-50"]))
    assert (alone.outcome, alone.reason, alone.cup) == (NO_SEAL, "narrow_face", "SPB1-50")


def test_a_heavy_object_gets_the_larger_cup_and_holds() -> None:
    # 2.5 kg: 24.5 N of weight pulls the SPB1 30 (20.7 N) off; the SPB1 50 (57.6 N)
    # holds it with the safety factor, 1.5 x 2.5 x (9.81 + 1.2) = 41.3 N.
    specs = [_box((0.12, 0.12, 0.05), mass=2.5)]
    tool = dataclasses.replace(PICK, tool=["SPB1-30", "SPB1-50"])
    result = _pick(specs, _as_planned, tool)
    assert result.outcome == SUCCESS and result.cup == "SPB1-50"


def test_the_cup_choice_weighs_the_known_mass(tmp_path) -> None:
    from labelkit.picking.tool import choose_cup

    # A user's wide but weak cup (a 40 mm lip at a tenth of the SPB1 40's area).
    path = tmp_path / "mine.toml"
    path.write_text(
        '[[cups]]\nname = "WEAK-40"\nlip_diameter_mm = 40.0\neffective_area_cm2 = 0.6\n'
        '[cups.sources]\nlip_diameter_mm = "estimated: measured with a ruler"\n'
        'effective_area_cm2 = "estimated: a pull test"\n'
    )
    tool = PickConfig(tool=["SPB1-30", "WEAK-40"], catalogue=str(path))
    wide = (0.10, 0.10)
    assert choose_cup(tool, wide, None, 1.2).cup.name == "WEAK-40"  # no mass: the largest
    assert choose_cup(tool, wide, 0.1, 1.2).cup.name == "WEAK-40"  # it holds 100 g
    heavy = choose_cup(tool, wide, 1.0, 1.2)
    assert heavy.cup.name == "SPB1-30" and heavy.holds is True
    narrow = choose_cup(tool, (0.02, 0.1), None, 1.2)  # nothing fits: the smallest
    assert narrow.cup.name == "SPB1-30" and not narrow.fits


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ('[[cups]]\nname = "NO-FORCE"\nlip_diameter_mm = 30.0\n'
         '[cups.sources]\nlip_diameter_mm = "a datasheet"\n', "force_n"),
        ('[[cups]]\nname = "NO-LIP"\nforce_n = 20.0\nvacuum_kpa = 60.0\n'
         '[cups.sources]\nforce_n = "a datasheet"\nvacuum_kpa = "a datasheet"\n',
         "lip_diameter_mm"),
        ('[[cups]]\nname = "NO-SOURCE"\nlip_diameter_mm = 30.0\neffective_area_cm2 = 3.0\n'
         '[cups.sources]\nlip_diameter_mm = "a datasheet"\n', "sources.effective_area_cm2"),
    ],
)  # fmt: skip
def test_the_catalogue_refuses_a_cup_without_a_force_or_a_lip(tmp_path, text, field) -> None:
    from labelkit.picking.catalogue import CatalogueError, read_catalogue

    path = tmp_path / "cups.toml"
    path.write_text(text)
    with pytest.raises(CatalogueError) as err:
        read_catalogue(path)
    message = str(err.value)
    name = text.split('"')[1]
    assert "\n" not in message and str(path) in message and name in message and field in message
    with pytest.raises(ValueError, match=field):
        PickConfig(tool=[name], catalogue=str(path))


def test_the_built_in_catalogue_cites_every_figure() -> None:
    from labelkit.picking.catalogue import builtin_catalogue

    cups = builtin_catalogue()
    assert {"SPB1-10", "SPB1-30", "SPB1-50"} <= set(cups)
    lips = sorted(2e3 * c.lip_radius for c in cups.values())
    assert lips[0] <= 10.0 and lips[-1] >= 50.0 and len(lips) >= 4
    assert cups["SPB1-30"].force(60e3) == pytest.approx(20.7)
    for cup in cups.values():
        sources = dict(cup.sources)
        assert {"lip_diameter_mm", "force_n", "stroke_mm", "seal_diameter_mm"} <= set(sources)
        assert all(s.startswith(("Schmalz", "estimated")) for s in sources.values())


def test_old_seal_fields_override_the_single_cup() -> None:
    old = PickConfig(suction_force=20.7, seal_radius=0.0105, rim_compliance=0.006)
    cup = old.cups()[0]
    assert (cup.seal_radius, cup.stroke) == (0.0105, 0.006)
    assert cup.force(old.vacuum_pa) == pytest.approx(20.7)
    with pytest.raises(ValueError, match="seal_radius"):
        PickConfig(tool=["SPB1-20", "SPB1-30"], seal_radius=0.009)


def _bottle_world(client):
    """The tray set's laundry bottle standing on the table (object 1)."""
    from generators.sim.object_sets import load_object_set
    from generators.sim.scene import ShapeLibrary, add_object
    from labelkit.picking.world import EvalObject, EvalWorld, add_table, configure_physics

    spec = next(s for s in load_object_set("generalisation") if s.category == "laundry_bottle")
    configure_physics(client, SCENE)
    table = add_table(client)
    body = add_object(client, ShapeLibrary(client, [spec], visuals=False), spec,
                      (0.0, 0.0, spec.extent[2] / 2.0 + 1e-3), LEVEL)  # fmt: skip
    obj = EvalObject(body, 1, spec.category, np.asarray(spec.extent, dtype=np.float64), spec.mass)
    return EvalWorld(client, table, [obj])


@pytest.mark.parametrize("point", ["face_centre", "best_seal"])
def test_best_seal_on_a_standing_bottle_aims_at_a_flat_patch_and_seals(point) -> None:
    # The bottle's box top lies 3 cm above its shoulder, the cap off to one side: its
    # centre is over no flat surface the cup can reach; best_seal finds the shoulder.
    # 1.5 kg needs 1.5 x 1.5 x 11 = 24.8 N: the tool's SPB1 50 is chosen.
    pick = dataclasses.replace(PICK, point=point, tool=["SPB1-30", "SPB1-50"])
    with BulletClient("tiny") as client:
        world = _bottle_world(client)
        for _ in range(120):
            client.stepSimulation()
        target = _as_planned(world)
        top = target.center[2] + target.extent[2] / 2.0
        cup = SuctionCup(client, pick, PARK)
        result = attempt_pick(world, cup, target, PARK, pick)
    if point == "face_centre":
        assert not result.success
        return
    assert result.outcome == SUCCESS and result.cup == "SPB1-50"
    assert result.pick_point[2] < top - 0.02  # on the shoulder, below the box's top
