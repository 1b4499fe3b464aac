"""Stage-level checks on tiny rendered scenes: annotate's SPH order, the label stage
against a loopback VLM server (images sent, keys never written, a rerun pays nothing),
``label --plan``, and the ``noise`` command."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
import pytest

from labelkit.fusion import kendall_tau
from schemas.io import iter_rows, iter_samples, shard_files
from tests.fixtures.loopback import LoopbackServer
from tests.fixtures.stages import CONFIG, KEY, labelkit


@pytest.fixture(scope="module")
def annotated(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("stages")
    cfg = root / "c.toml"
    cfg.write_text(CONFIG.format(url="http://127.0.0.1:9/v1"))
    assert labelkit("generate", cfg, "--out", root / "generate") == 0
    assert labelkit("annotate", root / "generate", cfg, "--out", root / "annotate") == 0
    return root


def test_sph_first_pick_is_topmost_on_rendered_scenes(annotated: Path):
    rows = list(iter_rows(annotated / "annotate"))
    assert len(rows) == 4
    for row in rows:
        by_id = {o["id"]: o for o in row["objects"]}
        assert sorted(row["sph_order"]) == sorted(by_id)
        first = by_id[row["sph_order"][0]]["attributes"]
        assert first["is_local_highest"], row["sample_id"]


def test_label_stage_against_a_loopback_server(annotated: Path, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("LABELKIT_TEST_KEY", KEY)
    with LoopbackServer(api_key=KEY) as srv:
        cfg = tmp_path / "c.toml"
        cfg.write_text(CONFIG.format(url=srv.url + "/v1"))
        out = tmp_path / "label"
        assert labelkit("label", annotated / "annotate", cfg, "--out", out, "--plan") == 0
        assert "8 labels, 0 cached, 8 to send" in capsys.readouterr().out
        assert srv.received == 0 and not out.exists()

        assert labelkit("label", annotated / "annotate", cfg, "--out", out) == 0
        assert srv.received == 8  # 4 samples x K = 2, images rendered and sent
        summary = capsys.readouterr().out
        assert "labels 8, valid 8" in summary

        # a second folder sharing the cache pays for nothing
        again = tmp_path / "label2"
        cache = out / "cache.sqlite"
        assert (
            labelkit(
                "label", annotated / "annotate", cfg, "--out", again, "--set", f'cache="{cache}"'
            )
            == 0
        )
        assert srv.received == 8
    rows = [r for f in shard_files(out) for r in pq.read_table(f).to_pylist()]
    assert len(rows) == 8 and all(r["valid"] and not r["simulated"] for r in rows)
    assert all(r["cost_usd"] > 0 for r in rows)
    for path in [*out.rglob("*"), *again.rglob("*")]:
        if path.is_file():
            assert KEY.encode() not in path.read_bytes(), path


def test_missing_key_is_refused_before_anything_is_written(annotated: Path, tmp_path, capsys):
    with LoopbackServer(api_key=KEY) as srv:
        cfg = tmp_path / "c.toml"
        cfg.write_text(CONFIG.format(url=srv.url + "/v1"))
        out = tmp_path / "label"
        assert labelkit("label", annotated / "annotate", cfg, "--out", out, "--shard", "0") == 2
        assert srv.received == 0
    assert not out.exists()
    err = capsys.readouterr().err
    assert "LABELKIT_TEST_KEY" in err and err.count("\n") == 1


def test_rejected_key_stops_the_shard_with_a_clear_reason(
    annotated: Path, tmp_path, capsys, monkeypatch
):
    monkeypatch.setenv("LABELKIT_TEST_KEY", "test-key-that-the-server-rejects")
    with LoopbackServer(api_key=KEY) as srv:
        cfg = tmp_path / "c.toml"
        cfg.write_text(CONFIG.format(url=srv.url + "/v1"))
        out = tmp_path / "label"
        assert labelkit("label", annotated / "annotate", cfg, "--out", out, "--shard", "0") == 1
        assert srv.received <= 4  # stopped at once: 401 is not retried
    text = capsys.readouterr().out
    assert "shard 0 failed" in text and "rerun" in text and "401" in text


def test_noise_command_flips_the_requested_fraction(tmp_path):
    cfg = tmp_path / "n.toml"
    cfg.write_text(
        CONFIG.format(url="")
        .replace('provider = "openai"', 'provider = "offline"')
        .replace('api_key_env = "LABELKIT_TEST_KEY"', "")
        .replace('base_url = ""', "")
    )
    out = tmp_path / "b"
    assert labelkit("build", cfg, "--out", out, "--workers", "1") == 0
    noisy = tmp_path / "noisy"
    assert (
        labelkit("noise", out / "benchmark", "--ratio", "0.2", "--seed", "1", "--out", noisy) == 0
    )
    clean = {s.sample_id: s for s in iter_samples(out / "benchmark", images=False)}
    moved = []
    for s in iter_samples(noisy, images=False):
        c = clean[s.sample_id]
        for a, b in zip(c.labels, s.labels, strict=True):
            n = len(a.ranking)
            if n > 1:
                moved.append((1 - kendall_tau(a.ranking, b.ranking)) / 2)
    assert moved and all(abs(m - 0.2) < 0.05 for m in moved)
    redrawn = tmp_path / "redrawn"
    args = ("--ratio", "0.2", "--seed", "1", "--mode", "randomize", "--out", redrawn)
    assert labelkit("noise", out / "benchmark", *args) == 0
    moved = [
        (1 - kendall_tau(a.ranking, b.ranking)) / 2
        for s in iter_samples(redrawn, images=False)
        for a, b in zip(clean[s.sample_id].labels, s.labels, strict=True)
        if len(a.ranking) > 1
    ]
    assert moved and sum(moved) / len(moved) < 0.15  # about half the chosen pairs come back


def test_label_plan_needs_no_key_and_says_when_no_price_is_set(
    annotated: Path, tmp_path, monkeypatch, capsys
):
    monkeypatch.delenv("LABELKIT_TEST_KEY", raising=False)
    cfg = tmp_path / "c.toml"
    text = CONFIG.format(url="http://127.0.0.1:9/v1")
    cfg.write_text(text.replace("price_input_per_mtok = 1.0\nprice_output_per_mtok = 2.0\n", ""))
    out = tmp_path / "label"
    assert labelkit("label", annotated / "annotate", cfg, "--out", out, "--plan") == 0
    printed = capsys.readouterr().out
    assert "8 labels, 0 cached, 8 to send" in printed and "$0.00" not in printed
    assert (
        "price not set ([[label.labelers]] price_input_per_mtok" in printed
        and "of loop)" in printed
    )
    assert "a run would stop here" in printed and "LABELKIT_TEST_KEY is not set" in printed
    assert not out.exists()
    assert labelkit("label", annotated / "annotate", cfg, "--out", out) == 2  # a run refuses
