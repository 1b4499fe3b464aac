"""The model studies end to end on a tiny recipe: build, train, closed loop, tables; reruns reuse cells."""

import json
from pathlib import Path

import pytest

pytest.importorskip("torch")
pytest.importorskip("pybullet")

from labelkit.cli import main  # noqa: E402

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "study-tiny.toml"


def labelkit(*args) -> int:
    return main([str(a) for a in args])


@pytest.fixture(scope="module")
def study_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("study")
    assert labelkit("study", "main", CONFIG, "--out", out) == 0
    return out


def test_main_study_writes_table1_in_every_format(study_dir, capsys):
    for ext in ("md", "csv", "json", "png"):
        assert (study_dir / f"table1.{ext}").is_file()
    rows = json.loads((study_dir / "table1.json").read_text())["rows"]
    assert [r["Framework"] for r in rows] == [  # the paper's sections: heuristic, privileged
        "Fit+SPH", "GT+SPH", "GT+random", "GT+distance", "OrderMind (privileged)",
    ]  # fmt: skip
    assert rows[-1]["easy SR (%) ↑"] != "" and rows[-1]["val tau"] != ""
    cells = sorted(p.name for p in (study_dir / "cells").glob("*.json"))
    assert any(c.startswith("train-privileged-") for c in cells)
    assert any(c.startswith("eval-model-privileged-") for c in cells)
    assert not list(study_dir.glob("*.toml"))  # the build got the typed sections, no TOML text


def test_rerun_reuses_every_cell(study_dir, capsys):
    before = {p.name: p.stat().st_mtime_ns for p in (study_dir / "cells").glob("*.json")}
    assert labelkit("study", "main", CONFIG, "--out", study_dir) == 0
    after = {p.name: p.stat().st_mtime_ns for p in (study_dir / "cells").glob("*.json")}
    assert after == before
    out = capsys.readouterr().out
    assert "TrainResult(" not in out and "Table 1" in out


def test_changed_eval_settings_make_new_cells(study_dir, capsys):
    before = {p.name for p in (study_dir / "cells").glob("eval-*.json")}
    args = ("--out", study_dir, "--set", "eval.max_attempts_factor=4.0")
    assert labelkit("study", "main", CONFIG, *args) == 0
    after = {p.name for p in (study_dir / "cells").glob("eval-*.json")}
    assert len(after - before) == len(before)  # every policy again, under a new key
    out = capsys.readouterr().out  # one line per new cell and the study table, no cell tables
    cells = [line for line in out.splitlines() if line.startswith("  eval cell ")]
    assert len(cells) == len(before) and "Table 1" in out
    for line in cells:
        assert Path(line.split(": tables in ")[1]).is_file()
    assert len(out.splitlines()) < 60, out  # 140 with every cell's tables
    trains = list((study_dir / "cells").glob("train-*.json"))
    assert len(trains) == 1  # [train] unchanged: the model is reused


def test_noise_study_trains_per_ratio_with_gt_random_reference(study_dir):
    assert labelkit("study", "noise", CONFIG, "--out", study_dir, "--mode", "flip") == 0
    rows = json.loads((study_dir / "table3.json").read_text())["rows"]
    assert [r["Noise Ratio"] for r in rows] == ["0", "0.7", "GT+random"]
    assert len(list((study_dir / "noise").glob("flip-0.7-*/manifest.json"))) == 1
    assert len(list((study_dir / "cells").glob("eval-random-*.json"))) >= 1  # shared with main


def test_study_rejects_a_bad_study_section(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(CONFIG.read_text().replace('variants = ["privileged"]', 'variants = ["tiny"]'))
    assert labelkit("study", "main", cfg, "--out", tmp_path / "o") == 2
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (("--workers", "0"), "--workers 0"),
        (("--mode", "flip"), "--mode is for the noise study"),
        (("--nproc", "0"), "--nproc 0"),
    ],
)
def test_study_flags_are_checked_before_any_work(tmp_path, capsys, extra, needle):
    assert labelkit("study", "main", CONFIG, "--out", tmp_path / "o", *extra) == 2
    assert needle in capsys.readouterr().err and not (tmp_path / "o").exists()


def test_unknown_study_is_one_line(tmp_path, capsys):
    assert labelkit("study", "label", CONFIG, "--out", tmp_path / "o") == 2
    assert "expected one of main, noise" in capsys.readouterr().err


PHYSICS_LABELER = """
[[label.labelers]]
name = "physics"
provider = "physics"
samples = 1

[label.physics]
top_m = 1
random_m = 1
audit_k = 1
"""


