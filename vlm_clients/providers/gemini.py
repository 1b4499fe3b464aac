"""Google Gemini ``generateContent`` (v1beta, ``x-goog-api-key``, camelCase JSON)."""

from __future__ import annotations

import math
from collections.abc import Mapping

from vlm_clients.providers.base import IMAGE_SLOT, ProviderSpec, dumps_with_image, join_url
from vlm_clients.wire import (
    ANSWER,
    BLOCKED,
    ERROR,
    FINISH_LENGTH,
    Call,
    ErrorInfo,
    HttpRequest,
    Reply,
    as_int,
    error_from_body,
    header_request_id,
    load_json,
)

BLOCK_FINISHES = {
    "safety",
    "prohibited_content",
    "image_safety",
    "image_prohibited_content",
    "recitation",
    "blocklist",
    "spii",
}
TILE_PX = 768
TILE_TOKENS = 258
RESPONSE_SCHEMA = {
    "type": "OBJECT",
    "properties": {"ranking": {"type": "STRING"}},
    "required": ["ranking"],
}
"""Gemini's OpenAPI-subset schema (``Type`` enum names)."""


def request_body(call: Call) -> dict:
    parts: list[dict] = []
    if call.image_b64:
        parts.append({"inlineData": {"mimeType": call.image_mime, "data": IMAGE_SLOT}})
    parts.append({"text": call.text})
    gen: dict = {
        "temperature": call.temperature,
        "candidateCount": 1,
        "maxOutputTokens": call.max_tokens,
    }
    if call.top_p is not None:
        gen["topP"] = call.top_p
    if call.seed is not None:
        gen["seed"] = call.seed
    if call.structured_output != "none":
        gen["responseMimeType"] = "application/json"
    if call.structured_output == "json_schema":
        gen["responseSchema"] = RESPONSE_SCHEMA
    return {
        "systemInstruction": {"parts": [{"text": call.system}]},
        "contents": [{"role": "user", "parts": parts}],
        "generationConfig": gen,
    }


def build_request(call: Call, base_url: str, api_key: str) -> HttpRequest:
    headers = {"content-type": "application/json"}
    if api_key:
        headers["x-goog-api-key"] = api_key
    body = dumps_with_image(request_body(call), call.image_b64)
    path = f"/v1beta/models/{call.model}:generateContent"
    return HttpRequest(join_url(base_url, path), headers, body)


def parse_reply(status: int, headers: Mapping[str, str], body: bytes) -> Reply:
    """Normalise a generateContent response (any status) into a ``Reply``."""
    raw = body.decode("utf-8", errors="replace")
    rid = header_request_id(headers) or headers.get("x-goog-request-id", "")
    data = load_json(body)
    if isinstance(data, list) and len(data) == 1:
        data = data[0]
    if status != 200 or not isinstance(data, dict) or "error" in data:
        err = error_from_body(status, headers, data if data is not None else raw)
        return Reply(ERROR, error=err, request_id=rid, raw_body=raw)
    usage = data.get("usageMetadata") if isinstance(data.get("usageMetadata"), dict) else {}
    out = as_int(usage.get("candidatesTokenCount"))
    thoughts = as_int(usage.get("thoughtsTokenCount")) or 0
    common = {
        "input_tokens": as_int(usage.get("promptTokenCount")),
        "output_tokens": None if out is None else out + thoughts,
        "request_id": rid or str(data.get("responseId", "")),
        "raw_body": raw,
    }
    feedback = data.get("promptFeedback") if isinstance(data.get("promptFeedback"), dict) else {}
    if feedback.get("blockReason"):
        return Reply(BLOCKED, finish=f"blocked:{str(feedback['blockReason']).lower()}", **common)
    cands = data.get("candidates")
    if not isinstance(cands, list) or not cands or not isinstance(cands[0], dict):
        return Reply(ERROR, error=ErrorInfo(200, "response has no candidates"), **common)
    cand = cands[0]
    finish = str(cand.get("finishReason") or "").lower()
    content = cand.get("content") if isinstance(cand.get("content"), dict) else {}
    parts = content.get("parts") if isinstance(content.get("parts"), list) else []
    text = "".join(p.get("text", "") for p in parts if isinstance(p, dict) and not p.get("thought"))
    if finish in BLOCK_FINISHES:
        return Reply(BLOCKED, text=text, finish=finish, **common)
    return Reply(
        ANSWER, text=text, finish=FINISH_LENGTH if finish == "max_tokens" else finish, **common
    )


def image_tokens(width: int, height: int) -> int:
    return TILE_TOKENS * math.ceil(width / TILE_PX) * math.ceil(height / TILE_PX)


GEMINI = ProviderSpec(
    name="gemini",
    default_base_url="https://generativelanguage.googleapis.com",
    build_request=build_request,
    parse_reply=parse_reply,
    image_tokens=image_tokens,
)
