"""Agreement by labeller and the physics audit: parsing, tallies, card, ``labelkit info``."""

from __future__ import annotations

import argparse
import json
import math

import pytest

from labelkit.audit import (
    AUDIT_FILE,
    CONSENSUS,
    PHYSICS_MODEL,
    LabelAudit,
    audit_json_text,
    parse_physics,
    read_label_audit,
)
from labelkit.card import CardStatsBuilder, write_card
from labelkit.commands import cmd_info
from labelkit.stages.aggregate import collect_card_stats
from schemas.arrow import SAMPLE_SCHEMA, SCHEMA_VERSION
from schemas.codec import encode_sample
from schemas.io import ShardWriter
from schemas.records import Label
from tests.fixtures.samples import make_sample


def outcome(oid: int, success: bool = True, disturbing: bool = False, depth: int = 0) -> dict:
    return {
        "id": oid,
        "depth": depth,
        "outcome": "success" if success else "no_contact",
        "success": success,
        "refused": False,
        "disturbing": disturbing,
        "od_cm": 0.0,
        "moved_sum_m": 0.001,
        "moved_max_m": 0.001,
        "fell": [],
        "left_workspace": [],
        "utility": 10.0,
        "steps": 812,
    }


def physics_text(outcomes: list[dict], audit_k: int = 3, untried=()) -> str:
    return json.dumps(
        {
            "format": "labelkit-physics-1",
            "search": "one_step",
            "audit_k": audit_k,
            "disturbance_threshold_m": 0.005,
            "outcomes": outcomes,
            "untried": list(untried),
        }
    )


def vlm(name: str, ranking: list[int], valid: bool = True) -> Label:
    return Label(labeler=name, model="m", prompt_version="p", ranking=ranking, valid=valid)


def physics(raw_text: str, ranking=(1, 2, 3, 4, 5)) -> Label:
    return Label("physics", PHYSICS_MODEL, "", list(ranking), True, raw_text=raw_text)


# 7 fine, 3 failed, 5 disturbing, 4 failed and disturbing, 9 only at depth 1, 8 untried
OUTCOMES = [
    outcome(7),
    outcome(3, success=False),
    outcome(5, disturbing=True),
    outcome(4, success=False, disturbing=True),
    outcome(9, success=False, depth=1),
]
RAW = physics_text(OUTCOMES, audit_k=3, untried=[8])


# ----------------------------------------------------------------- parsing


def test_parse_keeps_depth_zero_outcomes():
    record = parse_physics(RAW)
    assert record is not None and record.audit_k == 3
    assert sorted(record.outcomes) == [3, 4, 5, 7]
    assert [record.outcomes[i].bad for i in (3, 4, 5, 7)] == [True, True, True, False]


@pytest.mark.parametrize(
    "text",
    [
        "",
        "not json {",
        "[1, 2]",
        json.dumps({"format": "other", "audit_k": 3, "outcomes": []}),
        json.dumps({"format": "labelkit-physics-1", "outcomes": []}),  # no audit_k
        json.dumps({"format": "labelkit-physics-1", "audit_k": 0, "outcomes": []}),
        json.dumps({"format": "labelkit-physics-1", "audit_k": 3, "outcomes": {}}),
        json.dumps({"format": "labelkit-physics-1", "audit_k": 3, "outcomes": [{"id": 1}]}),
        json.dumps({"format": "labelkit-physics-1", "audit_k": True, "outcomes": [outcome(1)]}),
    ],
)
def test_unparsable_physics_text_is_none(text):
    assert parse_physics(text) is None


# ----------------------------------------------------------------- tallies


def test_audit_counts_first_k_picks():
    audit = LabelAudit()
    labels = [
        vlm("a", [7, 8, 3, 5]),  # 7 ok, 8 untried, 3 failed; 5 is beyond k = 3
        vlm("b", [5, 4, 7]),  # disturbing, failed + disturbing, ok
        vlm("b", [3, 3, 7, 5]),  # repeated id counted once: 3 failed, 7 ok, 5 disturbing
        vlm("c", [3, 4], valid=False),  # invalid: not audited
        physics(RAW),
    ]
    audit.add_sample("sim", labels, order=[7, 5, 3, 4, 8, 9])
    assert (audit.sim_samples, audit.physics_samples, audit.audited_samples) == (1, 1, 1)
    assert sorted(audit.audit) == ["a", "b"]
    a, b, cons = audit.audit["a"], audit.audit["b"], audit.consensus
    assert (a.rankings, a.known, a.failed, a.disturbing, a.bad, a.slots) == (1, 2, 1, 0, 1, 3)
    assert a.mean_bad == 1.0 and a.bad_fraction == 0.5 and a.coverage == pytest.approx(2 / 3)
    assert (b.rankings, b.known, b.failed, b.disturbing, b.bad) == (2, 6, 2, 3, 4)
    assert b.mean_bad == 2.0
    assert b.failed_fraction == pytest.approx(2 / 6)
    assert b.disturbing_fraction == pytest.approx(3 / 6)
    assert b.coverage == 1.0
    assert (cons.rankings, cons.known, cons.bad) == (1, 3, 2)  # 7 ok, 5 disturbing, 3 failed
    assert [name for name, _ in audit.audit_rows()] == ["a", "b", CONSENSUS]


def test_agreement_by_labeller():
    audit = LabelAudit()
    order = [1, 2, 3, 4]
    audit.add_sample("real", [vlm("a", [1, 2, 3, 4]), vlm("b", [4, 3, 2, 1])], order)
    audit.add_sample(
        "sim", [vlm("a", [2, 1, 3, 4]), vlm("b", [1]), vlm("b", [1, 2], valid=False)], order
    )
    a, b = audit.agreement["a"], audit.agreement["b"]
    assert (a.rankings, a.defined) == (2, 2)
    assert a.mean_tau == pytest.approx((1.0 + 4 / 6) / 2)
    assert (b.rankings, b.defined, b.mean_tau) == (2, 1, -1.0)  # [1]: tau undefined
    assert not audit.has_physics and audit.sim_samples == 1  # the real sample is skipped


