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


VISION_ROWS = """
[[study.main.models]]
label = "OrderMind (privileged)"
variant = "privileged"

[[study.main.models]]
label = "OrderMind (vision)"

[[study.main.models]]
label = "OrderMind (vision), lift 0.3 m"
pick = { lift_height = 0.3 }
"""
"""Model rows of Table 1: both variants, and the vision model again under another pick."""

TINY_VISION = (
    "study.vision_train={model_overrides = {stem_channels = 8, stage_channels = [8, 16, 16, 16], "
    "stage_blocks = [1, 1, 1, 1], neck_channels = 8, head_channels = 8, d_model = 16, "
    "n_heads = 2, order_layers = 1, knn_k = 2, memory_size = [2, 2], score_threshold = 0.01}, "
    "lr = 3e-3, detector_epochs = 2, end_to_end_epochs = 1, data = {scale = 1.0}}"
)


def test_main_study_rows_the_vision_model_beside_the_privileged_one(tmp_path, capsys):
    cfg = tmp_path / "vision.toml"
    cfg.write_text(CONFIG.read_text() + VISION_ROWS)
    out = tmp_path / "o"
    assert labelkit("study", "main", cfg, "--out", out, "--set", TINY_VISION) == 0
    table = json.loads((out / "table1.json").read_text())
    rows = {r["Framework"]: r for r in table["rows"]}
    assert {"GT+SPH", "GT+random", "Fit+SPH", "OrderMind (privileged)", "OrderMind (vision)",
            "OrderMind (vision), lift 0.3 m"} <= set(rows)  # fmt: skip
    vision = rows["OrderMind (vision)"]
    assert vision["easy SR (%) ↑"] != "" and vision["val mAP@50"] != ""
    assert vision["easy paper SR (%)"] == 94.2  # the paper's OrderMind-Mini, Table 1
    assert "val face ≤1.5 cm (%)" in vision and "val normal ≤14° (%)" in vision
    trains = sorted(p.name for p in (out / "cells").glob("train-vision-*.json"))
    assert len(trains) == 1  # the two vision rows share one model
    train = json.loads((out / "cells" / trains[0]).read_text())
    assert "val_pick" in train
    evals = {p.name.rsplit("-", 1)[0] for p in (out / "cells").glob("eval-model-*.json")}
    assert evals == {"eval-model-privileged", "eval-model-vision",
                     "eval-model-ordermind-vision-lift-0-3-m"}  # fmt: skip
    why = {r["Framework"]: r for r in table["more"][0]["rows"]}  # failure causes per row
    assert why["OrderMind (vision), lift 0.3 m"]["Failed / ep."] != ""
    assert "Pose err. (cm)" in why["OrderMind (vision)"]


def test_a_model_row_pick_key_unknown_to_the_evaluator_is_refused_before_the_build(
    tmp_path, capsys
):
    from labelkit.picking.config import PickConfig

    cfg = tmp_path / "surface.toml"
    cfg.write_text(CONFIG.read_text() + '\n[[study.main.models]]\nlabel = "OrderMind (privileged), '
                   'surface pick"\nvariant = "privileged"\npick = { refine = "surface" }\n')  # fmt: skip
    code = labelkit("study", "main", cfg, "--out", tmp_path / "o", "--set", "study.max_steps=1")
    if "refine" in PickConfig.__dataclass_fields__:  # the surface pick is built: the row runs
        assert code == 0
        return
    err = capsys.readouterr().err.strip()
    assert code == 2 and "refine" in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "o" / "build").exists()


def test_vision_cpu_recipe_rows_the_vision_model_and_its_surface_pick():
    import argparse

    from labelkit.config import ConfigError
    from labelkit.picking.config import PickConfig
    from labelkit.studies import settings_registry
    from labelkit.studies.library import load_study

    recipe = CONFIG.parent / "vision-cpu.toml"
    args = argparse.Namespace(name="main", config=recipe, out="unused", overrides=[],
                              workers=None, study_settings=settings_registry())  # fmt: skip
    if "refine" not in PickConfig.__dataclass_fields__:  # a build without the surface pick
        with pytest.raises(ConfigError, match="refine"):
            load_study(args)
        return
    study = load_study(args)
    rows = study.own.rows(study.settings.variants)
    assert [r.label for r in rows] == ["OrderMind (privileged)", "OrderMind (vision)",
                                       "OrderMind (vision), surface pick",
                                       "OrderMind (vision), surface pick, best-seal contact"]  # fmt: skip
    vision = study.train_config("vision", **rows[1].train)
    assert vision.data.scale == 0.5 and vision.end_to_end_freeze == "detector"
    assert vision.choose_score_threshold and rows[2].train == rows[3].train == rows[1].train
    assert rows[2].pick == {"refine": "surface"}
    assert rows[3].pick == {"refine": "surface", "point": "best_seal"}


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

    from labelkit.studies import settings_registry
    from labelkit.studies.library import build_benchmark, load_study

    args = argparse.Namespace(name="main", config=CONFIG, out=study_dir, workers=None,
                              overrides=["aggregate.split_seed=7"],
                              study_settings=settings_registry())  # fmt: skip
    study = load_study(args)
    bench = build_benchmark(study)
    assert bench.name.startswith("benchmark@") and (bench / "manifest.json").is_file()
    assert study.benchmark == bench


