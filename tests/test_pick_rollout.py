"""Rollout states from closed-loop picks (``SimConfig.rollout_mode = "pick"``)."""

from __future__ import annotations

import numpy as np
import pytest

from generators.sim.config import HASH_IF_SET_METADATA, SimConfig
from generators.sim.generate import GenerationStats, generate_scene_samples, scene_seed
from labelkit.config import HASH_IF_SET, config_hash
from labelkit.picking.rollout import PickRollout, picker_for

W, H = 176, 128
SMALL = {"easy": 8, "moderate": 12, "hard": 16}


def small_cfg(**kw) -> SimConfig:
    base = dict(
        width=W, height=H, difficulty_objects=SMALL, states_per_scene=3, renderer="tiny",
        rollout_policy="sph",
    )  # fmt: skip
    base.update(kw)
    return SimConfig(**base)


def test_a_pick_step_records_the_disturbance_of_its_neighbours():
    cfg = small_cfg(rollout_mode="pick")
    stats = GenerationStats()
    seed = scene_seed(4, "moderate", 0)
    samples = list(generate_scene_samples(cfg, "moderate", 0, seed, stats, picker=picker_for(cfg)))
    assert [s.step for s in samples] == [0, 1, 2]
    assert len(stats.picks) == 2
    for pick, before, after in zip(stats.picks, samples[:-1], samples[1:], strict=True):
        ids_before = {o.id for o in before.objects}
        ids_after = {o.id for o in after.objects}
        assert pick.target in ids_before
        assert (pick.target in ids_after) == (not pick.success)  # a failed pick stays
        assert set(pick.moved) == ids_before - {pick.target}
        centre = {o.id: np.array(o.center_world) for o in after.objects}
        for oid, d in pick.moved.items():
            if oid in centre:  # the displacement is what the next state shows
                old = next(np.array(o.center_world) for o in before.objects if o.id == oid)
                assert d == pytest.approx(float(np.linalg.norm(centre[oid] - old)), abs=1e-6)
        assert pick.disturbance_cm >= 0.0
    # The states differ from teleported ones: the pick moves the pile differently.
    teleport = list(generate_scene_samples(small_cfg(), "moderate", 0, seed))
    assert len(teleport) == 3
    assert np.array_equal(teleport[0].depth, samples[0].depth)  # same scene at step 0
    assert not np.array_equal(teleport[2].depth, samples[2].depth)


def test_pick_mode_needs_a_picker_and_keeps_old_hashes():
    cfg = small_cfg(rollout_mode="pick")
    with pytest.raises(ValueError, match="picker"):
        next(generate_scene_samples(cfg, "easy", 0, scene_seed(4, "easy", 0)))
    assert isinstance(picker_for(cfg), PickRollout) and picker_for(small_cfg()) is None
    assert dict(HASH_IF_SET) == HASH_IF_SET_METADATA
    assert config_hash(small_cfg()) == config_hash(small_cfg(rollout_mode="teleport"))
    assert config_hash(small_cfg()) != config_hash(cfg)
    with pytest.raises(ValueError, match="rollout_mode"):
        small_cfg(rollout_mode="fly")


def test_a_failed_pick_is_a_state_and_the_next_step_tries_another_object():
    from labelkit.picking.config import PickConfig

    weak = PickRollout(pick=PickConfig(attach_force=1e-3))  # a seal that holds nothing
    cfg = small_cfg(rollout_mode="pick")
    stats = GenerationStats()
    samples = list(
        generate_scene_samples(cfg, "easy", 0, scene_seed(4, "easy", 0), stats, picker=weak)
    )
    assert len(samples) == 3 and len(stats.picks) == 2
    assert not any(p.success for p in stats.picks)
    assert all(len(s.objects) == SMALL["easy"] for s in samples)  # nothing left the scene
    assert stats.picks[0].target != stats.picks[1].target


def test_the_physics_labeller_replays_pick_rollouts():
    from labelkit.physics.labeller import check_replay, replay

    cfg = small_cfg(rollout_mode="pick")
    seed = scene_seed(4, "moderate", 0)
    samples = list(generate_scene_samples(cfg, "moderate", 0, seed, picker=picker_for(cfg)))
    replayed = dict(replay(cfg, "moderate", seed, [0, 1, 2]))
    assert sorted(replayed) == [0, 1, 2]
    for s in samples:
        ann = {"sample_id": s.sample_id, "objects": [o.to_dict() for o in s.objects]}
        check_replay(replayed[s.step], ann)  # raises ReplayMismatch on another state


