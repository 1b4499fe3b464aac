"""Dataset card: numbers match the stats, figures are PNGs, loading instructions work."""

from __future__ import annotations

import re

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from labelkit.card import (
    AGREEMENT_FIGURE,
    CARD_NAME,
    EXAMPLE_FIGURE,
    FIGURE_DIR,
    FIGURE_SIZE_PX,
    OBJECTS_FIGURE,
    CardStats,
    CardStatsBuilder,
    agreement_histogram,
    objects_histogram,
    write_card,
)
from labelkit.draw import draw_order, encode_png, interior_points, rank_colours
from schemas.records import Label

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TEXT_LEVEL = 200
"""Brighter than the grey test image (128) and any tint of it: only the white text."""

# (split, difficulty, scene_id, n_objects, agreement, flagged)
SAMPLES = [
    ("train", "easy", "sim-easy-s0000000", 4, 0.9, False),
    ("train", "easy", "sim-easy-s0000000", 3, 0.8, False),
    ("train", "hard", "sim-hard-s0000001", 6, 0.1, True),
    ("train", "moderate", "sim-moderate-s0000002", 5, float("nan"), False),
    ("val", "easy", "sim-easy-s0000003", 4, 0.5, False),
    ("val", "hard", "sim-hard-s0000004", 6, 0.7, False),
]
CATEGORIES = ("cracker_box", "sugar_box", "pudding_box")


def _labels(valid: list[bool]) -> list[Label]:
    return [
        Label(labeler="offline", model=f"m{i}", prompt_version=f"v{i % 2}", ranking=[], valid=v)
        for i, v in enumerate(valid)
    ]


@pytest.fixture
def stats() -> CardStats:
    builder = CardStatsBuilder()
    for k, (split, diff, scene, n, agree, flagged) in enumerate(SAMPLES):
        cats = [CATEGORIES[(k + j) % 3] for j in range(n)]
        builder.add(split, diff, scene, "sim", cats, _labels([True, k % 3 != 0]), agree, flagged)
    builder.add_excluded(2)
    return builder.finish("3", "abc123", package_version="0.1.0")


