"""Prompt image, prompt text, answer parsing and the offline labeller (no network)."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vlm_clients.answers import parse_answer
from vlm_clients.config import LabelConfig, LabelerConfig, RenderConfig, apply_overrides
from vlm_clients.offline import plackett_luce_sample, simulated_ranking
from vlm_clients.prompt_image import draw_prompt_image, place_ids, render_prompt_image
from vlm_clients.prompt_text import ATTRIBUTE_KEYS, build_prompt_text, prompt_version


def _scene(h: int = 256, w: int = 352) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """A small frame: big boxes, one occluded (two pieces), one 3-px-thin object."""
    rng = np.random.default_rng(3)
    rgb = rng.integers(60, 200, (h, w, 3), dtype=np.uint8)
    inst = np.zeros((h, w), np.uint16)
    inst[20:100, 20:140] = 1
    inst[30:90, 160:330] = 2
    inst[120:240, 40:120] = 3
    inst[150:180, 20:140] = 4  # occludes 3: 3 is now two pieces
    inst[110:250, 200:203] = 5  # thin
    inst[200:230, 260:300] = 6
    return rgb, inst, [1, 2, 3, 4, 5, 6]


def _overlap(a, b) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def test_ids_inside_their_masks_and_never_collide():
    rgb, inst, ids = _scene()
    places = place_ids(inst, ids, RenderConfig())
    assert sorted(p.id for p in places) == ids
    for p in places:
        u, v = p.center
        assert inst[v, u] == p.id, f"id {p.id} centre leaves its object"
        if p.inside:
            x0, y0, x1, y1 = p.box
            assert np.all(inst[y0:y1, x0:x1] == p.id), f"id {p.id} box leaves its object"
    big = {p.id: p.inside for p in places}
    assert all(big[i] for i in (1, 2, 3, 4, 6)) and not big[5]
    for i, a in enumerate(places):
        for b in places[i + 1 :]:
            assert not _overlap(a.box, b.box), (a, b)


def test_render_encodes_png_and_jpeg_with_downscale():
    rgb, inst, ids = _scene()
    for fmt in ("png", "jpeg"):
        data = render_prompt_image(rgb, inst, ids, RenderConfig(image_format=fmt, max_side=176))
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (128, 176, 3)
    out, _ = draw_prompt_image(rgb, inst, ids, RenderConfig(tint_alpha=0.0, outline_px=0))
    assert np.array_equal(out[0:10, 0:10], rgb[0:10, 0:10])  # background untouched
    assert not np.array_equal(out[inst == 1], rgb[inst == 1])  # the id is drawn on object 1


def test_render_rejects_bad_inputs():
    rgb, inst, ids = _scene()
    with pytest.raises(ValueError, match="instances"):
        render_prompt_image(rgb, inst.astype(np.int32), ids, RenderConfig())


def _attrs(ids: list[int]) -> list[dict]:
    return [
        {
            "id": i,
            "is_isolated": i % 2 == 0,
            "is_local_highest": np.bool_(True),
            "size": "large",
            "box_area": "small",
            "rotation_degree": "small",
            "relative_position_to_robot": np.float64(0.123456 * i),
        }
        for i in ids
    ]


def test_prompt_text_has_the_paper_structure():
    text = build_prompt_text(_attrs([3, 7]), 1408, 1024)
    for part in ("[1408, 1024]", "bottom-right", "criterion_1", "criterion_3", "output_format"):
        assert part in text
    lines = [json.loads(line) for line in text.splitlines() if line.startswith('{"id"')]
    assert [tuple(d) for d in lines] == [ATTRIBUTE_KEYS] * 2
    assert lines[1]["relative_position_to_robot"] == 0.864 and lines[1]["is_isolated"] is False
    with pytest.raises(ValueError, match="box_area"):
        build_prompt_text([{k: 1 for k in ATTRIBUTE_KEYS if k != "box_area"}], 10, 10)


def test_prompt_version_tracks_render_settings():
    a = prompt_version(RenderConfig())
    assert a == prompt_version(RenderConfig()) and len(a) == 12
    assert a != prompt_version(dataclasses.replace(RenderConfig(), max_side=512))


@pytest.mark.parametrize(
    ("text", "ranking", "valid", "err"),
    [
        ('{"ranking": "3 -> 1 -> 2"}', [3, 1, 2], True, ""),
        ('Sure.\n```json\n{"ranking": "2->3->1"}\n```\nDone.', [2, 3, 1], True, ""),
        ('{"ranking": [1, "2", 3]}', [1, 2, 3], True, ""),
        ('{"note": {"x": 1}, "ranking": "1, 2, 3"}', [1, 2, 3], True, ""),
        ("ranking: 3 -> 2 -> 1", [3, 2, 1], True, ""),
        ('{"ranking": "3 -> 1"}', [3, 1], False, "missing ids [2]"),
        ('{"ranking": "3 -> 1 -> 3 -> 2"}', [3, 1, 2], False, "duplicate ids [3]"),
        ('{"ranking": "3 -> 1 -> 2 -> 9"}', [3, 1, 2], False, "unknown ids [9]"),
        ('{"ranking": 5}', [], False, "type int"),
        ("I cannot tell.", [], False, "no ranking"),
        ('{"ranking": "3 -> 1 -> ', [3, 1], False, "missing ids [2]"),
    ],
)
def test_parse_answer(text, ranking, valid, err):
    got = parse_answer(text, [1, 2, 3])
    assert (got.ranking, got.valid) == (ranking, valid)
    assert err in got.error and (got.error == "") == valid


@settings(max_examples=40, deadline=None)
@given(st.permutations(list(range(1, 9))), st.sampled_from([" -> ", "->", ", ", " > "]))
def test_parse_answer_round_trip(perm, sep):
    text = json.dumps({"ranking": sep.join(map(str, perm))})
    assert parse_answer(text, list(range(1, 9))).ranking == list(perm)


def test_plackett_luce_sampler():
    ref = list(range(10, 30))
    rng = np.random.default_rng(0)
    assert plackett_luce_sample(ref, 0.0, rng) == ref
    draws = [plackett_luce_sample(ref, 1.0, rng) for _ in range(200)]
    assert all(sorted(d) == ref for d in draws)
    first = np.mean([d[0] == ref[0] for d in draws])
    assert 0.45 < first < 0.8  # P(first) = 1 / sum(e^-i) = 1 - 1/e ~ 0.63
    hot = [plackett_luce_sample(ref, 100.0, rng)[0] == ref[0] for _ in range(200)]
    assert np.mean(hot) < 0.2
    a = simulated_ranking("sim-easy-s0000001-t00", "offline", 2, ref, 1.0)
    assert a == simulated_ranking("sim-easy-s0000001-t00", "offline", 2, ref, 1.0)
    assert a != simulated_ranking("sim-easy-s0000001-t00", "offline", 3, ref, 1.0)


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="api_key_env"):
        LabelerConfig(provider="openai", model="m", api_key_env="sk-live-abc123")
    with pytest.raises(ValueError, match="model"):
        LabelerConfig(provider="openai")
    with pytest.raises(ValueError, match="labelers"):
        LabelConfig(labelers=[LabelerConfig(), LabelerConfig()])
    with pytest.raises(ValueError, match="tint_alpha"):
        RenderConfig(tint_alpha=2.0)
    cfg = apply_overrides(LabelConfig(), provider="vllm", model="qwen", samples=3, concurrency=4)
    (lab,) = cfg.labelers
    assert (lab.provider, lab.model, lab.samples, lab.concurrency) == ("vllm", "qwen", 3, 4)


def test_make_request_renders_only_for_network_labellers():
    from vlm_clients.labels import LabelRow, make_request

    rgb, inst, ids = _scene()
    offline = make_request("s-1", rgb, inst, _attrs(ids), LabelConfig(), reference_order=ids)
    assert offline.image == b"" and offline.ids == ids and offline.image_size == (352, 256)
    net = LabelConfig(
        labelers=[LabelerConfig(name="v", provider="vllm", model="q")],
        render=RenderConfig(max_side=176),
    )
    req = make_request("s-1", rgb, inst, _attrs(ids), net)
    img = cv2.imdecode(np.frombuffer(req.image, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape[:2] == (128, 176) and req.image_size == (176, 128)
    assert "[176, 128]" in req.prompt_text and req.image_mime == "image/jpeg"
    row = LabelRow(
        "s-1", "v", "q", "p1", 0, [2, 1], False, "missing ids [3]", "", 0.1, 5, 2, 0.0, False, False
    )
    label = row.to_label()
    assert (label.ranking, label.valid, label.error) == ([2, 1], False, "missing ids [3]")


# ----------------------------------------------------------------- reasoning modes


def test_step_by_step_prompt_asks_for_reasoning_then_the_json():
    from vlm_clients.config import PromptConfig
    from vlm_clients.prompt_text import (
        STEP_BY_STEP_MARKER,
        STEP_BY_STEP_TEXT,
        SYSTEM_TEXT,
        system_text,
    )

    attrs = [dict.fromkeys(ATTRIBUTE_KEYS, 1) | {"id": i} for i in (1, 2)]
    plain = build_prompt_text(attrs, 64, 48)
    assert plain == build_prompt_text(attrs, 64, 48, PromptConfig("none"))
    assert STEP_BY_STEP_MARKER not in plain
    step = build_prompt_text(attrs, 64, 48, PromptConfig("step_by_step"))
    assert step.startswith(plain) and step.endswith(STEP_BY_STEP_TEXT)
    assert STEP_BY_STEP_MARKER in step
    assert system_text(PromptConfig()) == SYSTEM_TEXT and "nothing else" in SYSTEM_TEXT
    assert "step by step" in system_text("step_by_step")
    with pytest.raises(ValueError, match="reasoning"):
        PromptConfig("verbose")


def test_prompt_version_changes_with_the_mode_only():
    from vlm_clients.config import PromptConfig

    render = RenderConfig()
    none = prompt_version(render, PromptConfig("none"))
    assert none == prompt_version(render)  # labels made before the mode existed keep theirs
    step = prompt_version(render, PromptConfig("step_by_step"))
    assert step != none and step == prompt_version(render, "step_by_step") and len(step) == 12


def test_expected_output_tokens_per_mode():
    from vlm_clients.prompt_text import expected_output_tokens

    assert expected_output_tokens("none", 40) == 176
    assert expected_output_tokens("step_by_step", 40) == 1576
    assert expected_output_tokens("step_by_step", 0) > expected_output_tokens("none", 0)


def test_step_by_step_config_needs_free_text_and_room_for_the_reasoning():
    from vlm_clients.config import PromptConfig

    net = LabelerConfig(name="n", provider="openai", model="m", structured_output="none")
    with pytest.raises(ValueError, match=r"labelers\[0\].max_tokens: 512 .* raise it"):
        LabelConfig(labelers=[net], prompt=PromptConfig("step_by_step"))
    schema = dataclasses.replace(net, structured_output="json_schema", max_tokens=4096)
    with pytest.raises(ValueError, match=r"labelers\[0\].structured_output"):
        LabelConfig(labelers=[schema], prompt=PromptConfig("step_by_step"))
    ok = dataclasses.replace(net, max_tokens=4096)
    LabelConfig(labelers=[ok, LabelerConfig()], prompt=PromptConfig("step_by_step"))
    LabelConfig(labelers=[dataclasses.replace(net, structured_output="json_schema")])


def test_parser_takes_the_final_ranking_after_reasoning():
    text = (
        "Step by step: object 3 is isolated and large, so it goes first.\n"
        'A draft: {"ranking": "2 -> 1 -> 3"}. But 2 lies under 1, so:\n'
        '{"ranking": "3 -> 1 -> 2"}'
    )
    got = parse_answer(text, [1, 2, 3])
    assert got.valid and got.ranking == [3, 1, 2]
    lines = "ranking: 1 -> 2 -> 3 at first, then on reflection\nranking: 3 -> 2 -> 1"
    assert parse_answer(lines, [1, 2, 3]).ranking == [3, 2, 1]


def test_loopback_answers_both_styles():
    from tests.fixtures.loopback import RequestContext, _answer_text

    ctx = RequestContext("openai", "m", "", [1, 2, 3, 4], 0, 512, "abc", 0, 0)
    plain = _answer_text(ctx, None)
    step = _answer_text(ctx, None, step=True)
    assert json.loads(plain)["ranking"] and step.endswith(plain)
    assert "step by step" in step and step.count('"ranking"') == 2  # a draft, then the final
    assert parse_answer(step, [1, 2, 3, 4]).ranking == parse_answer(plain, [1, 2, 3, 4]).ranking


def test_no_test_fixture_is_imported_by_the_labelling_code():
    import subprocess
    import sys

    code = (
        "import sys, labelkit.cli, labelkit.stages.label, vlm_clients, vlm_clients.engine\n"
        "bad = [m for m in sys.modules if m == 'tests' or m.startswith('tests.')]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
