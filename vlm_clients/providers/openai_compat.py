"""OpenAI Chat Completions and the servers that speak it (OpenRouter, vLLM, Ollama, DashScope).

Tolerates every shape in the wire-protocol notes: ``error`` as string or object, ``code``
as string, int or null, errors inside HTTP 200 bodies (``choices[].error``,
``finish_reason: "error"``), content as a string or a list of text parts, missing usage.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from functools import partial

from vlm_clients.providers.base import (
    IMAGE_SLOT,
    RANKING_SCHEMA,
    SCHEMA_NAME,
    ProviderSpec,
    dumps_with_image,
    join_url,
    patch_tokens,
)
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

OPENAI_TILE_PX = 512
OPENAI_TILE_TOKENS = 170
OPENAI_BASE_TOKENS = 85
OPENAI_MAX_SIDE = 2048
OPENAI_SHORT_SIDE = 768


def response_format(mode: str) -> dict | None:
    if mode == "json_schema":
        schema = {"name": SCHEMA_NAME, "strict": True, "schema": RANKING_SCHEMA}
        return {"type": "json_schema", "json_schema": schema}
    if mode == "json_object":
        return {"type": "json_object"}
    return None


def request_body(call: Call, max_tokens_field: str) -> dict:
    """The Chat Completions JSON body for one call."""
    user: list[dict] = [{"type": "text", "text": call.text}]
    if call.image_b64:
        url = f"data:{call.image_mime};base64,{IMAGE_SLOT}"
        user.append({"type": "image_url", "image_url": {"url": url, "detail": call.image_detail}})
    body: dict = {
        "model": call.model,
        "messages": [
            {"role": "system", "content": call.system},
            {"role": "user", "content": user},
        ],
        "temperature": call.temperature,
        max_tokens_field: call.max_tokens,
    }
    if call.top_p is not None:
        body["top_p"] = call.top_p
    if call.seed is not None:
        body["seed"] = call.seed
    fmt = response_format(call.structured_output)
    if fmt is not None:
        body["response_format"] = fmt
    return body


def build_request(call: Call, base_url: str, api_key: str, max_tokens_field: str) -> HttpRequest:
    headers = {"content-type": "application/json"}
    if api_key:
        headers["authorization"] = f"Bearer {api_key}"
    body = dumps_with_image(request_body(call, max_tokens_field), call.image_b64)
    return HttpRequest(join_url(base_url, "/chat/completions"), headers, body)


def _content_text(content: object) -> str:
    if isinstance(content, str):
        return content
    if isinstance(content, list):
        return "".join(p.get("text", "") for p in content if isinstance(p, dict))
    return ""


def parse_reply(status: int, headers: Mapping[str, str], body: bytes) -> Reply:
    """Normalise a Chat Completions response (any status) into a ``Reply``."""
    raw = body.decode("utf-8", errors="replace")
    rid = header_request_id(headers)
    data = load_json(body)
    if status != 200 or not isinstance(data, dict) or ("error" in data and "choices" not in data):
        err = error_from_body(status, headers, data if data is not None else raw)
        return Reply(ERROR, error=err, request_id=rid, raw_body=raw)
    usage = data.get("usage") if isinstance(data.get("usage"), dict) else {}
    common = {
        "input_tokens": as_int(usage.get("prompt_tokens")),
        "output_tokens": as_int(usage.get("completion_tokens")),
        "reported_cost": usage.get("cost") if isinstance(usage.get("cost"), (int, float)) else None,
        "request_id": rid or str(data.get("id", "")),
        "raw_body": raw,
    }
    choices = data.get("choices")
    if not isinstance(choices, list) or not choices or not isinstance(choices[0], dict):
        return Reply(ERROR, error=ErrorInfo(200, "response has no choices"), **common)
    choice = choices[0]
    finish = str(choice.get("finish_reason") or "").lower()
    if choice.get("error") is not None or finish == "error":
        err = error_from_body(200, headers, {"error": choice.get("error") or "finish_reason error"})
        return Reply(ERROR, finish=finish, error=err, **common)
    message = choice.get("message") if isinstance(choice.get("message"), dict) else {}
    if message.get("refusal") or finish == "content_filter":
        text = str(message.get("refusal") or "")
        return Reply(BLOCKED, text=text, finish=finish or "refusal", **common)
    text = _content_text(message.get("content"))
    return Reply(
        ANSWER, text=text, finish=FINISH_LENGTH if finish == "length" else finish, **common
    )


def openai_image_tokens(width: int, height: int) -> int:
    """High-detail estimate: fit in 2048 px, short side to 768 px, 170 tokens per 512 tile."""
    s = min(1.0, OPENAI_MAX_SIDE / max(width, height))
    w, h = width * s, height * s
    s = min(1.0, OPENAI_SHORT_SIDE / min(w, h))
    w, h = w * s, h * s
    tiles = math.ceil(w / OPENAI_TILE_PX) * math.ceil(h / OPENAI_TILE_PX)
    return OPENAI_BASE_TOKENS + OPENAI_TILE_TOKENS * tiles


def spec(
    name: str,
    default_base_url: str,
    max_tokens_field: str = "max_tokens",
    image_tokens=patch_tokens,
    needs_key: bool = True,
) -> ProviderSpec:
    """A Chat Completions flavour: its default endpoint and its max-tokens field name."""
    return ProviderSpec(
        name=name,
        default_base_url=default_base_url,
        build_request=partial(build_request, max_tokens_field=max_tokens_field),
        parse_reply=parse_reply,
        image_tokens=image_tokens,
        needs_key=needs_key,
    )


OPENAI = spec("openai", "https://api.openai.com/v1", "max_completion_tokens", openai_image_tokens)
OPENROUTER = spec("openrouter", "https://openrouter.ai/api/v1", image_tokens=openai_image_tokens)
VLLM = spec("vllm", "http://127.0.0.1:8000/v1", needs_key=False)
OLLAMA = spec("ollama", "http://127.0.0.1:11434/v1", needs_key=False)
DASHSCOPE = spec("dashscope", "https://dashscope-intl.aliyuncs.com/compatible-mode/v1")