def _table_rows(text: str, header_start: str) -> dict[str, list[int]]:
    """Rows of the first Markdown table whose header starts with ``header_start``."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(header_start))
    rows = {}
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        rows[cells[0]] = [int(c) for c in cells[1:]]
    return rows


def test_card_numbers_match_a_count(tmp_path, stats):
    card = write_card(tmp_path, stats, example_png=None, figure_backend="cv2")
    text = card.read_text()
    rows = _table_rows(text, "| split | easy | moderate | hard | total |")
    expected = {}
    for split in ("train", "val"):
        row = [
            sum(1 for s in SAMPLES if s[0] == split and s[1] == d)
            for d in ("easy", "moderate", "hard")
        ]
        expected[split] = row + [sum(row)]
    expected["total"] = [a + b for a, b in zip(expected["train"], expected["val"], strict=True)]
    assert rows == expected
    assert "Scenes per split: train 3, val 2." in text
    assert f"samples: **{len(SAMPLES)}** from **5** scenes" in text

    total_objects = sum(s[3] for s in SAMPLES)
    assert f"{total_objects} object instances" in text
    cat_rows = {
        m[0]: int(m[1]) for m in re.findall(r"^\| (\w+) \| (\d+) \| [\d.]+% \|$", text, re.M)
    }
    counted = {c: 0 for c in CATEGORIES}
    for k, s in enumerate(SAMPLES):
        for j in range(s[3]):
            counted[CATEGORIES[(k + j) % 3]] += 1
    assert cat_rows == counted

    finite = [s[4] for s in SAMPLES if s[4] == s[4]]
    assert f"over {len(finite)} samples: mean {np.mean(finite):.3f}" in text
    assert f"median {np.median(finite):.3f}" in text
    invalid = sum(1 for k in range(len(SAMPLES)) if k % 3 == 0)
    assert f"labels: {2 * len(SAMPLES)}, invalid: {invalid}" in text
    assert "low agreement (kept, `label_agreement` tells): 1" in text
    assert "(not in the files): 2" in text
    assert "`offline (m0)`, `offline (m1)`" in text and "`v0`, `v1`" in text
    assert "schema version: `3`; config hash: `abc123`" in text


def _read_png(path) -> np.ndarray:
    data = path.read_bytes()
    assert data.startswith(PNG_MAGIC)
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None
    return image


@pytest.mark.parametrize("backend", ["cv2", "matplotlib"])
def test_figures_are_valid_pngs_and_deterministic(tmp_path, stats, backend):
    if backend == "matplotlib":
        pytest.importorskip("matplotlib")
    example = encode_png(np.zeros((8, 12, 3), np.uint8))
    write_card(tmp_path / "a", stats, example_png=example, figure_backend=backend)
    write_card(tmp_path / "b", stats, example_png=example, figure_backend=backend)
    for name in (OBJECTS_FIGURE, AGREEMENT_FIGURE):
        image = _read_png(tmp_path / "a" / FIGURE_DIR / name)
        assert image.shape == (FIGURE_SIZE_PX[1], FIGURE_SIZE_PX[0], 3)
        assert image.std() > 0  # something drawn
        assert (tmp_path / "a" / FIGURE_DIR / name).read_bytes() == (
            tmp_path / "b" / FIGURE_DIR / name
        ).read_bytes()
    assert (tmp_path / "a" / FIGURE_DIR / EXAMPLE_FIGURE).read_bytes() == example
    text = (tmp_path / "a" / CARD_NAME).read_text()
    assert f"]({FIGURE_DIR}/{EXAMPLE_FIGURE})" in text
    assert text == (tmp_path / "b" / CARD_NAME).read_text()


def test_no_example_means_no_example_link(tmp_path, stats):
    text = write_card(tmp_path, stats, None, figure_backend="cv2").read_text()
    assert EXAMPLE_FIGURE not in text
    assert not (tmp_path / FIGURE_DIR / EXAMPLE_FIGURE).exists()


def test_histograms_count_every_value():
    objects = objects_histogram(np.array([3, 4, 4, 6]))
    np.testing.assert_array_equal(objects.counts, [1, 2, 0, 1])
    agree = agreement_histogram(np.array([-1.0, 0.0, 1.0, np.nan]))
    assert agree.counts.sum() == 3


def test_stats_validate_lengths():
    with pytest.raises(ValueError, match="agreement"):
        CardStats(
            counts={"train/easy": 2},
            objects_per_sample=np.array([3, 4]),
            agreement=np.array([0.5]),
            category_counts={},
            labelers=[],
            prompt_versions=[],
            schema_version="1",
            config_hash="x",
        )


def _write_tiny_export(tmp_path) -> None:
    """Non-image columns of SAMPLES in the export's layout, data/<split>/<difficulty>/."""
    cells = sorted({(s[0], s[1]) for s in SAMPLES})
    for split, difficulty in cells:
        rows = [(k, s) for k, s in enumerate(SAMPLES) if (s[0], s[1]) == (split, difficulty)]
        folder = tmp_path / "data" / split / difficulty
        folder.mkdir(parents=True)
        table = pa.table(
            {
                "sample_id": [f"{s[2]}-t{k:02d}" for k, s in rows],
                "difficulty": [s[1] for _, s in rows],
                "split": [s[0] for _, s in rows],
                "order": [list(range(1, s[3] + 1)) for _, s in rows],
                "label_agreement": [s[4] for _, s in rows],
            }
        )
        pq.write_table(table, folder / "shard-00000.parquet")


def test_card_pyarrow_snippet_runs(tmp_path, stats, monkeypatch):
    _write_tiny_export(tmp_path)
    text = write_card(tmp_path, stats, None, figure_backend="cv2").read_text()
    snippet = text.split("```python\n")[1].split("```")[0]
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(snippet, scope)
    assert scope["val"].num_rows == sum(1 for s in SAMPLES if s[0] == "val")


