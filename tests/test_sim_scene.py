"""Small rendered scenes: masks vs records, camera geometry, renderers, determinism, falls."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from generators.bullet import BulletClient
from generators.sim.config import PILE_HEIGHT_M, SimConfig, min_fov_y_deg, view_half_extents
from generators.sim.generate import GenerationStats, generate_scene_samples, scene_seed
from generators.sim.object_sets import load_object_set
from generators.sim.render import Camera, object_views, render
from generators.sim.rollout import topmost
from generators.sim.scene import build_scene
from priors.rotations import box_corners
from priors.workspace import (
    CAMERA_HEIGHT,
    IMAGE_HEIGHT,
    IMAGE_WIDTH,
    TABLE_HALF_EXTENT,
    WORKSPACE_HALF_EXTENT,
    ee_start_pose,
)
from schemas.records import Sample

W, H = 160, 120
SMALL = {"easy": 8, "moderate": 12, "hard": 16}


def small_cfg(**kw) -> SimConfig:
    base = dict(width=W, height=H, difficulty_objects=SMALL, states_per_scene=3, renderer="tiny")
    base.update(kw)
    return SimConfig(**base)


@pytest.fixture(scope="module")
def samples() -> list[Sample]:
    cfg = small_cfg(states_per_scene=3)
    return list(generate_scene_samples(cfg, "moderate", 0, scene_seed(7, "moderate", 0)))


@pytest.fixture(scope="module")
def primitives():
    return load_object_set("primitives")


def top_face_points(centre, quat, extent, shrink=0.5) -> np.ndarray:
    """(5, 3) world points on the box's upward face: its centre and 4 corners pulled inwards."""
    rot = Rotation.from_quat(quat)
    axis = int(np.argmax(np.abs(rot.as_matrix()[2, :])))  # box axis closest to world z
    sign = np.sign(rot.as_matrix()[2, axis])
    corners = box_corners(np.zeros(3), np.eye(3), extent)[0] * shrink
    face = corners[np.isclose(corners[:, axis] * sign, extent[axis] / 2 * shrink)]
    face[:, axis] = sign * extent[axis] / 2  # back onto the face plane
    centre_pt = np.zeros(3)
    centre_pt[axis] = sign * extent[axis] / 2
    return rot.apply(np.vstack([centre_pt, face])) + centre


def test_mask_ids_and_objects_agree(samples):
    assert [s.step for s in samples] == [0, 1, 2]
    for s in samples:
        ids = [o.id for o in s.objects]
        assert ids == sorted(ids) and len(set(ids)) == len(ids)
        counts = np.bincount(s.instances.ravel(), minlength=max(ids) + 1)
        in_mask = set(np.flatnonzero(counts[1:]) + 1)
        assert in_mask <= set(ids)  # every mask id is an object
        for o in s.objects:  # every object has exactly its mask pixels (0 when hidden)
            assert o.visible_px == counts[o.id]
            assert (o.visible_px > 0) == (o.id in in_mask)
            assert 0.0 <= o.visibility <= 1.0


def test_step_zero_ids_are_one_to_n_and_rollouts_remove_one(samples):
    first = [o.id for o in samples[0].objects]
    assert first == list(range(1, len(first) + 1))
    for before, after in zip(samples, samples[1:], strict=False):
        assert set(o.id for o in after.objects) < set(o.id for o in before.objects)
    assert len({s.sample_id for s in samples}) == 3
    assert {s.scene_id for s in samples} == {"sim-moderate-s0000000"}
    assert samples[1].sample_id == "sim-moderate-s0000000-t01"


