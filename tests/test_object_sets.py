"""Object sets as data: new shapes' boxes, scale factors, the tray, user categories."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from generators.bullet import BulletClient
from generators.sim.config import OBJECT_SET_HASH_METADATA, SimConfig
from generators.sim.generate import generate_scene_samples
from generators.sim.object_sets import load_object_set, object_set_hash_key
from generators.sim.scene import ShapeLibrary, add_object, build_scene
from generators.sim.static import add_static_scene
from labelkit.closed_loop.scenes import GeneratedScenes
from labelkit.config import HASH_AS, config_hash
from labelkit.ordermind.train import train
from labelkit.ordermind.train_config import DataConfig, TrainConfig
from labelkit.picking.config import SimSettings
from schemas.records import ObjectRecord
from tests.fixtures import TINY, labelkit, one_line_error

CAPSULE = {"name": "vial", "shape": "capsule", "size": [0.02, 0.09], "mass": 0.03}


def _ray_extent(client: BulletClient, body: int, axis: int, reach: float = 0.5) -> float:
    """Full length (m) of the body along world ``axis``: extreme hits of a grid of rays cast
    from both sides, parallel to that axis."""
    others = [a for a in range(3) if a != axis]
    grid = np.linspace(-0.15, 0.15, 61)
    starts, ends = [], []
    for u in grid:
        for v in grid:
            for sign in (1.0, -1.0):
                p = np.zeros(3)
                p[others[0]], p[others[1]], p[axis] = u, v, sign * reach
                starts.append(p.tolist())
                q = p.copy()
                q[axis] = 0.0
                ends.append(q.tolist())
    hits = client.rayTestBatch(starts, ends)
    coords = [h[3][axis] for h in hits if h[0] == body]
    return max(coords) - min(coords)


@pytest.mark.parametrize(
    "category", ["laundry_bottle", "correction_pen", "conditioner_bottle", "vial"]
)
def test_new_shapes_box_matches_their_collision_geometry(category):
    specs = load_object_set("generalisation") + load_object_set("inline", objects=[CAPSULE])
    spec = next(s for s in specs if s.category == category)
    with BulletClient("tiny") as c:
        body = add_object(c, ShapeLibrary(c, [spec], visuals=False), spec, (0, 0, 0), (0, 0, 0, 1))
        measured = [_ray_extent(c, body, a) for a in range(3)]
    np.testing.assert_allclose(measured, spec.extent, atol=2e-3)


def test_pen_is_narrower_than_the_suction_seal():
    from labelkit.picking.config import PickConfig

    pen = next(s for s in load_object_set("generalisation") if s.category == "correction_pen")
    assert 1.2 * pen.extent[0] < 2.0 * PickConfig().cups()[0].seal_radius  # at any scale


def _tray_cfg(**kw) -> SimConfig:
    base = dict(
        object_set="generalisation",
        support="tray",
        width=64,
        height=48,
        fov_y_deg=80.0,
        renderer="tiny",
        difficulty_objects={"easy": 6},
        states_per_scene=1,
        workspace_fill_rounds=0,
    )
    return SimConfig(**{**base, **kw})


@pytest.mark.parametrize("seed", range(6))
def test_the_trays_walls_hold_a_dropped_pile(seed):
    # 10 primitives in a 0.40 m tray: the drop area holds three or four bounding spheres
    # side by side, so a wave of 10 used to stack into a tower up to 1.3 m high whose
    # top boxes bounced over the 15 cm walls (seeds 0 and 5 each lost one).
    cfg = SimConfig(object_set="primitives", support="tray", tray_inner_size=0.40,
                    tray_wall_height=0.15, width=64, height=48, fov_y_deg=80.0,
                    renderer="tiny", difficulty_objects={"easy": 10}, refill_rounds=0)  # fmt: skip
    with BulletClient("tiny") as c:
        scene = build_scene(c, cfg, 10, np.random.default_rng(seed))
        centres, _ = scene.poses()
        tops = [c.getAABB(o.body_id)[1][2] for o in scene.objects]
    assert scene.fallen == [] and len(scene.objects) == 10
    assert np.abs(centres[:, :2]).max() < 0.5 * cfg.tray_inner_size
    assert max(tops) < 0.6  # the pile, not a tower


def test_editing_a_set_file_changes_the_config_and_scene_keys(tmp_path):
    path = tmp_path / "mine.toml"
    brick = '[[categories]]\nname = "brick"\nshape = "box"\nsize = [0.1, 0.05, 0.04]\n'
    path.write_text(brick + "mass = 0.2\n")
    cfg = SimConfig(object_set=str(path), difficulty_objects={"easy": 2})

    def keys():
        return config_hash(cfg), GeneratedScenes(cfg, base_seed=1)._key("easy", 0)

    before = keys()
    path.write_text("# a comment and a blank line change nothing\n\n" + brick + "mass = 0.2\n")
    assert keys() == before
    path.write_text(brick + "mass = 0.3\n")
    assert keys()[0] != before[0] and keys()[1] != before[1]


def test_registered_sets_hash_as_their_names():
    assert dict.fromkeys(OBJECT_SET_HASH_METADATA) == {HASH_AS: None}
    for name in ("primitives", "ycb", "generalisation", "inline"):
        assert object_set_hash_key(name) == name


def test_scale_factor_stays_in_range_and_is_recorded():
    cfg = _tray_cfg()
    base = {s.category: np.asarray(s.extent) for s in load_object_set("generalisation")}
    sample = next(iter(generate_scene_samples(cfg, "easy", 0, 11)))
    scales = [o.scale for o in sample.objects]
    assert sample.objects and all(0.8 <= f <= 1.2 for f in scales)
    assert len(set(scales)) == len(scales)  # drawn per object
    for o in sample.objects:
        np.testing.assert_allclose(o.extent, base[o.category] * o.scale, rtol=1e-12)
        assert ObjectRecord.from_dict(o.to_dict()).scale == o.scale


def test_sets_without_a_scale_range_draw_nothing():
    cfg = SimConfig(difficulty_objects={"easy": 4}, renderer="tiny", width=64, height=48,
                    fov_y_deg=80.0, workspace_fill_rounds=0)  # fmt: skip
    with BulletClient("tiny") as c:
        scene = build_scene(c, cfg, 4, np.random.default_rng(3))
        assert all(o.scale == 1.0 for o in scene.objects)


USER_SET = """
[[generate.sim.objects]]
name = "soup_can"
shape = "cylinder"
size = [0.066, 0.1]
mass = 0.35
color = [200, 40, 40]

