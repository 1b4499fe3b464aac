"""Anthropic Messages API (``POST /v1/messages``, ``x-api-key``, ``anthropic-version``)."""

from __future__ import annotations

from collections.abc import Mapping

from vlm_clients.providers.base import (
    IMAGE_SLOT,
    RANKING_SCHEMA,
    ProviderSpec,
    dumps_with_image,
    join_url,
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

API_VERSION = "2023-06-01"
MAX_IMAGE_TOKENS = 1600
"""Anthropic downscales larger images to about this many tokens (w * h / 750)."""
PIXELS_PER_TOKEN = 750
TRUNCATED = ("max_tokens", "model_context_window_exceeded")


def request_body(call: Call) -> dict:
    """The Messages JSON body: image block first, then the text (no seed, no n)."""
    content: list[dict] = []
    if call.image_b64:
        source = {"type": "base64", "media_type": call.image_mime, "data": IMAGE_SLOT}
        content.append({"type": "image", "source": source})
    content.append({"type": "text", "text": call.text})
    body: dict = {
        "model": call.model,
        "max_tokens": call.max_tokens,
        "temperature": call.temperature,
        "system": call.system,
        "messages": [{"role": "user", "content": content}],
    }
    if call.top_p is not None:
        body["top_p"] = call.top_p
    if call.structured_output == "json_schema":
        body["output_config"] = {"format": {"type": "json_schema", "schema": RANKING_SCHEMA}}
    return body


def build_request(call: Call, base_url: str, api_key: str) -> HttpRequest:
    headers = {"content-type": "application/json", "anthropic-version": API_VERSION}
    if api_key:
        headers["x-api-key"] = api_key
    body = dumps_with_image(request_body(call), call.image_b64)
    return HttpRequest(join_url(base_url, "/v1/messages"), headers, body)


def parse_reply(status: int, headers: Mapping[str, str], body: bytes) -> Reply:
    """Normalise a Messages response (any status) into a ``Reply``."""
    raw = body.decode("utf-8", errors="replace")
    rid = header_request_id(headers)
    data = load_json(body)
    if status != 200 or not isinstance(data, dict) or data.get("type") == "error":
        err = error_from_body(status, headers, data if data is not None else raw)
        return Reply(ERROR, error=err, request_id=rid, raw_body=raw)
    usage = data.get("usage") if isinstance(data.get("usage"), dict) else {}
    inputs = [as_int(usage.get(k)) for k in ("input_tokens", "cache_read_input_tokens")]
    inputs.append(as_int(usage.get("cache_creation_input_tokens")))
    common = {
        "input_tokens": sum(v for v in inputs if v is not None) if inputs[0] is not None else None,
        "output_tokens": as_int(usage.get("output_tokens")),
        "request_id": rid or str(data.get("id", "")),
        "raw_body": raw,
    }
    content = data.get("content")
    if not isinstance(content, list):
        return Reply(ERROR, error=ErrorInfo(200, "response has no content list"), **common)
    text = "".join(
        b.get("text", "") for b in content if isinstance(b, dict) and b.get("type") == "text"
    )
    stop = str(data.get("stop_reason") or "").lower()
    if stop == "refusal":
        return Reply(BLOCKED, text=text, finish=stop, **common)
    return Reply(ANSWER, text=text, finish=FINISH_LENGTH if stop in TRUNCATED else stop, **common)


def image_tokens(width: int, height: int) -> int:
    return min(MAX_IMAGE_TOKENS, max(1, width * height // PIXELS_PER_TOKEN))


ANTHROPIC = ProviderSpec(
    name="anthropic",
    default_base_url="https://api.anthropic.com",
    build_request=build_request,
    parse_reply=parse_reply,
    image_tokens=image_tokens,
    supports_seed=False,
)