def test_huggingface_datasets_reads_the_card_configs(tmp_path, stats):
    datasets = pytest.importorskip("datasets")
    _write_tiny_export(tmp_path)
    write_card(tmp_path, stats, None, figure_backend="cv2")
    bench = datasets.load_dataset(str(tmp_path), cache_dir=str(tmp_path / "hf-cache"))
    assert bench["train"].num_rows == 4 and bench["val"].num_rows == 2
    hard = datasets.load_dataset(str(tmp_path), "hard", cache_dir=str(tmp_path / "hf-cache"))
    assert hard["train"].num_rows == 1 and hard["val"].num_rows == 1
    assert {*hard["train"]["difficulty"], *hard["val"]["difficulty"]} == {"hard"}
    moderate = datasets.load_dataset(str(tmp_path), "moderate", cache_dir=str(tmp_path / "c"))
    assert list(moderate) == ["train"]  # no moderate sample in val: no val split


def test_header_is_hub_card_data_with_license_sizes_and_configs(tmp_path, stats):
    from huggingface_hub import DatasetCard, DatasetCardData

    stats.license = "cc-by-4.0"
    card = DatasetCard(write_card(tmp_path, stats, None, figure_backend="cv2").read_text())
    data = card.data
    assert isinstance(data, DatasetCardData)
    assert data.license == "cc-by-4.0" and data.task_categories == ["robotics"]
    assert data.size_categories == ["n<1K"]
    names = [c["config_name"] for c in data.configs]
    assert names == ["all", "easy", "moderate", "hard"] and data.configs[0]["default"]
    info = data.to_dict()["dataset_info"]
    assert info["config_name"] == "all"
    assert {s["name"]: s["num_examples"] for s in info["splits"]} == {"train": 4, "val": 2}
    text = card.text
    assert "## Limitations" in text and "@inproceedings{yan2025ordermind" in text
    assert "Learning Spatial-Aware Manipulation Ordering" in text
    assert "- license: cc-by-4.0" in text


def test_size_categories_follow_the_hub_bins():
    from labelkit.card_header import size_category

    assert [size_category(n) for n in (0, 999, 1000, 163_222, 10**7)] == [
        "n<1K", "n<1K", "1K<n<10K", "100K<n<1M", "10M<n<100M"
    ]  # fmt: skip


def test_the_intro_names_the_labellers_used(tmp_path, stats):
    from labelkit.card_sections import labellers_sentence

    assert "vision-language" not in write_card(tmp_path, stats, None, "cv2").read_text()
    stats.labelers = ["offline (n/a) simulated"]
    assert "the offline labeller, a stand-in" in labellers_sentence(stats)
    stats.labelers = ["gpt (gpt-4o)", "offline (n/a) simulated"]
    sentence = labellers_sentence(stats)
    assert "`offline (n/a)`" in sentence and "labellers `gpt (gpt-4o)`" in sentence


def test_the_sql_example_quotes_order_and_runs(tmp_path, stats, monkeypatch):
    duckdb = pytest.importorskip("duckdb")
    _write_tiny_export(tmp_path)
    text = write_card(tmp_path, stats, None, figure_backend="cv2").read_text()
    query = text.split("```sql\n")[2].split("```")[0]
    assert '"order"[1]' in query
    monkeypatch.chdir(tmp_path)
    rows = duckdb.sql(query).fetchall()
    assert len(rows) == 5 and all(first == 1 for _, first, _ in rows)
    with pytest.raises(duckdb.ParserException):
        duckdb.sql(query.replace('"order"', "order"))  # why the card quotes it


def test_a_full_disk_keeps_the_previous_card_and_a_rerun_finishes_it(tmp_path, stats, monkeypatch):
    import errno

    from labelkit import card as card_module
    from labelkit.errors import UsageError

    def files(folder):
        return {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()}

    first = tmp_path / "bench"
    write_card(first, stats, None, figure_backend="cv2")
    before = files(first)
    stats.flagged += 1  # the next card differs
    example = encode_png(np.zeros((8, 8, 3), np.uint8))
    opened = []

    def full_disk(path, mode="r", *args, **kwargs):
        opened.append(path)
        if len(opened) == 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        return open(path, mode, *args, **kwargs)

    monkeypatch.setattr(card_module, "open", full_disk, raising=False)
    with pytest.raises(UsageError, match="No space left on device.*rerun the same command"):
        write_card(first, stats, example, figure_backend="cv2")
    assert files(first) == before  # the previous state, no .tmp left
    monkeypatch.undo()
    write_card(first, stats, example, figure_backend="cv2")  # the rerun, with room
    fresh = tmp_path / "fresh"
    write_card(fresh, stats, example, figure_backend="cv2")
    assert files(first) == files(fresh) and not list(first.rglob("*.tmp"))