def test_records_fields(samples):
    s = samples[0]
    assert s.rgb.shape == (H, W, 3) and s.rgb.dtype == np.uint8
    assert s.depth.shape == (H, W) and s.depth.dtype == np.float32
    assert s.instances.dtype == np.uint16
    assert s.source == "sim" and s.split == "" and s.difficulty == "moderate"
    np.testing.assert_allclose(s.ee_pose, ee_start_pose(W, H, SimConfig().fov_y_deg))
    t_cw = np.linalg.inv(s.cam_to_world)
    for o in s.objects:
        cam = t_cw[:3, :3] @ np.array(o.center_world) + t_cw[:3, 3]
        np.testing.assert_allclose(o.center_cam, cam, atol=1e-9)
        assert np.linalg.norm(o.quat_world) == pytest.approx(1.0)
        r_euler = Rotation.from_euler("xyz", o.euler_world).as_matrix()
        np.testing.assert_allclose(r_euler, Rotation.from_quat(o.quat_world).as_matrix(), atol=1e-6)
        if o.visible_px:
            x0, y0, x1, y1 = (int(v) for v in o.bbox_2d)
            assert (s.instances[y0:y1, x0:x1] == o.id).sum() == o.visible_px


def test_projected_top_faces_land_on_their_mask(samples):
    s = samples[0]
    cam = Camera(W, H, s.intrinsics, s.cam_to_world)
    checked = 0
    for o in s.objects:
        if o.visibility < 0.98:
            continue
        uv, _ = cam.project(top_face_points(o.center_world, o.quat_world, np.array(o.extent)))
        cols, rows = np.floor(uv).astype(int).T
        inside = (cols >= 0) & (cols < W) & (rows >= 0) & (rows < H)
        assert (s.instances[rows[inside], cols[inside]] == o.id).all(), o.id
        checked += int(inside.sum())
    assert checked >= 10


def test_table_depth_matches_camera_height(samples):
    s = samples[0]
    cam = Camera(W, H, s.intrinsics, s.cam_to_world)
    rows, cols = np.mgrid[0:H, 0:W]
    # Pixel centres back-projected onto z = 0: which of them hit the table top?
    k = s.intrinsics
    x = ((cols + 0.5) - k[0, 2]) / k[0, 0] * CAMERA_HEIGHT
    y = -((rows + 0.5) - k[1, 2]) / k[1, 1] * CAMERA_HEIGHT
    on_table = (np.abs(x) < TABLE_HALF_EXTENT - 0.01) & (np.abs(y) < TABLE_HALF_EXTENT - 0.01)
    table = on_table & (s.instances == 0)
    assert table.sum() > 0.2 * W * H
    np.testing.assert_allclose(s.depth[table], CAMERA_HEIGHT, atol=2e-3)
    # An object's visible top face: depth = camera height - face height.
    o = max(s.objects, key=lambda o: o.visibility)
    pts = top_face_points(o.center_world, o.quat_world, np.array(o.extent))
    uv, z = cam.project(pts[:1])
    col, row = np.floor(uv[0]).astype(int)
    assert s.depth[row, col] == pytest.approx(CAMERA_HEIGHT - pts[0, 2], abs=3e-3)
    assert z[0] == pytest.approx(CAMERA_HEIGHT - pts[0, 2])


def test_generation_is_bit_identical():
    def digest() -> list[str]:
        cfg = small_cfg(difficulty_objects={"easy": 6, "moderate": 6, "hard": 6})
        out = []
        for s in generate_scene_samples(cfg, "easy", 3, scene_seed(11, "easy", 3)):
            h = hashlib.sha256()
            for a in (s.rgb, s.depth, s.instances):
                h.update(np.ascontiguousarray(a).tobytes())
            h.update(repr([o.to_dict() for o in s.objects]).encode())
            out.append(h.hexdigest())
        return out

    assert digest() == digest()


def test_scene_seeds_differ_and_are_stable():
    seeds = {scene_seed(0, d, i) for d in ("easy", "moderate", "hard") for i in range(50)}
    assert len(seeds) == 150
    assert scene_seed(0, "hard", 5) == scene_seed(0, "hard", 5)
    assert all(0 <= s < 2**63 for s in seeds)
    with pytest.raises(ValueError, match="scene_index"):
        scene_seed(0, "easy", -1)


