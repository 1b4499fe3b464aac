"""Object sets, box fitting and SimConfig validation (no rendering)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from generators.sim.config import DIFFICULTY_OBJECTS, ROLLOUT_POLICY_NAMES, SimConfig
from generators.sim.object_sets import OBJECT_SETS, load_object_set
from generators.sim.objects import box_inertia, fit_oriented_box
from generators.sim.rollout import ROLLOUT_POLICIES
from priors.rotations import box_corners
from schemas.records import SIM_CATEGORIES

REPO = Path(__file__).resolve().parents[1]

# Sorted min-volume box edges (m) from shared/assets/ycb/README.md.
README_BOXES = {
    "cracker_box": (0.0717, 0.1636, 0.2138),
    "sugar_box": (0.0452, 0.0921, 0.1762),
    "pudding_box": (0.0383, 0.0897, 0.1130),
    "gelatin_box": (0.0298, 0.0727, 0.0894),
    "potted_meat_can": (0.0573, 0.0834, 0.1015),
}
README_MASSES = {
    "cracker_box": 0.453,
    "sugar_box": 0.514,
    "pudding_box": 0.187,
    "gelatin_box": 0.097,
    "potted_meat_can": 0.370,
}


def test_primitives_have_ycb_sizes_masses_and_distinct_looks():
    specs = load_object_set("primitives")
    assert [s.category for s in specs] == list(SIM_CATEGORIES)
    for s in specs:
        np.testing.assert_allclose(sorted(s.extent), README_BOXES[s.category], atol=2e-4)
        assert s.mass == pytest.approx(README_MASSES[s.category])
    colours = np.array([s.visual.texture.reshape(-1, 3).mean(axis=0) for s in specs])
    gaps = np.linalg.norm(colours[:, None] - colours[None], axis=-1)
    assert gaps[~np.eye(len(colours), dtype=bool)].min() > 40.0  # mean colours far apart


def test_ycb_set_loads_from_shared_assets(assets):
    specs = load_object_set("ycb", assets / "ycb")
    assert [s.category for s in specs] == list(SIM_CATEGORIES)
    for s in specs:
        np.testing.assert_allclose(sorted(s.extent), README_BOXES[s.category], atol=5e-4)
        assert s.mass == pytest.approx(README_MASSES[s.category])
        assert s.visual.mesh is not None and s.visual.mesh.is_file()
        half = np.asarray(s.extent) / 2
        verts = s.collision.vertices
        assert verts.shape[1] == 3 and len(verts) <= 32
        assert np.all(np.abs(verts) <= half + 1e-6)  # hull in the box frame, box centred
        np.testing.assert_allclose(np.ptp(verts, axis=0), s.extent, atol=3e-3)
        assert np.linalg.det(s.visual.mesh_to_box[:3, :3]) == pytest.approx(1.0)


def test_pudding_box_fit_is_not_axis_aligned(assets):
    pudding = load_object_set("ycb", assets / "ycb")[SIM_CATEGORIES.index("pudding_box")]
    rot = pudding.visual.mesh_to_box[:3, :3]
    yaw = abs(np.arctan2(rot[1, 0], rot[0, 0])) % (np.pi / 2)
    assert yaw == pytest.approx(1.09 % (np.pi / 2), abs=0.05)  # README: yawed ~1.09 rad


def test_ycb_download_layout_google_16k(assets, tmp_path):
    src = assets / "ycb" / "003_cracker_box"
    for cat in SIM_CATEGORIES:
        folder = next((assets / "ycb").glob(f"*_{cat}"))
        target = tmp_path / folder.name / "google_16k"
        target.mkdir(parents=True)
        for name in ("textured.obj", "textured.mtl", "texture_map.png"):
            (target / name).symlink_to(folder / name)
    specs = load_object_set("ycb", tmp_path)
    cracker = specs[0]
    assert cracker.visual.mesh == tmp_path / src.name / "google_16k" / "textured.obj"
    np.testing.assert_allclose(sorted(cracker.extent), README_BOXES["cracker_box"], atol=5e-4)
    assert cracker.mass == pytest.approx(README_MASSES["cracker_box"])  # no URDF: ycb.toml's


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fit_oriented_box_recovers_a_rotated_box(seed):
    rng = np.random.default_rng(seed)
    extent = rng.uniform(0.03, 0.2, size=3)
    rot = Rotation.from_quat(rng.standard_normal(4))
    centre = rng.uniform(-0.1, 0.1, size=3)
    fitted, box_in_mesh = fit_oriented_box(box_corners(centre, rot.as_quat(), extent)[0])
    np.testing.assert_allclose(sorted(fitted), sorted(extent), atol=1e-5)
    np.testing.assert_allclose(box_in_mesh[:3, 3], centre, atol=1e-6)


def test_box_inertia_closed_form():
    ixx, iyy, izz = box_inertia(np.array([1.0, 2.0, 3.0]), 12.0)
    assert (ixx, iyy, izz) == pytest.approx((13.0, 10.0, 5.0))


def test_registries():
    assert set(OBJECT_SETS) == {"primitives", "ycb", "generalisation"}
    assert set(ROLLOUT_POLICIES) == set(ROLLOUT_POLICY_NAMES)
    assert (
        SimConfig().difficulty_objects
        == DIFFICULTY_OBJECTS
        == {"easy": 24, "moderate": 36, "hard": 60}
    )


def test_unknown_object_set_is_a_clear_error():
    with pytest.raises(ValueError, match="^object_set: .*'lego'.*generalisation, primitives, ycb"):
        SimConfig(object_set="lego")
    with pytest.raises(ValueError, match="unknown object set 'lego'"):
        load_object_set("lego")


def test_missing_mesh_folder_names_the_path(tmp_path):
    missing = tmp_path / "no-such-ycb"
    with pytest.raises(ValueError, match=f"mesh_dir: folder {missing} does not exist"):
        SimConfig(object_set="ycb", mesh_dir=str(missing))
    with pytest.raises(ValueError, match="mesh_dir"):
        SimConfig(object_set="ycb")
    with pytest.raises(FileNotFoundError, match=str(missing)):
        load_object_set("ycb", missing)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"nothing matches \[0-9\].*_cracker_box"):
        load_object_set("ycb", tmp_path / "empty")
    with pytest.raises(ValueError, match="^mesh_dir: .*empty: nothing matches .*_cracker_box"):
        SimConfig(object_set="ycb", mesh_dir=str(tmp_path / "empty"))
    (tmp_path / "empty" / "003_cracker_box").mkdir()
    with pytest.raises(ValueError, match="^mesh_dir: .*003_cracker_box: neither textured.obj"):
        SimConfig(object_set="ycb", mesh_dir=str(tmp_path / "empty"))


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"difficulty_objects": {"easy": -1}}, "difficulty_objects.easy"),
        ({"difficulty_objects": {"extreme": 5}}, "difficulty_objects.extreme"),
        ({"states_per_scene": 0}, "states_per_scene"),
        ({"wave_size": -3}, "wave_size"),
        ({"refill_rounds": -1}, "refill_rounds"),
        ({"width": 0}, "width"),
        ({"settle_speed": 0.0}, "settle_speed"),
        ({"renderer": "vulkan"}, "renderer"),
        ({"rollout_policy": "greedy"}, "rollout_policy"),
        ({"hold_steps": 50, "max_settle_steps": 10}, "hold_steps"),
        ({"difficulty_objects": {"hard": 1_000_000}}, "difficulty_objects.hard"),
        ({"support": "tray", "tray_wall_height": 1.0}, "tray_wall_height"),  # at the camera
        ({"support": "tray", "tray_wall_height": 1.5}, "tray_wall_height"),
        ({"support": "tray", "tray_wall_height": 15.0}, "tray_wall_height"),
        ({"support": "tray", "tray_wall_height": 0.99}, "tray_wall_height"),
        ({"width": 0, "support": "tray"}, "width"),
    ],
)
def test_bad_config_values_name_the_field(overrides, field):
    with pytest.raises(ValueError, match=f"^{field}"):
        SimConfig(**overrides)


def test_walls_and_object_counts_are_refused_on_every_path_that_builds_a_scene(tmp_path, capsys):
    """[generate] (build --plan), [eval.scene] and a study's reference_scene: one line,
    exit 2, nothing written; a wall just below the bound is accepted."""
    from labelkit.cli import main
    from tests.fixtures import one_line_error, tiny_config

    cfg = tiny_config(tmp_path)
    tray = ["--set", 'generate.sim.support="tray"', "--set"]
    cases = [
        (["build", cfg, "--plan", *tray, "generate.sim.tray_wall_height=1.0"], "tray_wall_height"),
        (["build", cfg, "--plan", "--set", "generate.sim.difficulty_objects.easy=1000000"],
         "difficulty_objects.easy"),
        (["eval", "--policy", "sph", "--set", 'scene.support="tray"', "--set",
          "scene.tray_wall_height=10.0"], "tray_wall_height"),
        (["study", "generalisation", REPO / "configs" / "generalisation.toml", "--set",
          'study.generalisation.reference_scene={support="tray", tray_wall_height=1.5}'], "tray_wall_height"),
    ]  # fmt: skip
    for args, needle in cases:
        assert main([str(a) for a in args] + ["--out", str(tmp_path / "o")]) == 2, args
        one_line_error(capsys, needle, "camera" if "wall" in needle else "240")
    assert not (tmp_path / "o").exists()
    SimConfig(support="tray", tray_wall_height=0.5, fov_y_deg=120.0)  # below the bound: fine


def test_num_objects_follows_the_difficulty_preset():
    cfg = SimConfig(difficulty_objects={"easy": 3, "moderate": 5, "hard": 7})
    assert [cfg.num_objects(d) for d in ("easy", "moderate", "hard")] == [3, 5, 7]
    with pytest.raises(ValueError, match="difficulty"):
        cfg.num_objects("extreme")
