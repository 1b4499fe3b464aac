"""Per-stage reuse: a build folder extended by a changed ``[label]`` or ``[aggregate]``,
one copy of the images (``drop_generate_images``), and ``label`` given a benchmark."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from labelkit.cli import main
from schemas.arrow import IMAGE_COLUMNS
from schemas.codec import image_bytes
from schemas.io import iter_rows
from tests.fixtures import copy_build, digest_tree, tiny_config

REPO = Path(__file__).resolve().parents[1]


def labelkit(*args) -> int:
    return main([str(a) for a in args])


def relabel_config(tmp_path: Path, k: int = 4, name: str = "relabel.toml") -> Path:
    text = tiny_config(tmp_path).read_text().replace("samples = 3", f"samples = {k}")
    p = tmp_path / name
    p.write_text(text)
    return p


def _mtimes(folder: Path) -> dict[str, int]:
    return {str(p): p.stat().st_mtime_ns for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def relabelled(tiny_build, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("reuse")
    out = copy_build(tiny_build, tmp / "out")
    before = {s: digest_tree(out / s) for s in ("generate", "annotate", "label", "benchmark")}
    times = {s: _mtimes(out / s) for s in ("generate", "annotate")}
    return tmp, out, before, times


def test_changed_label_reuses_generate_and_annotate(relabelled, capsys):
    tmp, out, before, times = relabelled
    capsys.readouterr()
    assert labelkit("build", relabel_config(tmp), "--out", out, "--workers", "1") == 0
    text = capsys.readouterr().out
    assert "generate  3/3 shards (0 written, 3 already done" in text
    assert "annotate  3/3 shards (0 written, 3 already done" in text
    for stage in ("generate", "annotate"):
        assert digest_tree(out / stage) == before[stage]
        assert _mtimes(out / stage) == times[stage]  # not even the manifest was rewritten
    # the old labelling is untouched; the new one lives beside it
    assert digest_tree(out / "label") == before["label"]
    assert digest_tree(out / "benchmark") == before["benchmark"]
    (label2,) = out.glob("label@*")
    (bench2,) = out.glob("benchmark@*")
    assert len(list(iter_rows(label2))) == 6 * 4
    rows = list(iter_rows(bench2, columns=["labels"]))
    assert len(rows) == 6 and all(len(r["labels"]) == 4 for r in rows)
    ann = json.loads((label2 / "manifest.json").read_text())
    assert Path(ann["inputs"]["annotated"]).name == "annotate"
    agg = json.loads((bench2 / "manifest.json").read_text())
    assert Path(agg["inputs"]["labels"]).name == label2.name

    # the same config again: everything reused, nothing new
    assert labelkit("build", relabel_config(tmp), "--out", out, "--workers", "1") == 0
    assert len(list(out.glob("label@*"))) == 1 and len(list(out.glob("benchmark@*"))) == 1
    # and the original config still resolves to the original folders
    assert labelkit("build", tiny_config(tmp), "--out", out, "--workers", "1") == 0
    assert digest_tree(out / "benchmark") == before["benchmark"]

    assert labelkit("info", out) == 0
    info = capsys.readouterr().out
    assert f"{label2.name:<20} label" in info and f"reads {label2.name}" in info


def test_changed_aggregate_only_rebuilds_the_benchmark(relabelled):
    tmp, out, before, _ = relabelled
    cfg = tmp / "agg.toml"
    cfg.write_text(tiny_config(tmp).read_text().replace("val_samples = 2", "val_samples = 4"))
    labels = set(out.glob("label*"))
    assert labelkit("build", cfg, "--out", out, "--workers", "1") == 0
    assert set(out.glob("label*")) == labels
    new = [
        d
        for d in out.glob("benchmark@*")
        if json.loads((d / "manifest.json").read_text())["config"]["val_samples"] == 4
    ]
    assert len(new) == 1
    split = [r["split"] for r in iter_rows(new[0], columns=["split"])]
    assert split.count("val") == 4


def test_changed_generate_is_still_refused(relabelled, capsys):
    tmp, out, before, _ = relabelled
    assert labelkit("build", tiny_config(tmp, easy=2), "--out", out) == 2
    assert "nothing can be reused" in capsys.readouterr().err


def test_one_copy_of_the_images(tmp_path):
    plain = tmp_path / "plain"
    slim = tmp_path / "slim"
    cfg = tiny_config(tmp_path)
    assert labelkit("build", cfg, "--out", plain, "--workers", "1") == 0
    drop = ["--set", "build.drop_generate_images=true"]
    assert labelkit("build", cfg, "--out", slim, "--workers", "1", *drop) == 0
    assert digest_tree(slim / "benchmark") == digest_tree(plain / "benchmark")
    assert digest_tree(slim / "annotate") == digest_tree(plain / "annotate")
    for row in iter_rows(slim / "generate", columns=list(IMAGE_COLUMNS)):
        assert all(image_bytes(row[c]) == b"" for c in IMAGE_COLUMNS)
    gen = json.loads((slim / "generate" / "manifest.json").read_text())
    assert all(s["images_dropped"] for s in gen["shards"].values())
    size = lambda d: sum(p.stat().st_size for p in d.rglob("*.parquet"))  # noqa: E731
    assert size(slim / "generate") < size(plain / "generate")  # tiny images: metadata weighs

    # a resumed build keeps the slim shards; relabelling reads images from the benchmark
    assert labelkit("build", cfg, "--out", slim, "--workers", "1", *drop) == 0
    assert labelkit("build", relabel_config(tmp_path), "--out", slim, "--workers", "1", *drop) == 0
    (bench2,) = slim.glob("benchmark@*")
    first = {r["sample_id"]: r for r in iter_rows(slim / "benchmark", ["sample_id", "rgb"])}
    for r in iter_rows(bench2, ["sample_id", "rgb"]):
        assert r["rgb"] == first[r["sample_id"]]["rgb"] and r["rgb"]


def test_label_accepts_a_benchmark_folder(relabelled, tmp_path):
    tmp, out, before, _ = relabelled
    lab = tmp_path / "lab"
    assert labelkit("label", out / "benchmark", tiny_config(tmp_path), "--out", lab) == 0
    assert digest_tree(lab) == before["label"]


def test_plan_of_the_paper_config_keeps_one_copy(capsys):
    cfg = REPO / "configs" / "ordermind-sim.toml"
    assert labelkit("build", cfg, "--out", "/tmp/never", "--plan") == 0
    text = capsys.readouterr().out
    line = next(x for x in text.splitlines() if x.strip().startswith("disk final"))
    ratio = float(line.split("(")[1].split("x")[0])
    assert ratio <= 1.1, line
    assert "disk peak" in text


def test_plan_of_a_huge_config_and_the_cap(tmp_path, capsys):
    cfg = REPO / "configs" / "ordermind-sim.toml"
    big = "generate.samples={easy = 10000000, moderate = 10000000, hard = 10000000}"
    assert labelkit("build", cfg, "--out", tmp_path / "o", "--plan", "--set", big) == 0
    assert "samples       30000000" in capsys.readouterr().out
    huge = "generate.samples={easy = 1000000000000}"
    assert labelkit("build", cfg, "--out", tmp_path / "o", "--plan", "--set", huge) == 2
    assert "samples.easy: 1000000000000 is more than the 10,000,000" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_build_folders_names_the_benchmark_of_a_config(relabelled):
    from labelkit.build import BuildOptions, build_folders

    tmp, out, _, _ = relabelled
    assert build_folders(BuildOptions(tiny_config(tmp), out))["aggregate"] == out / "benchmark"
    other = build_folders(BuildOptions(relabel_config(tmp), out))["aggregate"]
    assert other.name.startswith("benchmark@")