@pytest.mark.parametrize("renderer", ["tiny", "egl"])
def test_both_renderers_render_the_same_scene(renderer, primitives):
    cfg = small_cfg(renderer=renderer)
    with BulletClient(renderer=renderer) as client:
        if renderer == "egl" and client.renderer != "egl":
            pytest.skip("the EGL renderer plugin does not load on this machine")
        assert client.renderer == renderer
        scene = build_scene(client, cfg, 6, np.random.default_rng(5), specs=primitives)
        frame = render(client, Camera.top_down(W, H, cfg.fov_y_deg), scene)
    assert frame.rgb.std() > 10  # not a blank image
    ids = set(np.unique(frame.instances)) - {0}
    assert ids and ids <= {o.object_id for o in scene.objects}


def test_egl_and_tiny_segment_alike(primitives):
    masks = []
    for renderer in ("tiny", "auto"):
        with BulletClient(renderer=renderer) as client:
            if renderer == "auto" and client.renderer != "egl":
                pytest.skip("the EGL renderer plugin does not load on this machine")
            scene = build_scene(client, small_cfg(), 6, np.random.default_rng(5), specs=primitives)
            masks.append(render(client, Camera.top_down(W, H, 42.0), scene).instances)
    assert (masks[0] == masks[1]).mean() > 0.98


def test_fallen_objects_are_removed_and_recorded(primitives):
    cfg = small_cfg()
    with BulletClient(renderer="tiny") as client:
        scene = build_scene(client, cfg, 4, np.random.default_rng(2), specs=primitives)
        centres, _ = scene.poses()
        assert np.all(np.abs(centres[:, :2]) <= TABLE_HALF_EXTENT) and np.all(centres[:, 2] > 0)
        victim = scene.objects[0]
        client.resetBasePositionAndOrientation(
            victim.body_id, (TABLE_HALF_EXTENT + 0.2, 0, 0.1), (0, 0, 0, 1)
        )
        steps = scene.settle(cfg.max_settle_steps)
        assert steps < cfg.max_settle_steps and scene.settle_timeouts == 0
        scene.remove_fallen()
        assert victim in scene.fallen and victim not in scene.objects
        assert len(scene.objects) == 3


def test_settled_objects_rest_and_stay_put(primitives):
    cfg = small_cfg()
    with BulletClient(renderer="tiny") as client:
        scene = build_scene(client, cfg, 6, np.random.default_rng(4), specs=primitives)
        before, _ = scene.poses()
        assert scene.settle(cfg.max_settle_steps) == cfg.hold_steps  # already at rest
        after, _ = scene.poses()
    assert np.abs(after - before).max() < 2e-3


def test_topmost_policy_picks_the_highest_box(primitives):
    with BulletClient(renderer="tiny") as client:
        scene = build_scene(client, small_cfg(), 2, np.random.default_rng(0), specs=primitives)
        low, high = scene.objects
        client.resetBasePositionAndOrientation(low.body_id, (0.0, 0.0, 0.1), (0, 0, 0, 1))
        client.resetBasePositionAndOrientation(high.body_id, (0.2, 0.0, 0.4), (0, 0, 0, 1))
        assert topmost(scene, ee_start_pose(W, H), np.random.default_rng(0)) == high.object_id


def test_random_rollout_and_stats():
    stats = GenerationStats()
    cfg = small_cfg(rollout_policy="random", states_per_scene=4)
    out = list(generate_scene_samples(cfg, "easy", 1, scene_seed(3, "easy", 1), stats))
    assert len(out) == 4 and stats.samples == 4 and stats.scenes == 1
    assert stats.objects == sum(len(s.objects) for s in out)
    assert set(stats.phases) == {"physics_scene", "physics_rollout", "render", "records"}
    assert all(t.wall_s > 0 and t.cpu_s >= 0 for t in stats.phases.values())
    assert stats.renderer == "tiny"