# ----------------------------------------------------------------- draw_order


def _scene() -> tuple[np.ndarray, np.ndarray]:
    rgb = np.full((60, 80, 3), 128, np.uint8)
    instances = np.zeros((60, 80), np.uint16)
    instances[5:25, 5:35] = 1
    instances[30:55, 40:75] = 2
    instances[5:20, 50:70] = 3
    return rgb, instances


def test_interior_point_is_the_mask_centre_and_nan_when_hidden():
    _, instances = _scene()
    points = interior_points(instances, [1, 2, 9])
    # a 30 x 20 box: the farthest-from-edge pixels form a ridge along its middle row
    assert 14 <= points[0, 0] <= 25 and abs(points[0, 1] - 14.5) <= 1.0
    assert instances[int(points[1, 1]), int(points[1, 0])] == 2
    assert np.isnan(points[2]).all()


def test_draw_order_marks_ranked_objects_only():
    rgb, instances = _scene()
    before = rgb.copy()
    out = draw_order(rgb, instances, [1, 2, 3], [2, 1])
    np.testing.assert_array_equal(rgb, before)  # input untouched
    assert out.shape == rgb.shape and out.dtype == np.uint8
    first = rank_colours(2)[0]
    assert np.abs(out[52, 72].astype(int) - (0.65 * 128 + 0.35 * first)).max() <= 1
    np.testing.assert_array_equal(out[instances == 3], before[instances == 3])
    text_px = (out[32:53, 45:70] > TEXT_LEVEL).all(axis=-1)  # white "1" on mask 2's centre
    assert text_px.any()
    assert not (out[instances == 0] > TEXT_LEVEL).all(axis=-1).any()


def test_draw_order_uses_bbox_for_hidden_objects_and_handles_empty():
    rgb, instances = _scene()
    boxes = np.array([[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0], [2, 40, 30, 58]], float)
    out = draw_order(rgb, instances, [1, 2, 3, 4], [4], bbox=boxes)
    assert (out[40:58, 2:30] > TEXT_LEVEL).all(axis=-1).any()  # "1" at the bbox centre
    np.testing.assert_array_equal(draw_order(rgb, instances, [1, 2, 3], []), rgb)
    with pytest.raises(ValueError):
        draw_order(rgb[:10], instances, [1], [1])


def test_the_preview_colourises_depth_and_instances_at_a_small_size():
    from labelkit.draw import PREVIEW_WIDTH, colourise_depth, colourise_instances

    rgb, instances = _scene()
    depth = np.full(instances.shape, 0.8, np.float32)
    depth[instances > 0] = 0.7
    depth[0, 0] = 0.0  # no reading
    shown = colourise_depth(depth)
    assert shown[0, 0].tolist() == [0, 0, 0] and shown[10, 10].sum() > shown[58, 2].sum()
    ids = colourise_instances(instances)
    colours = {tuple(ids[r, c]) for r, c in ((10, 10), (40, 50), (10, 60))}
    assert len(colours) == 3 and ids[0, 0].tolist() == [0, 0, 0]
    from labelkit.draw import render_preview_png
    from schemas.records import Sample

    sample = Sample.__new__(Sample)
    sample.depth, sample.instances = depth, instances
    png = cv2.imdecode(np.frombuffer(render_preview_png(sample), np.uint8), cv2.IMREAD_COLOR)
    assert png.shape[1] == PREVIEW_WIDTH and png.shape[0] == round(60 * PREVIEW_WIDTH / 160)