def test_unparsed_and_skipped_samples_never_crash():
    audit = LabelAudit()
    audit.add_sample("sim", [vlm("a", [7, 3]), physics("{broken")], [7, 3])
    audit.add_sample("sim", [vlm("a", [7, 3])], [7, 3])  # no physics row
    audit.add_sample("real", [vlm("a", [7, 3]), physics(RAW)], [7, 3])  # not sim
    audit.add_sample("sim", [physics("garbage"), physics(RAW), vlm("a", [3, 7])], [3, 7])
    assert (audit.sim_samples, audit.physics_samples) == (3, 2)
    assert (audit.unparsed, audit.audited_samples) == (1, 1)
    assert audit.audit["a"].rankings == 1 and audit.audit["a"].bad == 1  # 3 failed, 7 ok
    assert audit.agreement["physics"].rankings == 4


def test_json_round_trip_and_undefined_as_null():
    audit = LabelAudit()
    audit.add_sample("sim", [vlm("a", [8]), physics(RAW)], [8, 7])  # 8 untried: nothing known
    data = json.loads(audit_json_text(audit))
    assert data["physics_audit"]["labellers"]["a"]["bad_fraction"] is None
    assert data["agreement"]["a"]["mean_tau"] is None
    back = LabelAudit.from_json(data)
    assert audit_json_text(back) == audit_json_text(audit)
    assert math.isnan(back.audit["a"].bad_fraction)


# ----------------------------------------------------------------- card and info


def test_card_tables_only_with_physics(tmp_path):
    builder = CardStatsBuilder()
    builder.add("train", "easy", "s0", "sim", ["sugar_box"] * 2, [vlm("a", [1, 2])], 1.0,
                order=[1, 2])  # fmt: skip
    text = write_card(tmp_path / "plain", builder.finish(SCHEMA_VERSION, "x"), None,
                      figure_backend="cv2").read_text()  # fmt: skip
    assert "### Agreement by labeller" in text and "| a | 1 | 1 | 1.000 |" in text
    assert "Physics audit" not in text
    builder.add("train", "easy", "s1", "sim", ["sugar_box"] * 2,
                [vlm("a", [7, 3]), physics(RAW)], 1.0, order=[7, 3])  # fmt: skip
    text = write_card(tmp_path / "phys", builder.finish(SCHEMA_VERSION, "x"), None,
                      figure_backend="cv2").read_text()  # fmt: skip
    assert "### Physics audit" in text
    assert "| a | 1 | 1.00 | 50.0% | 50.0% | 0.0% | 66.7% |" in text
    assert read_label_audit(tmp_path / "phys").audited_samples == 1


def _export(root, samples) -> None:
    rows = [encode_sample(s) for s in samples]
    with ShardWriter(root / "data/train/easy/shard-00000.parquet", SAMPLE_SCHEMA) as w:
        w.write_rows(rows)


def test_export_card_and_info(tmp_path, capsys):
    raw = physics_text([outcome(1, success=False), outcome(2)], audit_k=1)
    samples = []
    for i, (labels, order) in enumerate(
        [
            ([vlm("vlm", [1, 2]), physics(raw, [2, 1])], [2, 1]),
            ([vlm("vlm", [2, 1]), physics("oops", [2, 1])], [2, 1]),
        ]
    ):
        s = make_sample(i, h=8, w=8)
        s.split, s.labels, s.order = "train", labels, order
        samples.append(s)
    root = tmp_path / "benchmark"
    _export(root, samples)
    stats = collect_card_stats(root)
    audit = stats.label_audit
    assert (audit.physics_samples, audit.unparsed, audit.audited_samples) == (2, 1, 1)
    assert audit.audit["vlm"].bad == 1 and audit.consensus.bad == 0
    assert audit.agreement["vlm"].mean_tau == pytest.approx(0.0)  # -1 and +1
    write_card(root, stats, None, figure_backend="cv2")
    assert (root / AUDIT_FILE).is_file()
    manifest = {"stage": "aggregate", "num_shards": 0, "shards": {}}
    (root / "manifest.json").write_text(json.dumps(manifest))
    assert cmd_info(argparse.Namespace(input=str(root), verify=False)) == 0
    out = capsys.readouterr().out
    assert "agreement by labeller" in out and "physics audit" in out
    assert "2 sim samples, 2 with a physics row, 1 unparsed, 1 audited" in out
    assert "consensus" in out and "{" not in out


def test_info_says_when_the_audit_file_is_damaged(tmp_path, capsys):
    (tmp_path / "manifest.json").write_text(json.dumps({"stage": "aggregate", "shards": {}}))
    (tmp_path / AUDIT_FILE).write_text("{not json")
    assert cmd_info(argparse.Namespace(input=str(tmp_path), verify=False)) == 0
    assert "unreadable label audit" in capsys.readouterr().out


def test_card_lists_fusion_weights_and_unknown_names(tmp_path):
    builder = CardStatsBuilder()
    builder.add("train", "easy", "s0", "sim", ["sugar_box"] * 2,
                [vlm("a", [1, 2]), physics(RAW, [1, 2])], 1.0, order=[1, 2])  # fmt: skip
    stats = builder.finish(SCHEMA_VERSION, "x")
    stats.fusion_weights = {"physics": 5.0, "Physics": 2.0}
    text = write_card(tmp_path, stats, None, figure_backend="cv2").read_text()
    assert "`Physics` 2 (no valid label by this name), `physics` 5" in text
