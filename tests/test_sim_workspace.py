"""Scenes that start in reach and images that show only the table past the pile."""

from __future__ import annotations

import numpy as np
import pytest

from generators.bullet import BulletClient
from generators.sim.config import SimConfig
from generators.sim.fill import FILL_MARGIN, fill_workspace
from generators.sim.generate import generate_scene_samples, scene_seed
from generators.sim.object_sets import load_object_set
from generators.sim.scene import build_scene
from generators.sim.static import table_view_half_extent
from priors.workspace import CAMERA_HEIGHT, WORKSPACE_HALF_EXTENT, in_workspace

W, H = 176, 128  # the paper's 1408 x 1024 aspect, at an eighth of the size
SMALL = {"easy": 8, "moderate": 12, "hard": 16}


def small_cfg(**kw) -> SimConfig:
    base = dict(width=W, height=H, difficulty_objects=SMALL, states_per_scene=2, renderer="tiny")
    base.update(kw)
    return SimConfig(**base)


@pytest.fixture(scope="module")
def primitives():
    return load_object_set("primitives")


def test_an_object_settled_outside_the_workspace_is_replaced(primitives):
    cfg = small_cfg()
    with BulletClient(renderer="tiny") as client:
        scene = build_scene(client, cfg, 6, np.random.default_rng(3), specs=primitives)
        victim = scene.objects[0]
        # On the table (|x| < 0.5 m) but outside W (|x| > 0.35 m): it stays put when settled.
        client.resetBasePositionAndOrientation(victim.body_id, (0.43, 0.0, 0.06), (0, 0, 0, 1))
        scene.settle(cfg.max_settle_steps)
        assert victim in scene.objects
        rounds = fill_workspace(scene, cfg, primitives, 6, np.random.default_rng(4), 4)
        assert 1 <= rounds <= 4
        assert victim in scene.fallen and victim not in scene.objects
        assert len(scene.objects) == 6
        centres, _ = scene.poses()
        assert in_workspace(np.asarray(centres), FILL_MARGIN).all()


def test_generated_scenes_start_with_every_object_in_reach(monkeypatch):
    # Drop over a square wider than W, so that the plain drop leaves objects outside it.
    monkeypatch.setattr("generators.sim.scene.DROP_HALF_EXTENT", 0.42)
    seed = scene_seed(11, "hard", 0)

    def step0(**kw):
        states = generate_scene_samples(small_cfg(**kw), "hard", 0, seed)
        first = next(states)
        states.close()
        return np.array([o.center_world for o in first.objects])

    plain = step0(workspace_fill_rounds=0)
    assert np.any(np.abs(plain[:, :2]).max(axis=1) > WORKSPACE_HALF_EXTENT)
    filled = step0()
    assert len(filled) == SMALL["hard"]
    assert np.all(np.abs(filled[:, :2]).max(axis=1) <= WORKSPACE_HALF_EXTENT)


def test_the_image_edges_show_the_table():
    cfg = small_cfg(states_per_scene=1)
    assert table_view_half_extent(1408, 1024, cfg.fov_y_deg) > 0.746  # the 57 degree view
    (sample,) = generate_scene_samples(cfg, "easy", 0, scene_seed(3, "easy", 0))
    background = sample.instances == 0
    for edge in (np.s_[:, 0], np.s_[:, -1], np.s_[0, :], np.s_[-1, :]):
        px = background[edge]
        assert px.any()
        np.testing.assert_allclose(sample.depth[edge][px], CAMERA_HEIGHT, atol=0.01)