TRAY = """
object_set = "generalisation"
support = "tray"
fov_y_deg = 80.0
"""


def gaps_of(data: dict) -> dict:
    return {g["Comparison"]: g["easy"] for g in data["gaps"]}


def test_generalisation_study_writes_table10_with_gaps_and_a_reference_row(tmp_path, capsys):
    text = CONFIG.read_text() + PHYSICS_LABELER
    text = text.replace("[generate.sim]\n", "[generate.sim]\n" + TRAY)
    text = text.replace("[eval.scene]\n", "[eval.scene]\n" + TRAY)
    text += (
        "\n[study.generalisation]\nreference_scene = { width = 64, height = 48, "
        'renderer = "tiny", difficulty_objects = { easy = 4 } }\n'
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
        "GT+SPH (ideal suction)",
    ]  # fmt: skip
    by_name = {r["Framework"]: r for r in data["rows"]}
    assert by_name["GT+SPH"]["easy paper SR (%)"] == 89.5  # Table 10's, not Table 1's
    assert by_name["Fit+SPH"]["easy paper SR (%)"] == 59.0
    assert by_name["GT+SPH (reference scene)"]["easy paper SR (%)"] is None
    assert by_name["GT+SPH (ideal suction)"]["easy paper SR (%)"] is None
    ideal = data["eval"]["GT+SPH (ideal suction)"]["rows"]["easy"]["sr"]
    assert gaps_of(data)["GT+SPH (ideal suction) − GT+SPH"] == pytest.approx(
        ideal - data["eval"]["GT+SPH"]["rows"]["easy"]["sr"]
    )
    assert any(c.name.startswith("eval-ideal-sph-") for c in (out / "cells").iterdir())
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
    cfg.write_text(CONFIG.read_text() + '\n[study.generalisation]\nbaselines = ["random"]\n'
                   + PHYSICS_LABELER)  # fmt: skip
    assert labelkit("study", "generalisation", cfg, "--out", tmp_path / "o") == 2
    err = capsys.readouterr().err
    assert "[study.generalisation]: baselines must name sph" in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o" / "build").exists()  # nothing was built


@pytest.mark.parametrize(
    ("section", "needle"),
    [
        ("[study]\nnoise_ratios = [0.5]\n", "[study]: 'noise_ratios' is now [study.noise] ratios"),
        ("[study]\nratio = 0.5\n", "[study]: unknown key 'ratio'"),
        ('[study.noise]\nvariants = ["vision"]\n', "[study.noise]: 'variants' is shared by"),
        ("[study.noise]\nratio = [0.5]\n", "[study.noise]: unknown key 'ratio'"),
        ("[study.nosie]\nratios = [0.5]\n", "[study]: unknown key 'nosie'"),
        ("[study.main]\nmax_steps = 2\n", "[study.main]: 'max_steps' is shared by every study"),
        ('[study.loss-weight]\ndifficulty = "hardest"\n', "[study.loss-weight]: difficulty must"),
    ],
)
def test_a_study_key_in_the_wrong_section_is_one_line(tmp_path, capsys, section, needle):
    base = CONFIG.read_text().split("[study]\n")[0] + "[study]\n"
    if section.startswith("[study]"):
        base = base.removesuffix("[study]\n")
    cfg = tmp_path / "bad.toml"
    cfg.write_text(base + section)
    assert labelkit("study", "noise", cfg, "--out", tmp_path / "o") == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "o").exists()