def test_mesh_object_set_scene(assets):
    cfg = small_cfg(object_set="ycb", mesh_dir=str(assets / "ycb"))
    specs = load_object_set(cfg.object_set, cfg.mesh_dir)
    with BulletClient(renderer="tiny") as client:
        scene = build_scene(client, cfg, 5, np.random.default_rng(1), specs=specs)
        frame = render(client, Camera.top_down(W, H, cfg.fov_y_deg), scene)
        centres, quats = scene.poses()
        views = object_views(
            Camera.top_down(W, H, cfg.fov_y_deg), scene, frame.instances, centres, quats
        )
    assert len(scene.objects) + len(scene.fallen) == 5
    ids = set(np.unique(frame.instances)) - {0}
    assert ids == {o.object_id for o, v in zip(scene.objects, views, strict=True) if v.visible_px}
    # Boxes, not mesh origins, are recorded: every box's lowest corner is near the table or above.
    for o, c, q in zip(scene.objects, centres, quats, strict=True):
        lowest = box_corners(c, q, o.extent)[0][:, 2].min()
        assert lowest > -0.01


def test_bad_scene_inputs(primitives):
    with BulletClient(renderer="tiny") as client:
        with pytest.raises(ValueError, match="num_objects"):
            build_scene(client, small_cfg(), -1, np.random.default_rng(0), specs=primitives)
        build_scene(client, small_cfg(), 1, np.random.default_rng(0), specs=primitives)
        with pytest.raises(ValueError, match="without bodies"):
            build_scene(client, small_cfg(), 1, np.random.default_rng(0), specs=primitives)


