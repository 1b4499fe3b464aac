"""Step-by-step answers through the label stage: the loopback server reasons before its
JSON ranking, the stage stores the final ranking and keeps the reasoning in raw_text."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq

from labelkit.stages.label import estimate_cost
from schemas.io import shard_files
from tests import test_stages
from tests.fixtures.loopback import LoopbackServer
from tests.fixtures.stages import CONFIG, KEY, labelkit
from vlm_clients.answers import parse_answer
from vlm_clients.config import PromptConfig, RenderConfig
from vlm_clients.prompt_text import prompt_version

annotated = test_stages.annotated  # the tiny rendered and annotated scenes (fixture)

STEP_CONFIG = CONFIG.replace(
    "concurrency = 4\n", 'concurrency = 4\nmax_tokens = 4096\nstructured_output = "none"\n'
).replace("[aggregate]", '[label.prompt]\nreasoning = "step_by_step"\n\n[aggregate]')


def _rows(out: Path) -> list[dict]:
    return [r for f in shard_files(out) for r in pq.read_table(f).to_pylist()]


def test_step_by_step_answers_parse_into_valid_rankings(annotated: Path, tmp_path, monkeypatch):
    monkeypatch.setenv("LABELKIT_TEST_KEY", KEY)
    with LoopbackServer(api_key=KEY, reasoning="step_by_step") as srv:
        cfg = tmp_path / "c.toml"
        cfg.write_text(CONFIG.format(url=srv.url + "/v1"))
        out = tmp_path / "label"
        assert labelkit("label", annotated / "annotate", cfg, "--out", out) == 0
        assert srv.received == 8
    rows = _rows(out)
    assert len(rows) == 8
    for r in rows:
        assert r["valid"] and "step by step" in r["raw_text"]
        final = r["raw_text"].strip().splitlines()[-1]
        assert r["ranking"] == parse_answer(final, r["ranking"]).ranking  # not the draft
        assert r["raw_text"].count('"ranking"') == 2


def test_step_by_step_config_is_read_and_priced(tmp_path):
    from labelkit.config import load_config
    from labelkit.stages.label import LabelStageConfig

    cfg_path = tmp_path / "c.toml"
    cfg_path.write_text(STEP_CONFIG.format(url="http://127.0.0.1:9/v1"))
    step = load_config(LabelStageConfig, cfg_path, section="label")
    assert step.prompt == PromptConfig("step_by_step")
    cfg_path.write_text(CONFIG.format(url="http://127.0.0.1:9/v1"))
    plain = load_config(LabelStageConfig, cfg_path, section="label")
    assert estimate_cost(step, 100).cost_usd > estimate_cost(plain, 100).cost_usd


def test_step_by_step_mode_reaches_the_prompt_and_the_labels(
    annotated: Path, tmp_path, monkeypatch
):
    monkeypatch.setenv("LABELKIT_TEST_KEY", KEY)
    with LoopbackServer(api_key=KEY) as srv:  # "auto": answers in the style asked for
        cfg = tmp_path / "c.toml"
        cfg.write_text(STEP_CONFIG.format(url=srv.url + "/v1"))
        out = tmp_path / "label"
        assert labelkit("label", annotated / "annotate", cfg, "--out", out) == 0
    rows = _rows(out)
    assert all(r["valid"] and "step by step" in r["raw_text"] for r in rows)
    assert {r["prompt_version"] for r in rows} == {prompt_version(RenderConfig(), "step_by_step")}