def test_each_study_reads_its_own_section_with_the_shared_one():
    import argparse

    from labelkit.studies import STUDIES, settings_registry, study_settings
    from labelkit.studies.library import load_study

    own = {}
    for name in STUDIES:
        if name == "replanning":  # an eval config and [study.replanning]: no load_study
            continue
        args = argparse.Namespace(name=name, config=CONFIG, out="unused", overrides=[],
                                  workers=None, study_settings=settings_registry())  # fmt: skip
        study = load_study(args)
        assert study.settings.variants == ["privileged"] and study.name == name
        cls = study_settings(name)
        assert (study.own is None) == (cls is None) and (cls is None or isinstance(study.own, cls))
        own[name] = study.own
    assert own["noise"].ratios == [0.0, 0.7] and own["noise"].mode == "randomize"
    assert own["loss-weight"].weights == [5.0] and own["loss-weight"].difficulty == "easy"
    assert own["ablation"].difficulty == "easy"
    assert own["labels"].label_sets == own["generalisation"].label_sets  # the defaults


def test_replanning_reads_its_intervals_from_its_own_table(tmp_path, capsys):
    cfg = tmp_path / "r.toml"
    cfg.write_text("[replanning]\nintervals = [1, 2]\n\n[eval]\npolicies = ['distance']\n")
    assert labelkit("study", "replanning", cfg, "--out", tmp_path / "o") == 2
    assert "[replanning] is now [study.replanning]" in capsys.readouterr().err
    cfg.write_text("[study.replanning]\nintervals = [0]\n\n[eval]\npolicies = ['distance']\n")
    assert labelkit("study", "replanning", cfg, "--out", tmp_path / "o") == 2
    err = capsys.readouterr().err.strip()
    assert "[study.replanning]: intervals: expected a list of positive integers" in err
    assert len(err.splitlines()) == 1 and not (tmp_path / "o").exists()


def _bars_of(ax):
    from matplotlib.patches import Rectangle

    return [p for p in ax.patches if isinstance(p, Rectangle)]


def test_study_plot_of_policies_is_grouped_bars_with_error_bars_in_0_100():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.container import BarContainer, ErrorbarContainer

    from labelkit.studies.report import series_figure, sr_point

    rows = {
        "easy": [{"sr": 90.0, "sr_std": 10.0, "episodes": 4}, {"sr": 60.0, "sr_std": 20.0, "episodes": 4}],
        "hard": [{"sr": 80.0, "sr_std": 8.0, "episodes": 1}, None],  # one episode: no bar of error
    }  # fmt: skip
    series = {d: [sr_point(r) for r in rs] for d, rs in rows.items()}
    fig = series_figure("SR", "policy", "SR (%)", ["sph", "random"], series)
    (ax,) = fig.axes
    assert ax.get_ylim() == (0.0, 100.0)
    bars = [c for c in ax.containers if isinstance(c, BarContainer)]
    assert [len(b) for b in bars] == [2, 1]  # a cell without a result draws no bar
    assert sorted(round(p.get_height()) for p in _bars_of(ax)) == [60, 80, 90]
    errors = [c for c in ax.containers if isinstance(c, ErrorbarContainer)]
    (easy_err, *_) = errors
    segments = easy_err.lines[2][0].get_segments()  # the vertical error lines
    assert [round(s[1][1] - s[0][1], 6) for s in segments] == [10.0, 20.0]  # 2 x std/sqrt(4)
    assert not ax.lines or all(len(line.get_xdata()) <= 2 for line in ax.lines)  # no joining line
    assert [t.get_text() for t in ax.get_xticklabels()] == ["sph", "random"]
    plt.close("all")


def test_study_plot_of_a_number_places_it_on_a_numeric_axis_and_nothing_means_no_chart(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from labelkit.studies.report import plot_series, series_figure

    fig = series_figure("noise", "noise ratio", "SR (%)", [0.0, 0.1, 0.4], {"easy": [90, 85, 50]})
    (ax,) = fig.axes
    (line,) = [ln for ln in ax.lines if len(ln.get_xdata()) == 3]
    assert list(line.get_xdata()) == [0.0, 0.1, 0.4]  # spaced by value, not evenly
    assert ax.get_ylim() == (0.0, 100.0) and ax.get_xscale() == "linear"
    fig = series_figure("w", "weight", "SR (%)", [0.1, 1.0, 10.0], {"easy": [90, 85, 50]})
    assert fig.axes[0].get_xscale() == "log"
    nan = float("nan")
    assert plot_series(tmp_path / "x.png", "t", "x", "SR (%)", ["a"], {"easy": [nan]}) is None
    assert not (tmp_path / "x.png").exists()
    assert plot_series(tmp_path / "y.png", "t", "x", "SR (%)", ["a"], {"easy": [50.0]}).is_file()
    plt.close("all")