def test_roll_pitch_yaw_matches_pybullet_and_survives_gimbal_lock():
    from priors.rotations import roll_pitch_yaw

    rng = np.random.default_rng(0)
    quats = rng.standard_normal((20, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    locked = Rotation.from_euler("xyz", [[0.3, np.pi / 2, 0.0], [-0.7, -np.pi / 2, 0.0]]).as_quat()
    quats = np.vstack([quats, locked])
    rpy = roll_pitch_yaw(quats)
    with BulletClient(renderer="tiny") as client:
        for q, e in zip(quats[:20], rpy[:20], strict=True):
            np.testing.assert_allclose(e, client.getEulerFromQuaternion(q.tolist()), atol=1e-5)
    back = Rotation.from_euler("xyz", rpy).as_matrix()
    np.testing.assert_allclose(back, Rotation.from_quat(quats).as_matrix(), atol=1e-9)


def test_sph_rollout_policy_when_priors_exist():
    pytest.importorskip("priors.sph")
    cfg = small_cfg(rollout_policy="sph", states_per_scene=2)
    out = list(generate_scene_samples(cfg, "easy", 0, scene_seed(1, "easy", 0)))
    assert len(out) == 2 and len(out[1].objects) < len(out[0].objects)


def test_sph_policy_reports_a_missing_priors_package(monkeypatch, primitives):
    import sys

    from generators.sim.rollout import sph

    monkeypatch.setitem(sys.modules, "priors", None)  # import priors -> ImportError
    with BulletClient(renderer="tiny") as client:
        scene = build_scene(client, small_cfg(), 2, np.random.default_rng(0), specs=primitives)
        with pytest.raises(RuntimeError, match="priors.sph_order"):
            sph(scene, ee_start_pose(W, H), np.random.default_rng(0))


def test_stats_count_falls_even_when_the_consumer_stops_early(monkeypatch, primitives):
    # Drop over a square larger than the table, so that some objects fall off for sure.
    monkeypatch.setattr("generators.sim.config.DROP_HALF_EXTENT", 0.8)
    cfg = small_cfg(refill_rounds=0, workspace_fill_rounds=0)
    seed = scene_seed(5, "hard", 2)
    with BulletClient(renderer="tiny") as client:
        rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(2)[0])
        expected = len(build_scene(client, cfg, SMALL["hard"], rng, specs=primitives).fallen)
    assert expected > 0
    stats = GenerationStats()
    states = generate_scene_samples(cfg, "hard", 2, seed, stats)
    first = next(states)
    assert stats.scenes == 1 and stats.samples == 1 and stats.fallen == expected
    assert len(first.objects) == SMALL["hard"] - expected
    states.close()  # closes the pybullet client


def test_refills_replace_fallen_objects(monkeypatch, primitives):
    monkeypatch.setattr("generators.sim.config.DROP_HALF_EXTENT", 0.55)
    with BulletClient(renderer="tiny") as client:
        scene = build_scene(
            client, small_cfg(refill_rounds=3), 10, np.random.default_rng(1), specs=primitives
        )
        assert scene.fallen  # some fell ...
        assert len(scene.objects) == 10  # ... and were replaced
        assert [o.object_id for o in scene.objects] == list(range(1, 11))
        assert all(o.object_id == 0 for o in scene.fallen)


def _corners_world(o) -> np.ndarray:
    """(8, 3) world corners of a record's box."""
    return box_corners(o.center_world, o.quat_world, o.extent)[0]


@pytest.mark.parametrize(("width", "height"), [(IMAGE_WIDTH, IMAGE_HEIGHT), (W, H), (96, 128)])
def test_workspace_is_in_view_up_to_the_pile_height(width, height):
    cfg = SimConfig(width=width, height=height, fov_y_deg=max(SimConfig().fov_y_deg,
                                                              min_fov_y_deg(width, height)))  # fmt: skip
    cam = Camera.top_down(width, height, cfg.fov_y_deg)
    e = WORKSPACE_HALF_EXTENT
    for z in (0.0, PILE_HEIGHT_M / 2, PILE_HEIGHT_M):
        square = np.array([[x, y, z] for x in (-e, e) for y in (-e, e)])
        uv, _ = cam.project(square)
        assert (uv >= 0).all() and (uv[:, 0] <= width).all() and (uv[:, 1] <= height).all()
        half_x, half_y = view_half_extents(width, height, cfg.fov_y_deg, z)
        assert min(half_x, half_y) >= e
    with pytest.raises(ValueError, match="fov_y_deg: 42.0 degrees cuts the workspace"):
        SimConfig(width=width, height=height, fov_y_deg=42.0)


def test_settled_boxes_inside_the_workspace_are_fully_in_view(samples):
    checked = 0
    for s in samples:
        cam = Camera(W, H, s.intrinsics, s.cam_to_world)
        for o in s.objects:
            corners = _corners_world(o)
            if not (np.abs(corners[:, :2]) <= WORKSPACE_HALF_EXTENT).all():
                continue
            assert corners[:, 2].max() <= PILE_HEIGHT_M
            uv, _ = cam.project(corners)
            assert (uv >= 0).all() and (uv[:, 0] <= W).all() and (uv[:, 1] <= H).all(), o.id
            checked += 1
    assert checked >= 10


def test_border_cut_object_counts_outside_pixels_as_hidden(primitives):
    cfg = small_cfg()
    cam = Camera.top_down(W, H, cfg.fov_y_deg)
    with BulletClient(renderer="tiny") as client:
        scene = build_scene(client, cfg, 2, np.random.default_rng(3), specs=primitives)
        inner, cut = scene.objects
        client.resetBasePositionAndOrientation(inner.body_id, (0.0, 0.0, 0.1), (0, 0, 0, 1))
        client.resetBasePositionAndOrientation(cut.body_id, (0.0, 0.4, 0.1), (0, 0, 0, 1))
        scene.settle(cfg.max_settle_steps)
        centres, quats = scene.poses()
        # put the second box's centre on the image's top border line at its top height
        top = (
            centres[1, 2]
            + 0.5 * np.abs(Rotation.from_quat(quats[1]).apply(np.diag(cut.extent)))[:, 2].sum()
        )
        edge_y = view_half_extents(W, H, cfg.fov_y_deg, top)[1]
        client.resetBasePositionAndOrientation(cut.body_id, (0.0, edge_y, centres[1, 2]), quats[1])
        centres, quats = scene.poses()
        frame = render(client, cam, scene)
        views = object_views(cam, scene, frame.instances, centres, quats)
    whole, border = views
    assert not whole.truncated and whole.in_frame == 1.0 and whole.visibility > 0.9
    assert border.truncated and 0.2 < border.in_frame < 0.8
    assert border.visible_px > 0 and border.visibility < 0.8
    assert border.visibility == pytest.approx(border.in_frame, abs=0.1)  # nothing occludes it
