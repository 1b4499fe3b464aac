"""Rerun recordings: ``labelkit view`` of every stage folder and ``eval --record``.

Every recording is read back with Rerun's own RRD reader (``rerun.chunk.RrdReader``,
through ``labelkit.viz.read``), never with labelkit's writer code.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rerun", reason="the viz extra (rerun-sdk) is not installed")

from generators.bullet import BulletClient  # noqa: E402
from generators.sim.config import SimConfig  # noqa: E402
from labelkit.cli import main  # noqa: E402
from labelkit.closed_loop.config import EvalConfig  # noqa: E402
from labelkit.closed_loop.run import EpisodeTask, recording_path, run_one  # noqa: E402
from labelkit.closed_loop.scenes import BoxScenes, stacked_boxes  # noqa: E402
from labelkit.config import load_config  # noqa: E402
from labelkit.picking.config import PickConfig, SimSettings  # noqa: E402
from labelkit.viz.config import RecordConfig, ViewConfig  # noqa: E402
from labelkit.viz.read import timeline_contents, timeline_values  # noqa: E402
from labelkit.viz.samples import depth_points, log_sample, physics_outcomes  # noqa: E402
from labelkit.viz.sources import ViewRow  # noqa: E402
from schemas.io import iter_samples  # noqa: E402
from schemas.records import FitQuality, ObjectRecord, Sample  # noqa: E402

CONFIG = """
[generate]
seed = 5
scenes_per_shard = 1
samples = { easy = 2, moderate = 2 }

[generate.sim]
width = 64
height = 48
renderer = "tiny"
states_per_scene = 2
difficulty_objects = { easy = 5, moderate = 6, hard = 8 }

[label]
[[label.labelers]]
name = "offline"
provider = "offline"
samples = 2

[[label.labelers]]
name = "physics"
provider = "physics"
samples = 1

[label.physics]
top_m = 2
random_m = 1
audit_k = 1

[aggregate]
val_samples = 0