def _generate(**sim) -> dict:
    """A ``[generate]`` table of a small pick-free build, its sim keys replaced by ``sim``."""
    return {"seed": 3, "sim": {"width": W, "height": H, "renderer": "tiny", **sim}}


def _lineage(data: dict) -> str:
    from labelkit.config import load_config
    from labelkit.manifest import lineage_hash
    from labelkit.stages.generate import GenerateConfig

    return lineage_hash(config_hash(load_config(GenerateConfig, data)), {})


def _patch_default(monkeypatch, cls, name: str, value) -> None:
    """Change the default of dataclass field ``name`` of ``cls``, as a new labelkit would."""
    import dataclasses

    names = [f.name for f in dataclasses.fields(cls) if f.init]
    defaults = list(cls.__init__.__defaults__)
    assert len(defaults) == len(names)  # every field has a default
    defaults[names.index(name)] = value
    monkeypatch.setattr(cls.__init__, "__defaults__", tuple(defaults))


def test_a_changed_pick_default_changes_the_lineage_of_a_pick_rollout(monkeypatch):
    from labelkit.picking.config import RolloutPickConfig

    picking, teleport = _generate(rollout_mode="pick"), _generate()
    before = _lineage(picking), _lineage(teleport)
    _patch_default(monkeypatch, RolloutPickConfig, "seal_radius", 0.009)
    assert RolloutPickConfig().seal_radius == 0.009  # the patch took
    after = _lineage(picking), _lineage(teleport)
    assert after[0] != before[0]  # the pick rollout's states change: so does its lineage
    assert after[1] == before[1]  # a teleport rollout never picks: its folders stay valid


def test_the_generate_pick_table_is_typed_and_reaches_the_picker():
    from labelkit.config import ConfigError, load_config
    from labelkit.stages.generate import GenerateConfig

    data = _generate(rollout_mode="pick")
    data["pick"] = {"seal_radius": 0.009, "settle": {"settle_hold_steps": 30}}
    cfg = load_config(GenerateConfig, data)
    picker = picker_for(cfg.sim, cfg.pick)
    assert picker.pick.seal_radius == 0.009 and picker.sim.settle_hold_steps == 30
    assert _lineage(data) != _lineage(_generate(rollout_mode="pick"))
    # unused under teleport: set or not, the hash stays
    teleport = _generate()
    teleport["pick"] = {"seal_radius": 0.009}
    assert _lineage(teleport) == _lineage(_generate())
    with pytest.raises(ConfigError, match=r"pick\.seal_radios"):
        load_config(GenerateConfig, {**data, "pick": {"seal_radios": 0.01}})
    with pytest.raises(ConfigError, match=r"pick\.seal_radius"):
        load_config(GenerateConfig, {**data, "pick": {"seal_radius": 0.5}})


def test_the_manifest_and_the_card_record_the_pick_settings_of_a_pick_rollout(tmp_path):
    from labelkit.card_sections import rollout_pick_lines
    from labelkit.config import load_config, to_dict
    from labelkit.manifest import init_manifest
    from labelkit.stages.aggregate import rollout_pick_settings
    from labelkit.stages.generate import GenerateConfig

    for mode in ("pick", "teleport"):
        cfg = load_config(
            GenerateConfig, {**_generate(rollout_mode=mode), "pick": {"seal_radius": 0.009}}
        )
        init_manifest(tmp_path / mode, "generate", to_dict(cfg), config_hash(cfg), 1)
    picked = rollout_pick_settings(tmp_path / "pick")
    assert picked["seal_radius"] == 0.009 and picked["settle"]["settle_hold_steps"] == 24
    assert rollout_pick_settings(tmp_path / "teleport") == {}  # set but never used
    (line,) = rollout_pick_lines(picked)
    assert "`seal_radius = 0.009`" in line and "`settle.settle_hold_steps = 24`" in line
    assert rollout_pick_lines({}) == []