def test_labels_study_trains_on_offline_physics_and_fused_labels(tmp_path, capsys):
    cfg = tmp_path / "study-labels-tiny.toml"
    cfg.write_text(CONFIG.read_text() + PHYSICS_LABELER)
    out = tmp_path / "labels"
    assert labelkit("study", "labels", cfg, "--out", out) == 0
    rows = json.loads((out / "labels.json").read_text())["rows"]
    assert [r["Policy"] for r in rows] == [
        "GT+SPH", "GT+random", "OrderMind (offline labels)", "OrderMind (physics labels)",
        "OrderMind (fused labels)",
    ]  # fmt: skip
    assert all(r["easy SR (%) ↑"] != "" for r in rows)
    benches = sorted(p.name.split("-")[0] for p in (out / "bench").iterdir())
    assert benches == ["fused", "offline", "physics"]
    import pyarrow.parquet as pq

    for bench in (out / "bench").iterdir():
        kept = {
            lab["labeler"]
            for f in bench.rglob("shard-*.parquet")
            for labels in pq.read_table(f, columns=["labels"]).column("labels").to_pylist()
            for lab in labels
        }
        want = {"offline": {"offline"}, "physics": {"physics"}, "fused": {"offline", "physics"}}
        assert kept == want[bench.name.split("-")[0]]
    assert (out / "labels.png").is_file()


def test_labels_study_needs_a_physics_labeller(tmp_path, capsys):
    assert labelkit("study", "labels", CONFIG, "--out", tmp_path / "x") == 2
    assert 'provider = "physics"' in capsys.readouterr().err


def test_a_changed_aggregate_section_trains_on_the_new_benchmark(study_dir):
    import argparse

    from labelkit.studies.main import build_benchmark, load_study

    args = argparse.Namespace(name="main", config=CONFIG, out=study_dir,
                              overrides=["aggregate.split_seed=7"], workers=None)  # fmt: skip
    study = load_study(args)
    bench = build_benchmark(study)
    assert bench.name.startswith("benchmark@") and (bench / "manifest.json").is_file()
    assert study.benchmark == bench


TRAY = """
object_set = "generalisation"
support = "tray"
fov_y_deg = 80.0
"""


def test_generalisation_study_writes_table10_with_gaps_and_a_reference_row(tmp_path, capsys):
    text = CONFIG.read_text() + PHYSICS_LABELER
    text = text.replace("[generate.sim]\n", "[generate.sim]\n" + TRAY)
    text = text.replace("[eval.scene]\n", "[eval.scene]\n" + TRAY)
    text = text.replace(
        "[study]\n",
        "[study]\nreference_scene = { width = 64, height = 48, "
        'renderer = "tiny", difficulty_objects = { easy = 4 } }\n',
    )
    cfg = tmp_path / "study-generalisation-tiny.toml"
    cfg.write_text(text)
    out = tmp_path / "gen"
    assert labelkit("study", "generalisation", cfg, "--out", out) == 0
    data = json.loads((out / "generalisation.json").read_text())
    names = [r["Framework"] for r in data["rows"]]
    assert names == [  # Table 10's sections: heuristic (Fit+SPH), then privileged
        "Fit+SPH", "GT+SPH", "GT+random", "OrderMind (offline labels)",
        "OrderMind (physics labels)", "OrderMind (fused labels)", "GT+SPH (reference scene)",
    ]  # fmt: skip
    by_name = {r["Framework"]: r for r in data["rows"]}
    assert by_name["GT+SPH"]["easy paper SR (%)"] == 89.5  # Table 10's, not Table 1's
    assert by_name["Fit+SPH"]["easy paper SR (%)"] == 59.0
    assert by_name["GT+SPH (reference scene)"]["easy paper SR (%)"] is None
    gaps = {g["Comparison"]: g["easy"] for g in data["gaps"]}
    sph = data["eval"]["GT+SPH"]["rows"]["easy"]["sr"]
    fused = data["eval"]["OrderMind (fused labels)"]["rows"]["easy"]["sr"]
    assert gaps["OrderMind (fused labels) − GT+SPH"] == pytest.approx(fused - sph)
    ref = data["eval"]["GT+SPH (reference scene)"]["rows"]["easy"]
    assert gaps["GT+SPH − GT+SPH (reference scene)"] == pytest.approx(sph - ref["sr"])
    cells = {p.name for p in (out / "cells").iterdir()}
    assert any(c.startswith("eval-reference-sph-") for c in cells)
    md = (out / "generalisation.md").read_text()
    assert "Table 10" in md and "Why picks fail" in md and "SR gaps" in md
    assert (out / "generalisation.png").is_file()


def test_generalisation_study_baselines_must_include_gt_sph(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(CONFIG.read_text().replace("[study]\n", '[study]\nbaselines = ["random"]\n')
                   + PHYSICS_LABELER)  # fmt: skip
    assert labelkit("study", "generalisation", cfg, "--out", tmp_path / "o") == 2
    err = capsys.readouterr().err
    assert "[study] baselines must name sph" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o" / "build").exists()  # nothing was built