[build]
workers = 1
"""


def labelkit(*args) -> int:
    return main([str(a) for a in args])


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("viz")
    cfg = tmp / "viz.toml"
    cfg.write_text(CONFIG)
    assert labelkit("build", cfg, "--out", tmp / "out", "--workers", "1") == 0
    return tmp / "out"


def _boxes(entities: dict) -> dict[str, int]:
    return {
        e: c["Boxes3D:half_sizes"]
        for e, c in entities.items()
        if e.startswith("/world/objects/") and "Boxes3D:half_sizes" in c
    }


def test_view_of_the_benchmark_has_each_sample_box_image_and_cloud(built: Path, tmp_path, capsys):
    out = tmp_path / "bench.rrd"
    assert labelkit("view", built / "benchmark", "--out", out) == 0
    assert "4 samples" in capsys.readouterr().out
    samples = list(iter_samples(built / "benchmark"))
    contents = timeline_contents(out, "sample")
    assert sorted(contents) == list(range(len(samples)))
    for k, s in enumerate(samples):
        ents = contents[k]
        boxes = _boxes(ents)
        assert sorted(boxes) == sorted(f"/world/objects/{o.id}" for o in s.objects)
        assert set(boxes.values()) == {1}  # one box per object
        assert ents["/world/camera/rgb"]["EncodedImage:blob"] == 1
        assert ents["/world/camera/depth"]["DepthImage:buffer"] == 1
        assert ents["/world/camera/instances"]["SegmentationImage:buffer"] == 1
        assert ents["/world/camera"]["Pinhole:image_from_camera"] == 1
        valid = int((s.depth[::2, ::2] > 0).sum())
        assert ents["/world/points"]["Points3D:positions"] == valid > 0
        assert ents["/world/order"]["Arrows3D:vectors"] == len(s.order) - 1
        tried = physics_outcomes(s)
        assert tried, "the physics labeller's outcomes are in the benchmark's labels"
        physics = {
            e for e, c in ents.items() if e.startswith("/world/physics/") and "Boxes3D:colors" in c
        }
        assert physics == {f"/world/physics/{o['id']}" for o in tried}
    # the per-object components: priors and each labeller's rank, as text and values
    first = samples[0]
    oid = first.order[0]
    text = dict(timeline_values(out, f"/world/objects/{oid}", "labels", "sample"))[0]
    assert "offline#0:" in str(text) and "physics#0: 1" in str(text)
    rank = dict(timeline_values(out, f"/world/objects/{oid}", "consensus_rank", "sample"))[0]
    assert rank == [1]
    priors = dict(timeline_values(out, f"/world/objects/{oid}", "priors", "sample"))[0]
    assert "tilt" in str(priors)


def test_view_reads_generate_annotate_and_label_folders(built: Path, tmp_path):
    for stage, has_order in (("generate", False), ("annotate", True), ("label", True)):
        out = tmp_path / f"{stage}.rrd"
        assert labelkit("view", built / stage, "--out", out) == 0, stage
        contents = timeline_contents(out, "sample")
        assert len(contents) == 4, stage
        ents = contents[0]
        assert _boxes(ents), stage
        assert ("Arrows3D:vectors" in ents.get("/world/order", {})) == has_order, stage
        physics = [e for e, c in ents.items() if e.startswith("/world/physics/") and len(c) > 1]
        assert bool(physics) == (stage == "label"), stage


def test_view_default_output_and_a_subset_of_samples(built: Path):
    ids = [s.sample_id for s in iter_samples(built / "benchmark", images=False)]
    assert labelkit("view", built / "benchmark", ids[2], ids[0]) == 0
    out = built / "benchmark.rrd"  # next to the folder
    contents = timeline_contents(out, "sample")
    assert len(contents) == 2
    out.unlink()


def test_view_bad_input_exits_2_and_writes_nothing(built: Path, tmp_path, capsys):
    out = tmp_path / "x.rrd"
    assert labelkit("view", built / "benchmark", "sim-easy-s9999999-t00", "--out", out) == 2
    err = capsys.readouterr().err
    assert "no sample 'sim-easy-s9999999-t00'" in err and "Traceback" not in err
    assert labelkit("view", tmp_path / "missing", "--out", out) == 2
    assert labelkit("view", built, "--out", out) == 2  # a build folder, not a stage folder
    assert "give one of its stage folders" in capsys.readouterr().err
    assert labelkit("view", built / "benchmark", "--out", tmp_path / "x.png") == 2
    assert labelkit("view", built / "benchmark", "--point-stride", "0", "--out", out) == 2
    assert not out.exists() and not list(tmp_path.glob(".*tmp"))


def test_depth_points_back_project_into_the_world() -> None:
    k = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    t = np.eye(4)
    t[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking straight down from z = 1
    t[2, 3] = 1.0
    depth = np.full((48, 64), 0.8, np.float32)
    depth[0, 0] = 0.0  # missing
    pts, pix = depth_points(depth, k, t, stride=1)
    assert len(pts) == 48 * 64 - 1
    np.testing.assert_allclose(pts[:, 2], 0.2, atol=1e-6)  # 0.8 m below the camera
    row, col = pix[-1]
    np.testing.assert_allclose(pts[-1, :2], [(col - 32) / 50 * 0.8, -(row - 24) / 50 * 0.8], 1e-6)
    assert len(depth_points(depth, k, t, stride=2, max_depth=0.5)[0]) == 0


def _real_sample() -> Sample:
    good = FitQuality(0.9, 0.002, 0.95, 400, "")
    bad = FitQuality(0.1, 0.02, 0.2, 12, "too few points")
    objects = [
        ObjectRecord(
            i,
            "box",
            (0.1 * i, 0.0, 0.02),
            (0, 0, 0, 1),
            (0, 0, 0),
            (0.05, 0.04, 0.04),
            (0.1 * i, 0.0, 0.98),
            (0, 0, 4, 4),
            16,
            1.0,
            fit_quality=fq,
        )  # fmt: skip
        for i, fq in ((1, good), (2, bad))
    ]
    return Sample(
        "real-easy-s0000000-t00-f", "real-easy-s0000000", 0, "real", "easy", "", 0,
        np.zeros((8, 8, 3), np.uint8), np.full((8, 8), 0.9, np.float32),
        np.zeros((8, 8), np.uint16), np.array([[8.0, 0, 4], [0, 8.0, 4], [0, 0, 1]]),
        np.eye(4), np.zeros(7), objects,
    )  # fmt: skip


def test_real_frames_carry_their_fit_flags(tmp_path) -> None:
    import rerun as rr

    from schemas.codec import encode_png

    s = _real_sample()
    out = tmp_path / "real.rrd"
    rec = rr.RecordingStream("labelkit-test", recording_id="real")
    rec.save(out)
    log_sample(rec, 0, ViewRow(s, encode_png(s.rgb), "annotate"), ViewConfig())
    rec.flush()
    rec.disconnect()
    ok = dict(timeline_values(out, "/world/objects/1", "fit_ok", "sample"))[0]
    bad = dict(timeline_values(out, "/world/objects/2", "fit_reason", "sample"))[0]
    assert ok == [True] and bad == ["too few points"]
    label = dict(timeline_values(out, "/world/objects/2", "Boxes3D:labels", "sample"))[0]
    assert "fit: too few points" in label[0]
    doc = dict(timeline_values(out, "/sample", "TextDocument:text", "sample"))[0]
    assert "## Fit flags" in doc[0]


def _eval_cfg(**record) -> tuple[EvalConfig, BoxScenes]:
    cfg = EvalConfig(
        policies=["sph"],
        difficulties=["easy"],
        episodes=2,
        progress=False,
        scene=SimConfig(width=64, height=48, renderer="tiny"),
        pick=PickConfig(lift_height=0.15, lift_above_pile=0.05),
        sim=SimSettings(settle_min_steps=120),
        record=RecordConfig(**record),
    )
    specs = [stacked_boxes(np.random.default_rng(s), 2, 2, offset=0.07) for s in range(2)]
    return cfg, BoxScenes({"easy": specs}, cfg.scene)


def test_episode_recording_has_one_entry_per_attempt_and_the_same_log(tmp_path) -> None:
    plain_cfg, scenes = _eval_cfg()
    cfg, _ = _eval_cfg(enabled=True, episodes=1, every_steps=20)
    task = EpisodeTask("sph", "easy", 0, frames=False)
    plain, _ = run_one(plain_cfg, scenes, task, tmp_path / "plain")
    recorded, _ = run_one(cfg, scenes, task, tmp_path / "rec")
    assert recorded.log_bytes() == plain.log_bytes()
    assert not (tmp_path / "plain" / "recordings").exists()
    path = recording_path(tmp_path / "rec", task)
    assert path.is_file() and not list(path.parent.glob(".*tmp"))
    attempts = [r for r in recorded.records if r["event"] == "attempt"]
    entries = timeline_values(path, "/episode/attempts", "TextLog:text", "attempt")
    assert [t for t, _ in entries] == list(range(len(attempts)))
    assert f"object {attempts[0]['target']} -> {attempts[0]['outcome']}" in entries[0][1][0]
    sr = timeline_values(path, "/metrics/sr", "Scalars:scalars", "attempt")
    assert len(sr) == len(attempts)
    assert sr[-1][1][0] == pytest.approx(recorded.metrics.sr)
    left = timeline_values(path, "/metrics/objects_left", "Scalars:scalars", "attempt")
    n0 = recorded.records[0]["n0"]
    removed = sum(len(a["residuals"]) for a in attempts)
    assert left[-1][1][0] == n0 - recorded.metrics.succ - removed
    steps = timeline_contents(path, "step")
    assert len(steps) > 10  # subsampled physics steps
    assert max(steps) % 20 == 0
    first = steps[min(steps)]
    assert first["/world/objects"]["Boxes3D:half_sizes"] == 4  # every object's box
    plans = timeline_values(path, "/episode/plans", "TextLog:text", "attempt")
    assert len(plans) == sum(r["event"] == "plan" for r in recorded.records)
    assert "/world/cup" in steps[max(steps)]
    # the second episode is beyond record.episodes = 1
    second, _ = run_one(cfg, scenes, EpisodeTask("sph", "easy", 1, False), tmp_path / "rec")
    assert not recording_path(tmp_path / "rec", EpisodeTask("sph", "easy", 1, False)).exists()


def test_record_config_is_an_eval_table_and_validates() -> None:
    cfg = load_config(EvalConfig, None, overrides=["record.enabled=true", "record.episodes=3"])
    assert cfg.record.records(2) and not cfg.record.records(3)
    assert not EvalConfig().record.records(0)
    with pytest.raises(ValueError, match="every_steps"):
        RecordConfig(every_steps=0)


def test_bullet_step_hook_counts_and_goes_away() -> None:
    calls: list[int] = []
    with BulletClient("tiny") as client:
        client.on_step(calls.append, every=3)
        for _ in range(7):
            client.stepSimulation()
        client.on_step(None)
        client.stepSimulation()
    assert calls == [3, 6]


class _Believing:
    """A privileged test policy whose plan believes every box 2 cm off its true centre."""

    name = "believing"
    privileged = True
    uses_image = False

    def plan(self, obs, rng):
        from labelkit.picking.targets import Target

        o = obs.objects
        return [Target(o.centers[k] + [0.02, 0.0, 0.0], o.quats[k], o.extents[k], int(i))
                for k, i in enumerate(o.ids)]  # fmt: skip


def test_believed_boxes_are_drawn_beside_the_true_ones(tmp_path) -> None:
    from labelkit.closed_loop.episode import run_episode
    from labelkit.picking.world import BoxSpec, build_box_world
    from labelkit.viz.episode import EpisodeRecorder

    cfg, _ = _eval_cfg()
    specs = [BoxSpec(i + 1, (-0.1 + 0.2 * i, 0.1, 0.02), (0.113, 0.0897, 0.0383)) for i in range(2)]
    path = tmp_path / "b.rrd"
    with BulletClient("tiny") as client, EpisodeRecorder(path, cfg.record, {"policy": "b"}) as rec:
        world = build_box_world(client, specs, cfg.scene)
        result = run_episode(world, _Believing(), cfg, np.random.default_rng(0), {}, "e", None, rec)
    assert result.metrics.succ == 2
    believed = timeline_values(path, "/world/believed", "Boxes3D:centers", "attempt")
    truth = timeline_values(path, "/world/objects", "Boxes3D:centers", "attempt")
    assert len(believed) == 2 and len(believed[0][1]) == 2  # one plan per pick, both boxes
    first_truth = next(v for t, v in truth if t == 0)
    np.testing.assert_allclose(
        np.array(believed[0][1])[:, 0], np.array(first_truth)[:, 0] + 0.02, atol=1e-3
    )


def test_spawn_opens_the_file_in_the_viewer_on_path(tmp_path, monkeypatch) -> None:
    import sys

    from labelkit.viz.samples import spawn_viewer

    marker = tmp_path / "opened"
    fake = tmp_path / "bin" / "rerun"
    fake.parent.mkdir()
    fake.write_text(f'#!/bin/sh\necho "$1" > {marker}\n')
    fake.chmod(0o755)
    monkeypatch.setenv("PATH", str(fake.parent))
    text, proc = spawn_viewer(tmp_path / "x.rrd")
    assert text.startswith("opened") and proc.wait(timeout=30) == 0
    assert marker.read_text().strip() == str(tmp_path / "x.rrd")
    monkeypatch.setenv("PATH", str(tmp_path / "nothing"))
    monkeypatch.setattr(sys, "executable", str(tmp_path / "python"))
    assert spawn_viewer(tmp_path / "x.rrd") == (
        "no `rerun` viewer on PATH; open the file on https://app.rerun.io",
        None,
    )


def test_recording_settings_do_not_change_study_cells() -> None:
    from labelkit.config import to_dict
    from labelkit.studies.library import RUN_ONLY_EVAL_FIELDS, settings_hash
    from labelkit.studies.replanning import config_digest

    plain, recorded = EvalConfig(), EvalConfig(record=RecordConfig(enabled=True, episodes=2))
    assert config_digest(plain) == config_digest(recorded)
    protocol = lambda c: {k: v for k, v in to_dict(c).items() if k not in RUN_ONLY_EVAL_FIELDS}  # noqa: E731
    assert settings_hash(protocol(plain)) == settings_hash(protocol(recorded))


def test_each_sample_carries_its_id_and_the_camera_view_shows_the_rgb_alone(built: Path, tmp_path):
    import rerun.blueprint as rrb

    from labelkit.viz.samples import camera_views

    out = tmp_path / "bench.rrd"
    assert main(["view", str(built / "benchmark"), "--out", str(out)]) == 0
    ids = [s.sample_id for s in iter_samples(built / "benchmark", images=False)]
    logged = timeline_values(out, "/sample", "sample_id", "sample")
    assert [(t, v) for t, v in logged] == [(k, [sid]) for k, sid in enumerate(ids)]
    first, *others = camera_views(rrb)
    assert first.origin == "world/camera" and first.contents == ["$origin/rgb"]  # unobscured
    assert {c for v in others for c in v.contents} >= {"$origin/depth", "$origin/instances"}
