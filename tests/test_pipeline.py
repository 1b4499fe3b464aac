"""End to end: generate -> annotate -> label -> aggregate on tiny scenes, through the CLI.

Also: bad input exits 2 and writes nothing; determinism of the whole export; the
build resumes after kill -9 with a byte-identical result; a failing shard is reported
and retried; a changed config is refused; the Ray executor builds the same bytes.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from schemas.io import iter_samples, shard_files
from tests.fixtures import copy_build, digest_tree, labelkit, tiny_config

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def built(tiny_build, tmp_path_factory) -> Path:
    return copy_build(tiny_build, tmp_path_factory.mktemp("build") / "out")


def test_build_writes_every_stage_and_the_card(built: Path):
    for stage in ("generate", "annotate", "label", "benchmark"):
        assert (built / stage / "manifest.json").is_file(), stage
    card = (built / "benchmark" / "README.md").read_text()
    samples = list(iter_samples(built / "benchmark"))
    assert len(samples) == 6
    splits = {s.split for s in samples}
    assert splits == {"train", "val"}
    val = [s for s in samples if s.split == "val"]
    assert len(val) == 2
    # the split is by scene: no scene in both splits
    scenes = {sp: {s.scene_id for s in samples if s.split == sp} for sp in splits}
    assert not scenes["train"] & scenes["val"]
    assert f"samples: **{len(samples)}**" in card
    assert "labels: 18" in card or "18 labels" in card, card[card.find("## Labels") :][:400]
    for s in samples:
        ids = sorted(o.id for o in s.objects)
        assert sorted(s.order) == ids
        assert len(s.labels) == 3 and all(lb.simulated for lb in s.labels)
        assert len(s.order_scores) == len(s.objects)
        assert all(o.attributes is not None for o in s.objects)
        mask_ids = set(np.unique(s.instances).tolist()) - {0}
        assert mask_ids <= set(ids)


def test_partitioned_by_split_and_difficulty(built: Path):
    files = [f.relative_to(built / "benchmark" / "data") for f in shard_files(built / "benchmark")]
    parts = {(f.parts[0], f.parts[1]) for f in files}
    assert ("train", "easy") in parts and all(p[0] in ("train", "val") for p in parts)


def test_info_and_show(built: Path, tmp_path, capsys):
    assert labelkit("info", built) == 0
    text = capsys.readouterr().out
    assert "stage            generate" in text and "stage            aggregate" in text
    stages = [line.split()[1] for line in text.splitlines() if line.startswith("  stage  ")]
    assert stages == ["generate", "annotate", "label", "aggregate"]  # pipeline order
    (splits,) = [line for line in text.splitlines() if line.startswith("  splits ")]
    assert splits.split(None, 1)[1].startswith("train 4 (") and "; val 2 (" in splits
    sample_id = next(iter_samples(built / "benchmark", images=False)).sample_id
    png = tmp_path / "s.png"
    assert labelkit("show", built / "benchmark", sample_id, "--out", png) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_rebuild_is_skipped_and_identical(built: Path, tmp_path, capsys):
    before = digest_tree(built)
    cfg = tiny_config(tmp_path)
    assert labelkit("build", cfg, "--out", built, "--workers", "1") == 0
    assert digest_tree(built) == before


def test_stage_commands_match_build(built: Path, tmp_path):
    cfg = tiny_config(tmp_path)
    out = tmp_path / "stages"
    assert labelkit("generate", cfg, "--out", out / "generate") == 0
    assert labelkit("annotate", out / "generate", cfg, "--out", out / "annotate") == 0
    assert labelkit("label", out / "annotate", cfg, "--out", out / "label") == 0
    assert labelkit("aggregate", out / "label", cfg, "--out", out / "benchmark") == 0
    assert digest_tree(out) == digest_tree(built)


def test_changed_config_is_refused(built: Path, tmp_path, capsys):
    cfg = tiny_config(tmp_path, easy=2)
    before = digest_tree(built)
    assert labelkit("build", cfg, "--out", built) == 2
    assert "Use another --out folder" in capsys.readouterr().err
    assert digest_tree(built) == before


@pytest.mark.parametrize(
    "override, message",
    [
        ("generate.sim.widht=3", "unknown key 'sim.widht'"),
        ("generate.samples.easy=-1", "samples.easy: must be a count >= 0"),
        ('generate.sim.object_set="lego"', "object_set"),
        ('generate.sim.object_set="ycb"', "mesh_dir"),
    ],
)
def test_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, override, message):
    cfg = tiny_config(tmp_path)
    out = tmp_path / "out"
    assert labelkit("build", cfg, "--out", out, "--set", override) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_missing_mesh_folder_names_the_path(tmp_path, capsys):
    cfg = tiny_config(tmp_path)
    out = tmp_path / "g"
    rc = labelkit(
        "generate",
        cfg,
        "--out",
        out,
        "--set",
        'sim.object_set="ycb"',
        "--set",
        'sim.mesh_dir="/no/such/dir"',
    )
    assert rc == 2
    assert "/no/such/dir" in capsys.readouterr().err
    assert not out.exists()


def test_unknown_key_in_file(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[generate]\nsamplez = 3\n")
    assert labelkit("generate", cfg, "--out", tmp_path / "g") == 2
    err = capsys.readouterr().err
    assert "bad.toml [generate]: unknown key 'samplez'" in err


def test_failed_shard_is_reported_and_retried(tmp_path, monkeypatch, capsys):
    import labelkit.stages.annotate as annotate

    cfg = tiny_config(tmp_path, easy=4, moderate=0)
    out = tmp_path / "out"
    real = annotate.shard_rows

    def flaky(cfg_, plan, index, stats):
        if index == 1:
            raise RuntimeError("injected failure in shard 1")
        yield from real(cfg_, plan, index, stats)

    monkeypatch.setattr(annotate, "shard_rows", flaky)
    # the injected failure lives in this process: let the pool's worker inherit it
    monkeypatch.setattr("labelkit.executors.POOL_START_METHOD", "fork")
    assert labelkit("build", cfg, "--out", out, "--workers", "1") == 1
    text = capsys.readouterr().out
    assert "shard 1 failed: RuntimeError: injected failure in shard 1" in text
    assert "rerun the same command" in text
    assert not (out / "benchmark").exists()
    monkeypatch.setattr(annotate, "shard_rows", real)
    assert labelkit("build", cfg, "--out", out, "--workers", "1") == 0
    assert (out / "benchmark" / "README.md").is_file()


def _build_cmd(cfg: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "labelkit.cli", "build", str(cfg), "--out", str(out), *extra]


def _kill_and_resume(cfg: Path, out: Path, delays: list[float], extra: tuple[str, ...]) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for delay in delays:
        proc = subprocess.Popen(
            _build_cmd(cfg, out, *extra),
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        time.sleep(delay)
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)  # the driver and its workers, as a crash would
        proc.wait()
    done = subprocess.run(_build_cmd(cfg, out, *extra), env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr


def test_kill9_then_resume_is_byte_identical(built: Path, tmp_path):
    cfg = tiny_config(tmp_path)
    out = tmp_path / "killed"
    rng = np.random.default_rng(0)
    _kill_and_resume(cfg, out, list(rng.uniform(1.5, 6.0, size=3)), ("--workers", "2"))
    assert digest_tree(out) == digest_tree(built)
    ids = [s.sample_id for s in iter_samples(out / "benchmark", images=False)]
    assert len(ids) == len(set(ids)) == 6


@pytest.mark.ray
def test_ray_executor_builds_the_same_bytes(built: Path, tmp_path):
    pytest.importorskip("ray")
    cfg = tiny_config(tmp_path)
    out = tmp_path / "ray"
    _kill_and_resume(cfg, out, [8.0], ("--executor", "ray", "--workers", "2"))
    assert digest_tree(out) == digest_tree(built)


@pytest.mark.timeout(240)
def test_egl_build_in_worker_processes(tmp_path):
    """The default renderer through the process pool (a parent holding an EGL context
    once made forked workers hang on their first render)."""
    cfg = tiny_config(tmp_path, easy=2, moderate=0, renderer="auto")
    out = tmp_path / "egl"
    assert labelkit("build", cfg, "--out", out, "--workers", "2", "--stages", "generate") == 0
    assert len(list(iter_samples(out / "generate", images=False))) == 2


@pytest.mark.ray
@pytest.mark.timeout(300)
def test_demo_config_builds_with_ray(tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "demo-ray"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cmd = _build_cmd(REPO / "configs" / "demo.toml", out, "--executor", "ray", "--workers", "2")
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "benchmark:" in done.stdout
    assert len(list(iter_samples(out / "benchmark", images=False))) == 12


def test_plan_of_the_paper_config(capsys):
    assert (
        labelkit("build", REPO / "configs" / "ordermind-sim.toml", "--out", "/tmp/never", "--plan")
        == 0
    )
    text = capsys.readouterr().out
    assert "samples       163222" in text
    assert "val 1500" in text
    assert not Path("/tmp/never").exists()


def test_manifest_records_renderer_and_inputs(built: Path):
    gen = json.loads((built / "generate" / "manifest.json").read_text())
    assert gen["renderer"] == "tiny"
    ann = json.loads((built / "annotate" / "manifest.json").read_text())
    assert ann["inputs"]["scenes"] == "../generate"  # relative: the folder can move


def test_build_with_egl_prints_no_vendor_line(tmp_path):
    """The EGL plugin's C-level prints ("ven = ...") never reach a user's terminal."""
    import os
    import subprocess
    import sys

    root = str(Path(__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}
    cfg = tiny_config(tmp_path, easy=2, moderate=0, renderer="auto")
    cmd = [sys.executable, "-m", "labelkit.cli", "build", str(cfg), "--out", str(tmp_path / "o")]
    done = subprocess.run([*cmd, "--workers", "1"], capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr[-500:]
    assert "build summary" in done.stdout
    assert "ven =" not in done.stdout + done.stderr


def _real_frame_with_a_speck(root: Path) -> Path:
    """One 96 x 72 real frame: three boxes on a table plane at 0.8 m and a 15-pixel mask
    (id 17) too small to fit."""
    import cv2

    frame = root / "frames" / "f00"
    frame.mkdir(parents=True)
    w, h = 96, 72
    cv2.imwrite(
        str(frame / "rgb.png"), np.random.default_rng(0).integers(0, 255, (h, w, 3), np.uint8)
    )
    depth = np.full((h, w), 0.8, np.float32)
    masks = np.zeros((h, w), np.uint16)
    for i, (r, c, height) in enumerate([(10, 10, 0.05), (10, 55, 0.08), (40, 30, 0.04)]):
        depth[r : r + 18, c : c + 22] = 0.8 - height
        masks[r : r + 18, c : c + 22] = i + 1
    masks[64:67, 4:9] = 17
    depth[64:67, 4:9] = 0.79
    cv2.imwrite(str(frame / "depth.png"), np.round(depth / 1e-3).astype(np.uint16))
    cv2.imwrite(str(frame / "masks.png"), masks)
    k = {"fx": 90.0, "fy": 90.0, "cx": 47.5, "cy": 35.5}
    (root / "frames" / "intrinsics.json").write_text(json.dumps(k))
    return root / "frames"


def test_real_frame_with_an_unfittable_object_gives_a_benchmark(tmp_path, capsys):
    from schemas.io import read_table

    frames = _real_frame_with_a_speck(tmp_path)
    out = tmp_path / "o"
    assert labelkit("generate", "--out", out / "gen", "--from-real", frames) == 0
    assert labelkit("annotate", out / "gen", "--out", out / "ann") == 0
    (ann,) = read_table(out / "ann").to_pylist()
    assert 17 not in ann["sph_order"] and sorted(ann["sph_order"]) == [1, 2, 3]
    capsys.readouterr()
    assert labelkit("label", out / "ann", "--out", out / "lab", "--provider", "offline") == 0
    assert "unfitted 1, labels 5, valid 5" in capsys.readouterr().out
    assert labelkit("aggregate", out / "lab", "--out", out / "bench") == 0
    (sample,) = iter_samples(out / "bench")
    assert sorted(sample.order) == [1, 2, 3]  # 17 is left out of the order ...
    assert np.isnan(sample.order_scores[[o.id for o in sample.objects].index(17)])
    card = (out / "bench" / "README.md").read_text()
    assert "samples: **1**" in card  # ... not the sample
    assert "figures/depth_instances_preview.png" in card and "colourises" in card
    assert (out / "bench" / "figures" / "depth_instances_preview.png").is_file()
    assert not (out / "bench" / "manifest.lock").exists()  # no part of the export
    assert labelkit("show", out / "bench", "--out", tmp_path / "s.png") == 0
    import cv2

    from labelkit.show import MIN_SHOW_WIDTH

    shown = cv2.imread(str(tmp_path / "s.png"))
    factor = -(-MIN_SHOW_WIDTH // 96)  # a 96 px frame is drawn 8x: numbers stay readable
    header = shown.shape[0] - 72 * factor
    assert shown.shape[1] == 2 * 96 * factor  # labelled, with boxes: ranks | ids beside
    assert 20 < header < 80 and (shown[:header] < 128).any()  # the title and legend strip
    assert labelkit("show", out / "bench", "--no-beside", "--out", tmp_path / "one.png") == 0
    assert cv2.imread(str(tmp_path / "one.png")).shape[1] == 96 * factor


def _one_error(capsys, *needles: str) -> None:
    """stderr holds one error line (beside any progress bar), with every ``needles``."""
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if "error:" in line]
    assert "Traceback" not in err and len(lines) == 1, err
    assert all(n in lines[0] for n in needles), lines[0]


def test_no_valid_label_exits_2_at_label_and_aggregate(tmp_path, capsys, monkeypatch):
    """An annotate folder written when unfitted objects stayed in the SPH order, with a
    labeller that ranks every id it is shown: the labels name id 17, which has no fit."""
    from labelkit.stages import label

    frames = _real_frame_with_a_speck(tmp_path)
    out = tmp_path / "o"
    assert labelkit("generate", "--out", out / "gen", "--from-real", frames) == 0
    assert labelkit("annotate", out / "gen", "--out", out / "ann") == 0
    monkeypatch.setattr(label, "reference_order", lambda ann, described: [*ann["sph_order"], 17])
    capsys.readouterr()
    assert labelkit("label", out / "ann", "--out", out / "lab", "--provider", "offline") == 2
    _one_error(capsys, "0 of 5 labels valid", "unknown ids [17]", "id 17: no fit")
    assert labelkit("aggregate", out / "lab", "--out", out / "bench") == 2
    _one_error(capsys, "0 of 5 labels valid")
    assert not (out / "bench").exists()  # refused before anything is written


def test_aggregate_of_no_sample_and_show_of_an_empty_benchmark_exit_2(tmp_path, capsys):
    frames = _real_frame_with_a_speck(tmp_path)
    out = tmp_path / "o"
    assert labelkit("generate", "--out", out / "gen", "--from-real", frames) == 0
    assert labelkit("annotate", out / "gen", "--out", out / "ann") == 0
    assert labelkit("label", out / "ann", "--out", out / "lab", "--provider", "offline") == 0
    capsys.readouterr()  # every sample excluded: its labels do not all agree
    args = ["--set", "fusion.min_agreement=1.0", "--set", 'fusion.low_agreement="exclude"']
    assert labelkit("aggregate", out / "lab", "--out", out / "bench", *args) == 2
    _one_error(capsys, "0 of 1 samples exported", "1 excluded by low label agreement")
    assert not (out / "bench" / "README.md").exists()
    assert labelkit("show", out / "bench", "--out", tmp_path / "s.png") == 2
    _one_error(capsys, "holds no samples", "1 excluded")
    assert not (tmp_path / "s.png").exists()
    assert labelkit("view", out / "bench", "--out", tmp_path / "v.rrd") == 2
    _one_error(capsys, "holds no samples", "labelkit view")
    assert not (tmp_path / "v.rrd").exists()
