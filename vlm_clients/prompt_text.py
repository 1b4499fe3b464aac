"""The prompt text, in our own words, with the structure of the paper's prompt.

Structure (OrderMind appendix, "Order Label Generation Pipeline"): the robot's role and
start corner, the three ranked criteria, the per-object attribute template filled
with each object's attributes (with ``reachable`` where the annotations carry it, and
then the list of ids out of the arm's reach, to be ranked last), and the required output
format
``{"ranking": "<id> -> <id> -> ..."}``. ``prompt_version`` hashes the template, the
image-rendering settings and the reasoning mode, so every label says which prompt
produced it.

Reasoning modes (``PromptConfig.reasoning``): ``none`` asks for the JSON object and
nothing else (the texts and the ``prompt_version`` of labelkit before the mode existed);
``step_by_step`` asks, as the paper's prompt does, to think step by step over the
objects and criteria first and to end with the JSON object, of which the parser reads
the last one (``answers.parse_answer``).

Output tokens per answer (``expected_output_tokens``, what ``--plan`` prices): the
ranking costs ``ANSWER_TOKENS_OVERHEAD + ANSWER_TOKENS_PER_ID * N`` (about 4 tokens per
``"12 -> "``); step-by-step reasoning adds ``REASONING_TOKENS_OVERHEAD +
REASONING_TOKENS_PER_ID * N``, i.e. a short sentence per object plus an introduction and
a summary. For N = 40: 176 tokens without reasoning, 1,576 with (N = 60: 256 and
2,256). These are our estimates for instruction-tuned VLMs answering this prompt, not
measurements of one model.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json

from vlm_clients.config import (  # noqa: F401  (the token estimate is re-exported)
    REASONING_MODES,
    PromptConfig,
    RenderConfig,
    expected_output_tokens,
    reasoning_mode,
)
from vlm_clients.prompt_image import FONT, FONT_SHRINK, TEXT_PAD_PX

TEMPLATE_REVISION = 2
"""Bump when the wording below changes in a way the hash alone should not hide."""

ATTRIBUTE_KEYS = (
    "id",
    "is_isolated",
    "is_local_highest",
    "size",
    "box_area",
    "rotation_degree",
    "relative_position_to_robot",
)
"""Per-object attribute keys, in template order (produced by the priors stage)."""

REACH_KEY = "reachable"
"""Per-object key added after ``ATTRIBUTE_KEYS`` when every object carries it (annotations
of schema 2.1 on); the prompt then also lists the unreachable ids (``REACH_TEXT``)."""

REACH_TEMPLATE = (
    "<reachable> (true / false: the arm can reach it, its centre inside the workspace and "
    "its top face not too steep)"
)

REACH_TEXT = (
    '"out_of_reach": {ids}\n'
    "The arm cannot reach the objects listed in 'out_of_reach' (their <reachable> is "
    "false): rank them after every other object, whatever the criteria say."
)

FLOAT_DECIMALS = 3

SYSTEM_TEXT = (
    "You plan pick orders for a suction-cup robot arm from a top-down image of a table. "
    "You answer with a single JSON object and nothing else."
)

ROLE_TEXT = (
    "The image shows a cluttered table seen from above, {width}x{height} pixels. Every "
    "object is tinted, outlined and marked with its numeric id. You control a robot arm "
    "with a suction cup that must clear the table quickly and reliably. The arm starts at "
    "pixel [{width}, {height}], the bottom-right corner of the image, and goes back there "
    "after each pick before taking the next object.\n"
    "Decide the order in which to pick the objects, following 'pick_criteria'. Criterion 1 "
    "matters most and each later criterion matters less; use judgement where they conflict, "
    "but every object must be picked. Each object is described by 'object_template'; the "
    "actual objects are listed in 'objects'. Reply in the form of 'output_format': "
    "'ranking' lists every id exactly once, first pick first. Reason carefully over the "
    "image and the attributes before answering."
)

CRITERIA = {
    "criterion_1": "Prefer objects whose <is_isolated> is true and whose <size> is large.",
    "criterion_2": (
        "Then prefer objects whose <is_local_highest> is true and whose "
        "<relative_position_to_robot> is small."
    ),
    "criterion_3": "Then prefer objects whose <rotation_degree> is small.",
}

OBJECT_TEMPLATE = {
    "id": "<id> (integer, the number drawn on the object)",
    "is_isolated": "<is_isolated> (true / false: no other object within suction clearance)",
    "is_local_highest": "<is_local_highest> (true / false: nothing lies on top of it)",
    "size": "<size> (small / large)",
    "box_area": "<box_area> (small / large: top-face area)",
    "rotation_degree": "<rotation_degree> (small / large: tilt from lying flat)",
    "relative_position_to_robot": "<relative_position_to_robot> (float: distance to the arm)",
}

OUTPUT_FORMAT = {"ranking": "<id> -> <id> -> <id> -> ... -> <id>"}

SYSTEM_TEXT_STEP_BY_STEP = (
    "You plan pick orders for a suction-cup robot arm from a top-down image of a table. "
    "You think step by step, briefly, and end your answer with a single JSON object."
)

STEP_BY_STEP_TEXT = (
    "Think step by step before you answer: go through the objects and the pick criteria "
    "in a few short sentences (one per object at most), then write the final answer as "
    "one JSON object in the form of 'output_format' on the last line. Only that last JSON "
    "object is read."
)
STEP_BY_STEP_MARKER = "Think step by step"
"""Text that marks a step-by-step prompt (the loopback test server answers in kind)."""


REASK_TEXT = (
    "\n\nYour previous answer could not be used: {reason}. Answer again with every id "
    "listed exactly once: {ids}."
)


def _format_value(value: object) -> object:
    """JSON-ready attribute value: bools stay bools, floats are rounded, numpy unwrapped."""
    if hasattr(value, "item") and not isinstance(value, (str, bytes)):
        value = value.item()  # numpy scalar
    if isinstance(value, bool):
        return value
    if isinstance(value, float):
        return round(value, FLOAT_DECIMALS)
    if isinstance(value, int):
        return value
    return str(value)


def has_reach(attributes: list[dict]) -> bool:
    """Whether every object carries ``reachable`` (True or False, not None)."""
    return bool(attributes) and all(obj.get(REACH_KEY) is not None for obj in attributes)


def object_lines(attributes: list[dict]) -> str:
    """One JSON object per line, keys in template order; raises ValueError on a missing key.
    ``reachable`` follows ``ATTRIBUTE_KEYS`` when every object carries it."""
    keys = ATTRIBUTE_KEYS + ((REACH_KEY,) if has_reach(attributes) else ())
    lines = []
    for i, obj in enumerate(attributes):
        missing = [k for k in ATTRIBUTE_KEYS if k not in obj]
        if missing:
            raise ValueError(f"attributes[{i}]: missing keys {missing}")
        lines.append(json.dumps({k: _format_value(obj[k]) for k in keys}))
    return "\n".join(lines)


def out_of_reach_ids(attributes: list[dict]) -> list[int]:
    """Ids whose ``reachable`` is False, ascending."""
    return sorted(int(obj["id"]) for obj in attributes if obj.get(REACH_KEY) is False)


def build_prompt_text(
    attributes: list[dict], width: int, height: int, prompt: PromptConfig | str | None = None
) -> str:
    """The user prompt for one sample.

    attributes: one dict per object with ``ATTRIBUTE_KEYS``, and ``reachable``: when every
    object has it, the template gains the field and an ``out_of_reach`` section lists the
    ids whose ``reachable`` is false (rank them last). width, height: pixels of
    the prompt image as sent (after any downscale); the start corner is (width, height).
    prompt: the ``PromptConfig`` (or its ``reasoning`` mode); None = ``none``.
    """
    reach = has_reach(attributes)
    template = dict(OBJECT_TEMPLATE, **({REACH_KEY: REACH_TEMPLATE} if reach else {}))
    sections = [
        ROLE_TEXT.format(width=width, height=height),
        '"pick_criteria": ' + json.dumps(CRITERIA, indent=1),
        '"object_template": ' + json.dumps(template, indent=1),
        '"objects":\n' + object_lines(attributes),
    ]
    if reach:
        sections.append(REACH_TEXT.format(ids=json.dumps(out_of_reach_ids(attributes))))
    sections.append('"output_format": ' + json.dumps(OUTPUT_FORMAT))
    if reasoning_mode(prompt) == "step_by_step":
        sections.append(STEP_BY_STEP_TEXT)
    return "\n\n".join(sections)


def system_text(prompt: PromptConfig | str | None = None) -> str:
    """The system prompt of a reasoning mode (``SYSTEM_TEXT`` for ``none``)."""
    return SYSTEM_TEXT_STEP_BY_STEP if reasoning_mode(prompt) == "step_by_step" else SYSTEM_TEXT


def reask_text(reason: str, ids: list[int]) -> str:
    """Corrective note appended to the prompt when an answer is re-asked."""
    return REASK_TEXT.format(reason=reason, ids=", ".join(str(i) for i in sorted(ids)))


def prompt_version(render: RenderConfig, prompt: PromptConfig | str | None = None) -> str:
    """12-hex-digit hash of the template (all texts above), the rendering settings and the
    reasoning mode (``none`` hashes exactly as before the mode existed)."""
    payload: dict = {
        "revision": TEMPLATE_REVISION,
        "system": SYSTEM_TEXT,
        "role": ROLE_TEXT,
        "criteria": CRITERIA,
        "template": OBJECT_TEMPLATE,
        "keys": ATTRIBUTE_KEYS,
        "reach": [REACH_KEY, REACH_TEMPLATE, REACH_TEXT],
        "output": OUTPUT_FORMAT,
        "reask": REASK_TEXT,
        "decimals": FLOAT_DECIMALS,
        "render": dataclasses.asdict(render),
        "drawing": [FONT, TEXT_PAD_PX, FONT_SHRINK],
    }
    mode = reasoning_mode(prompt)
    if mode != "none":
        payload["reasoning"] = {
            "mode": mode,
            "system": SYSTEM_TEXT_STEP_BY_STEP,
            "text": STEP_BY_STEP_TEXT,
        }
    blob = json.dumps(payload, sort_keys=True, separators=(",", ":")).encode()
    return "p" + hashlib.sha256(blob).hexdigest()[:11]