[[generate.sim.objects]]
name = "brick"
shape = "box"
size = [0.1, 0.05, 0.04]
mass = 0.2
scale_range = [0.9, 1.1]
"""


def _user_config(tmp_path, extra: str = USER_SET):
    text = TINY.format(easy=2, moderate=0, policy="sph", renderer="tiny")
    text = text.replace(
        'renderer = "tiny"\n', 'renderer = "tiny"\nobject_set = "inline"\nsupport = "tray"\n'
    )
    text = text.replace("height = 72\n", "height = 72\nfov_y_deg = 80.0\n")
    path = tmp_path / "user.toml"
    path.write_text(text.replace("[label]", extra + "\n[label]", 1))
    return path


def test_user_defined_category_builds_labels_and_trains(tmp_path):
    out = tmp_path / "out"
    assert labelkit("build", _user_config(tmp_path), "--out", out) == 0
    card = (out / "benchmark" / "README.md").read_text()
    assert "soup_can" in card
    cfg = TrainConfig(
        variant="privileged",
        model_overrides={"d_model": 32, "n_heads": 4, "order_layers": 1, "knn_k": 3},
        data=DataConfig(batch_size=2, max_objects=8),
        end_to_end_epochs=1,
        progress=False,
    )
    result = train(out / "benchmark", tmp_path / "run", cfg, max_steps=2)
    assert result is not None


@pytest.mark.parametrize(
    ("category", "needle"),
    [
        ('{ name = "cone", shape = "cone", size = [0.1, 0.1], mass = 0.1 }', "shape"),
        ('{ name = "slab", shape = "box", size = [0.1, -0.1, 0.1], mass = 0.1 }', "size"),
    ],
)
def test_unknown_shape_or_negative_size_is_a_one_line_error(tmp_path, capsys, category, needle):
    cfg = _user_config(tmp_path, f"objects = [{category}]\n")
    assert labelkit("generate", cfg, "--out", tmp_path / "g") == 2
    one_line_error(capsys, "objects.", needle)
    assert not (tmp_path / "g").exists()


@pytest.mark.parametrize(
    ("category", "needle"),
    [
        ('shape = "box", size = [0.1, nan, 0.1], mass = 0.1', "size"),
        ('shape = "cylinder", size = [inf, 0.1], mass = 0.1', "size"),
        ('shape = "box", size = [0.1, 0.1, 0.1], mass = nan', "mass"),
        ('shape = "box", size = [0.1, "x", 0.1], mass = 0.1', "size"),
        ('shape = "compound", mass = 0.1, parts = [{ shape = "box", size = [0.1, 0.1, 0.1], '
         "position = [0.0, nan, 0.0] }]", "position"),
        ('shape = "compound", mass = 0.1, parts = [{ shape = "box", size = [0.1, nan, 0.1] }]',
         "size"),
        ('shape = "compound", mass = 0.1, parts = [{ shape = "box", size = [0.1, 0.1, 0.1], '
         "rpy_deg = [inf, 0.0, 0.0] }]", "rpy_deg"),
    ],
    ids=["size-nan", "size-inf", "mass-nan", "size-text", "part-position-nan", "part-size-nan",
         "part-rpy-inf"],
)  # fmt: skip
def test_every_number_in_a_set_file_is_checked_like_an_inline_one(
    tmp_path, capsys, category, needle
):
    set_file = tmp_path / "my-set.toml"
    set_file.write_text(f'categories = [{{ name = "thing", {category} }}]\n')
    text = TINY.format(easy=2, moderate=0, policy="sph", renderer="tiny")
    cfg = tmp_path / "c.toml"
    cfg.write_text(
        text.replace('renderer = "tiny"\n', f'renderer = "tiny"\nobject_set = "{set_file}"\n')
    )
    for command in (["build", cfg, "--plan"], ["generate", cfg]):
        assert labelkit(*command, "--out", tmp_path / "g") == 2
        one_line_error(capsys, "my-set.toml", needle)
    assert not (tmp_path / "g").exists()


def test_one_eval_episode_runs_in_the_tray(tmp_path):
    from labelkit.closed_loop.config import EvalConfig
    from labelkit.evaluation import run_eval

    scene = _tray_cfg(workspace_fill_rounds=12)
    cfg = EvalConfig(policies=["sph"], difficulties=["easy"], episodes=1, scene=scene,
                     progress=False)  # fmt: skip
    source = GeneratedScenes(scene, cfg.base_seed, cfg.fill_rounds, str(tmp_path / "scenes"))
    with BulletClient("tiny") as c:
        world = source.build(c, "easy", 0)
        centres = np.array([world.pose(i)[0] for i in world.ids])
    assert len(centres) == 6 and np.abs(centres[:, :2]).max() < scene.support_half_extent
    report = run_eval(cfg, tmp_path / "eval", scenes=source)
    (row,) = report.rows
    assert row.values["attempts"].mean >= 1 and row.values["spill"].mean == 0.0


@pytest.mark.parametrize("category", ["laundry_bottle", "correction_pen", "conditioner_bottle",
                                      "tea_box", "book", "vial"])  # fmt: skip
@pytest.mark.parametrize("scale", [0.8, 1.2])
def test_recorded_box_is_the_bodys_box_at_any_orientation(category, scale):
    # What the closed loop aims at (the extent about the base pose) against the body: its
    # AABB, and a ray onto each box face's centre along the face normal. A round part's
    # face centres lie on its surface; a compound's need not (the bottle's cap is off
    # centre: its top face centre is over the shoulder, 30 mm lower at scale 1).
    specs = load_object_set("generalisation") + load_object_set("inline", objects=[CAPSULE])
    spec = next(s for s in specs if s.category == category).scaled(scale)
    ext = np.asarray(spec.extent)
    with BulletClient("tiny") as c:
        shapes = ShapeLibrary(c, [spec], visuals=False)
        for k in range(4):
            quat = Rotation.random(random_state=k).as_quat()
            body = add_object(c, shapes, spec, (0.0, 0.0, 1.0), quat)
            centre, q = (np.array(x) for x in c.getBasePositionAndOrientation(body))
            rot = Rotation.from_quat(q).as_matrix()
            half = np.abs(rot) @ (0.5 * ext)
            np.testing.assert_allclose(np.array(c.getAABB(body)), [centre - half, centre + half],
                                       atol=2e-3)  # fmt: skip
            if category != "laundry_bottle":
                for axis, sign in [(a, s) for a in range(3) for s in (1.0, -1.0)]:
                    normal = sign * rot[:, axis]
                    face = centre + 0.5 * ext[axis] * normal
                    hit = c.rayTest(
                        (face + 0.05 * normal).tolist(), (face - 0.05 * normal).tolist()
                    )[0]
                    assert hit[0] == body and np.linalg.norm(np.array(hit[3]) - face) < 2e-3
            c.removeBody(body)


@pytest.mark.parametrize("category", ["correction_pen", "conditioner_bottle", "vial"])
@pytest.mark.parametrize("scale", [0.8, 1.2])
def test_a_round_object_lying_in_the_tray_comes_to_rest(category, scale):
    # pybullet's cylinders and capsules have no rolling resistance: one lying on its side
    # gains speed from the contact solver alone (a pen put down at rest rolled at up to
    # 0.3 m/s, sinking 2.5 mm into the floor, and never settled), so the closed loop's
    # settles timed out and its cup came down where a pen had been (``missed``).
    specs = load_object_set("generalisation") + load_object_set("inline", objects=[CAPSULE])
    spec = next(s for s in specs if s.category == category).scaled(scale)
    radius = 0.5 * spec.extent[0]
    lying = Rotation.from_euler("y", 90.0, degrees=True).as_quat()  # axis along world x
    with BulletClient("tiny") as c:
        add_static_scene(c, _tray_cfg())
        body = add_object(c, ShapeLibrary(c, [spec], visuals=False), spec,
                          (0.0, 0.0, radius + 1e-3), lying)  # fmt: skip
        c.resetBaseVelocity(body, (0.0, 0.05, 0.0), (0.0, 0.0, 0.0))  # a nudge across its axis
        for _ in range(480):  # 2 s
            c.stepSimulation()
        pos, _ = c.getBasePositionAndOrientation(body)
        speed = np.linalg.norm(c.getBaseVelocity(body)[0])
    assert speed < SimSettings().settle_speed
    assert abs(pos[1]) < 0.05 and pos[2] > radius - 5e-4  # rolled a few cm, on the floor


@pytest.mark.parametrize("category", ["correction_pen", "conditioner_bottle", "vial"])
def test_a_lying_round_objects_box_has_a_level_top_face(category):
    # A cylinder's box may turn about the cylinder's axis without changing the object, so
    # the body's roll is arbitrary; the recorded box is turned (at most 45 degrees) so that
    # a face looks straight up, as a fitted box of the cylinder's points would.
    from generators.sim.shapes import level_roll

    specs = load_object_set("generalisation") + load_object_set("inline", objects=[CAPSULE])
    spec = next(s for s in specs if s.category == category)
    axis = spec.round_axis
    assert axis == 2 and next(s for s in specs if s.category == "book").round_axis is None
    for roll in (0.0, 17.0, 44.0, 46.0, 133.0):
        body = Rotation.from_euler("zyz", [30.0, 90.0, roll], degrees=True)  # lying, any roll
        box = Rotation.from_quat(level_roll(body.as_quat(), axis))
        up = box.as_matrix()[2]  # the world z component of each box axis
        assert np.isclose(np.abs(up).max(), 1.0, atol=1e-9)  # one face looks straight up
        np.testing.assert_allclose(box.as_matrix()[:, axis], body.as_matrix()[:, axis], atol=1e-12)
        assert (box.inv() * body).magnitude() <= np.pi / 4 + 1e-9
    tilted = Rotation.from_euler("zyz", [0.0, 60.0, 25.0], degrees=True)  # leaning on something
    up = Rotation.from_quat(level_roll(tilted.as_quat(), axis)).as_matrix()[2]
    assert np.isclose(np.abs(up).max(), np.sin(np.radians(60.0)), atol=1e-9)  # as level as it can
    standing = Rotation.from_euler("z", 20.0, degrees=True).as_quat()
    np.testing.assert_allclose(level_roll(standing, axis), standing)


def test_generated_and_eval_boxes_of_round_objects_are_levelled(tmp_path):
    # The record's boxes (generator) and the closed loop's (EvalWorld.pose) agree, and a
    # lying cylinder's box has a level face; the eval's snapshot keeps the body's own pose.
    scene = _tray_cfg(workspace_fill_rounds=12, difficulty_objects={"easy": 10})
    source = GeneratedScenes(scene, 5, 12, str(tmp_path / "scenes"))
    with BulletClient("tiny") as c:
        world = source.build(c, "easy", 0)
        round_ids = [i for i in world.ids if world.objects[i].round_axis is not None]
        assert round_ids
        for i in round_ids:
            box = Rotation.from_quat(world.pose(i)[1]).as_matrix()
            a = box[:, world.objects[i].round_axis]
            if abs(a[2]) < 0.2:  # lying: a face within the axis's own tilt of level
                assert np.abs(box[2]).max() >= np.sqrt(1.0 - a[2] ** 2) - 1e-9
        body_quats = np.array([world.body_pose(i)[1] for i in world.ids])
    with BulletClient("tiny") as c:  # rebuilt from the snapshot: the same bodies
        again = source.build(c, "easy", 0)
        np.testing.assert_allclose([again.body_pose(i)[1] for i in again.ids], body_quats,
                                   atol=1e-9)  # fmt: skip


def test_physics_trials_in_a_tray_scene_have_its_walls(tmp_path):
    # The physics labeller rebuilds a tray scene in the tray (the walls a pick's push meets),
    # and its world tests falls against the tray's square, not the table's.
    from labelkit.physics.trial import Body, PoseState, build_world

    cfg = _tray_cfg(object_set="primitives")
    spec = load_object_set("primitives")[0]
    half = 0.5 * cfg.tray_inner_size
    centre = np.array([half - 0.5 * spec.extent[0] - 1e-3, 0.0, 0.5 * spec.extent[2]])
    state = PoseState([Body(1, spec, centre, np.array([0.0, 0.0, 0.0, 1.0]))])
    with BulletClient("tiny") as c:
        world = build_world(c, state, cfg)
        assert world.support_half_extent == pytest.approx(half)
        hit = c.rayTest([half + 0.5 * cfg.tray_wall_thickness, 0.0, 0.5],
                        [half + 0.5 * cfg.tray_wall_thickness, 0.0, 0.01])[0]  # fmt: skip
        assert hit[0] == world.table_id  # the wall


def test_physics_trials_rebuild_bodies_with_their_frictions():
    # The physics labeller's rebuilt world once left out the category's frictions: its
    # pens had no rolling resistance and rolled 9 cm in 2 s from a settled state, so
    # every tried pick in a tray "disturbed" its neighbours.
    from labelkit.physics.trial import Body, PoseState, build_world

    cfg = _tray_cfg()
    pen = next(s for s in load_object_set("generalisation") if s.category == "correction_pen")
    pen = replace(pen, friction=0.7)
    lying = Rotation.from_euler("y", 90.0, degrees=True).as_quat()
    state = PoseState([Body(1, pen, np.array([0.0, 0.0, 0.5 * pen.extent[0]]), lying)])
    with BulletClient("tiny") as c:
        world = build_world(c, state, cfg)
        info = c.getDynamicsInfo(world.objects[1].body_id, -1)
    assert info[1] == pytest.approx(0.7) and info[6] == pytest.approx(pen.rolling_friction)
    assert pen.rolling_friction > 0


@pytest.mark.parametrize(
    ("mesh", "needle"),
    [
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "span no volume"),
        ("v 0 0 0\nv 0 0 0\nv 0 0 0\nv 0 0 0\n", "span no volume"),
        ("v a b c\n", "a vertex line is not three numbers"),
        ("", "no vertices"),
    ],
    ids=["flat", "one-point", "text", "empty"],
)
def test_a_mesh_that_makes_no_solid_is_one_line_naming_it(tmp_path, capsys, mesh, needle):
    (tmp_path / "bad.obj").write_text(mesh)
    set_file = tmp_path / "my-set.toml"
    set_file.write_text(
        f'categories = [{{ name = "blob", shape = "mesh", mesh = "{tmp_path}/bad.obj", '
        "mass = 0.1 }]\n"
    )
    text = TINY.format(easy=1, moderate=0, policy="sph", renderer="tiny")
    cfg = tmp_path / "c.toml"
    cfg.write_text(
        text.replace('renderer = "tiny"\n', f'renderer = "tiny"\nobject_set = "{set_file}"\n')
    )
    assert labelkit("generate", cfg, "--out", tmp_path / "g") == 1
    out = capsys.readouterr().out
    (line,) = [line for line in out.splitlines() if "shard 0 failed:" in line]
    assert "bad.obj" in line and needle in line and "maxoutside" not in out, out
