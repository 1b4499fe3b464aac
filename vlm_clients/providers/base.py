"""What a provider module supplies: request building, reply parsing, token estimates."""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from vlm_clients.wire import Call, HttpRequest, Reply

RANKING_SCHEMA = {
    "type": "object",
    "properties": {"ranking": {"type": "string"}},
    "required": ["ranking"],
    "additionalProperties": False,
}
"""JSON Schema of the answer, sent as the structured-output schema where supported."""

SCHEMA_NAME = "ranking"


@dataclass(frozen=True)
class ProviderSpec:
    """One wire protocol flavour, registered in ``vlm_clients.providers.PROVIDERS``.

    build_request(call, base_url, api_key) -> HttpRequest; api_key "" = no auth header.
    parse_reply(status, headers, body) -> Reply; headers with lower-case names.
    image_tokens(width, height) -> estimated input tokens of one image (for ``plan``).
    needs_key: refuse to run without ``api_key_env``; supports_seed: the API takes a seed.
    """

    name: str
    default_base_url: str
    build_request: Callable[[Call, str, str], HttpRequest]
    parse_reply: Callable[[int, Mapping[str, str], bytes], Reply]
    image_tokens: Callable[[int, int], int]
    needs_key: bool = True
    supports_seed: bool = True


IMAGE_SLOT = "@@labelkit-image-base64@@"
"""Placeholder for the base64 image inside a request body; see ``dumps_with_image``."""


def dumps_with_image(body: dict, image_b64: str) -> bytes:
    """Compact JSON of ``body`` with ``IMAGE_SLOT`` replaced by the base64 image.

    The image is spliced in after encoding: base64 needs no JSON escaping, and skipping
    the encoder's scan of a ~300 KB string saves about half a millisecond per request.
    """
    raw = json.dumps(body, separators=(",", ":")).encode()
    return raw.replace(IMAGE_SLOT.encode(), image_b64.encode("ascii"), 1) if image_b64 else raw


def patch_tokens(width: int, height: int, patch_px: int = 28) -> int:
    """Qwen-VL style estimate: one token per ``patch_px`` square patch."""
    return max(4, -(-width // patch_px) * -(-height // patch_px))


def join_url(base_url: str, path: str) -> str:
    return base_url.rstrip("/") + path
