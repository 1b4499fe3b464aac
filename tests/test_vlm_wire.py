"""Wire formats: request bodies, tolerant reply/error parsing, retry classification."""

from __future__ import annotations

import email.utils
import json

import numpy as np
import pytest

from vlm_clients.config import RetryPolicy
from vlm_clients.providers import PROVIDERS
from vlm_clients.retry import RETRY, STOP, classify, retry_delay
from vlm_clients.wire import (
    BLOCKED,
    ERROR,
    FINISH_LENGTH,
    Call,
    ErrorInfo,
    retry_after_from_headers,
)

CALL = Call(
    model="m",
    system="sys",
    text="hello",
    image_b64="aGk=",
    image_mime="image/png",
    temperature=0.0,
    top_p=None,
    seed=7,
    max_tokens=100,
    structured_output="json_schema",
    image_detail="high",
)


def _parse(provider: str, status: int, body: object, headers: dict | None = None):
    raw = body if isinstance(body, bytes) else json.dumps(body).encode()
    return PROVIDERS[provider].parse_reply(status, headers or {}, raw)


def test_request_bodies_follow_each_protocol():
    oa = json.loads(PROVIDERS["openai"].build_request(CALL, "http://h/v1", "K").body)
    assert oa["max_completion_tokens"] == 100 and oa["seed"] == 7
    assert oa["messages"][1]["content"][1]["image_url"]["url"] == "data:image/png;base64,aGk="
    assert oa["response_format"]["json_schema"]["strict"] is True
    ol = PROVIDERS["ollama"].build_request(CALL, "http://h/v1", "")
    assert "authorization" not in ol.headers and json.loads(ol.body)["max_tokens"] == 100
    an = PROVIDERS["anthropic"].build_request(CALL, "http://h", "K")
    body = json.loads(an.body)
    assert an.url == "http://h/v1/messages" and an.headers["x-api-key"] == "K"
    assert an.headers["anthropic-version"] == "2023-06-01"
    assert body["messages"][0]["content"][0]["type"] == "image" and body["system"] == "sys"
    ge = PROVIDERS["gemini"].build_request(CALL, "http://h", "K")
    assert ge.url == "http://h/v1beta/models/m:generateContent"
    gen = json.loads(ge.body)["generationConfig"]
    assert gen["maxOutputTokens"] == 100 and gen["responseMimeType"] == "application/json"


@pytest.mark.parametrize(
    ("provider", "status", "body", "code", "type_"),
    [
        (
            "openai",
            429,
            {
                "error": {
                    "message": "m",
                    "type": "tokens",
                    "param": None,
                    "code": "rate_limit_exceeded",
                }
            },
            "rate_limit_exceeded",
            "tokens",
        ),
        (
            "vllm",
            400,
            {"error": {"message": "m", "type": "BadRequestError", "param": None, "code": 400}},
            "400",
            "BadRequestError",
        ),
        (
            "vllm",
            400,
            {"object": "error", "message": "m", "type": "BadRequestError", "code": 400},
            "400",
            "BadRequestError",
        ),
        ("vllm", 401, {"error": "Unauthorized"}, "", ""),
        (
            "openrouter",
            502,
            {
                "error": {
                    "message": "Provider returned error",
                    "code": 502,
                    "metadata": {"provider_name": "G"},
                }
            },
            "502",
            "",
        ),
        (
            "anthropic",
            529,
            {"type": "error", "error": {"type": "overloaded_error", "message": "Overloaded"}},
            "",
            "overloaded_error",
        ),
        (
            "gemini",
            429,
            [
                {
                    "error": {
                        "code": 429,
                        "message": "m",
                        "status": "RESOURCE_EXHAUSTED",
                        "details": [],
                    }
                }
            ],
            "429",
            "RESOURCE_EXHAUSTED",
        ),
        ("openai", 502, b"<html>bad gateway</html>", "", ""),
    ],
)
def test_error_shapes(provider, status, body, code, type_):
    reply = _parse(provider, status, body)
    assert reply.outcome == ERROR and reply.error.status == status
    assert (reply.error.code, reply.error.type) == (code, type_)
    assert reply.error.message


def test_success_and_special_replies():
    ok = _parse(
        "openrouter",
        200,
        {
            "choices": [{"message": {"content": "x"}, "finish_reason": None}],
            "usage": {"prompt_tokens": 5, "completion_tokens": 2, "cost": 0.0012},
        },
    )
    assert (ok.text, ok.input_tokens, ok.reported_cost) == ("x", 5, 0.0012)
    in200 = _parse(
        "openrouter",
        200,
        {
            "choices": [
                {
                    "message": {"content": ""},
                    "finish_reason": "error",
                    "error": {"code": 502, "message": "upstream"},
                }
            ]
        },
    )
    assert in200.outcome == ERROR and in200.error.status == 200
    assert (
        _parse(
            "openai",
            200,
            {"choices": [{"message": {"content": None, "refusal": "no"}, "finish_reason": "stop"}]},
        ).outcome
        == BLOCKED
    )
    assert (
        _parse(
            "openai", 200, {"choices": [{"message": {"content": "{"}, "finish_reason": "length"}]}
        ).finish
        == FINISH_LENGTH
    )
    assert _parse("openai", 200, b'{"choices": [').outcome == ERROR
    assert (
        _parse(
            "vllm",
            200,
            {"choices": [{"message": {"content": [{"type": "text", "text": "a"}]}}], "usage": None},
        ).text
        == "a"
    )
    an = _parse(
        "anthropic",
        200,
        {
            "content": [{"type": "text", "text": "t"}],
            "stop_reason": "max_tokens",
            "usage": {"input_tokens": 3, "output_tokens": 4, "cache_read_input_tokens": 2},
        },
    )
    assert (an.finish, an.input_tokens, an.output_tokens) == (FINISH_LENGTH, 5, 4)
    assert _parse("anthropic", 200, {"content": [], "stop_reason": "refusal"}).outcome == BLOCKED
    assert _parse("gemini", 200, {"promptFeedback": {"blockReason": "SAFETY"}}).outcome == BLOCKED
    assert _parse("gemini", 200, {"candidates": []}).outcome == ERROR
    ge = _parse(
        "gemini",
        200,
        {
            "candidates": [
                {
                    "content": {"parts": [{"text": "r", "thought": False}]},
                    "finishReason": "MAX_TOKENS",
                }
            ],
            "usageMetadata": {
                "promptTokenCount": 9,
                "candidatesTokenCount": 1,
                "thoughtsTokenCount": 5,
            },
        },
    )
    assert (ge.text, ge.finish, ge.output_tokens) == ("r", FINISH_LENGTH, 6)
    assert (
        _parse(
            "gemini", 200, {"candidates": [{"content": {"parts": []}, "finishReason": "SAFETY"}]}
        ).outcome
        == BLOCKED
    )


def test_retry_after_headers():
    assert retry_after_from_headers({"retry-after-ms": "250", "retry-after": "9"}) == 0.25
    assert retry_after_from_headers({"retry-after": "3"}) == 3.0
    date = email.utils.formatdate(1_000_030.0, usegmt=True)
    assert retry_after_from_headers({"retry-after": date}, now=1_000_000.0) == pytest.approx(30.0)
    assert retry_after_from_headers({"retry-after": "soon"}) is None
    gem = _parse(
        "gemini",
        429,
        {
            "error": {
                "code": 429,
                "message": "m",
                "details": [
                    {"@type": "type.googleapis.com/google.rpc.RetryInfo", "retryDelay": "37s"}
                ],
            }
        },
    )
    assert gem.error.retry_after_s == 37.0


POLICY = RetryPolicy(max_retry_after_s=120.0)


@pytest.mark.parametrize(
    ("err", "action"),
    [
        (ErrorInfo(0, "timeout"), RETRY),
        (ErrorInfo(408, "m"), RETRY),
        (ErrorInfo(409, "m"), RETRY),
        (ErrorInfo(429, "m", code="rate_limit_exceeded"), RETRY),
        (ErrorInfo(429, "m", code="insufficient_quota"), STOP),
        (
            ErrorInfo(429, "m", type="rate_limit_error", details=["enforced_spend_limit_reached"]),
            STOP,
        ),
        (ErrorInfo(429, "m", details=["GenerateRequestsPerDayPerProjectPerModel-FreeTier"]), STOP),
        (ErrorInfo(429, "m", retry_after_s=500.0), STOP),
        (ErrorInfo(429, "m", retry_after_s=5.0), RETRY),
        (ErrorInfo(500, "m"), RETRY),
        (ErrorInfo(503, "m"), RETRY),
        (ErrorInfo(529, "m"), RETRY),
        (ErrorInfo(503, "m", should_retry=False), STOP),
        (ErrorInfo(400, "m", should_retry=True), RETRY),
        (ErrorInfo(200, "body error"), RETRY),
        (ErrorInfo(400, "m"), STOP),
        (ErrorInfo(401, "m"), STOP),
        (ErrorInfo(402, "m"), STOP),
        (ErrorInfo(402, "m", retry_after_s=2.0), RETRY),
        (ErrorInfo(403, "m"), STOP),
        (ErrorInfo(413, "Request too large for gpt-4o"), STOP),
        (ErrorInfo(429, "m", code="Arrearage"), STOP),
    ],
)
def test_classify(err, action):
    assert classify(err, POLICY).action == action


def test_backoff_is_full_jitter_and_capped():
    rng = np.random.default_rng(0)
    policy = RetryPolicy(backoff_base_s=1.0, backoff_max_s=4.0)
    delays = [retry_delay(ErrorInfo(503, "m"), 5, policy, rng) for _ in range(200)]
    assert min(delays) >= 0 and max(delays) <= 4.0 and np.mean(delays) > 1.5
    assert retry_delay(ErrorInfo(429, "m", retry_after_s=0.7), 0, policy, rng) == 0.7
