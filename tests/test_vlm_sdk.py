"""Fidelity of the loopback server: the official openai and anthropic SDKs talk to it."""

from __future__ import annotations

import json

import pytest

from tests.fixtures.loopback import Fault, LoopbackServer
from vlm_clients.prompt_text import build_prompt_text

KEY = "sk-test-sdk-fidelity"
IDS = [4, 8, 15]
ATTRS = [
    {
        "id": i,
        "is_isolated": True,
        "is_local_highest": True,
        "size": "large",
        "box_area": "small",
        "rotation_degree": "small",
        "relative_position_to_robot": 0.1,
    }
    for i in IDS
]
PROMPT = build_prompt_text(ATTRS, 64, 64)


def _faults(ctx):
    return {"rate": Fault("status", 429, retry_after="1"), "busy": Fault("status", 529)}.get(
        ctx.model
    )


@pytest.fixture(scope="module")
def server():
    with LoopbackServer(faults=_faults, api_key=KEY) as srv:
        yield srv


def test_openai_sdk(server):
    openai = pytest.importorskip("openai")
    client = openai.OpenAI(base_url=server.url + "/v1", api_key=KEY, max_retries=0)
    image = {"url": "data:image/png;base64,aGk=", "detail": "high"}
    out = client.chat.completions.create(
        model="gpt-loop",
        messages=[
            {"role": "system", "content": "rank"},
            {
                "role": "user",
                "content": [
                    {"type": "text", "text": PROMPT},
                    {"type": "image_url", "image_url": image},
                ],
            },
        ],
        seed=3,
        max_completion_tokens=100,
    )
    assert out.choices[0].finish_reason == "stop" and out.usage.prompt_tokens > 0
    assert (
        sorted(int(t) for t in json.loads(out.choices[0].message.content)["ranking"].split("->"))
        == IDS
    )
    with pytest.raises(openai.RateLimitError) as err:
        client.chat.completions.create(model="rate", messages=[{"role": "user", "content": PROMPT}])
    assert err.value.status_code == 429 and err.value.code == "rate_limit_exceeded"
    assert err.value.response.headers["retry-after"] == "1"
    bad = openai.OpenAI(base_url=server.url + "/v1", api_key="wrong", max_retries=0)
    with pytest.raises(openai.AuthenticationError):
        bad.chat.completions.create(model="m", messages=[{"role": "user", "content": PROMPT}])
    client.close()
    bad.close()


def test_anthropic_sdk(server):
    anthropic = pytest.importorskip("anthropic")
    client = anthropic.Anthropic(base_url=server.url, api_key=KEY, max_retries=0)
    out = client.messages.create(
        model="claude-loop",
        max_tokens=100,
        system="rank",
        messages=[
            {
                "role": "user",
                "content": [
                    {
                        "type": "image",
                        "source": {"type": "base64", "media_type": "image/png", "data": "aGk="},
                    },
                    {"type": "text", "text": PROMPT},
                ],
            }
        ],
    )
    assert out.stop_reason == "end_turn" and out.usage.input_tokens > 0
    assert "ranking" in json.loads(out.content[0].text)
    with pytest.raises(anthropic.APIStatusError) as err:
        client.messages.create(
            model="busy", max_tokens=10, messages=[{"role": "user", "content": PROMPT}]
        )
    assert err.value.status_code == 529
    assert err.value.body["error"]["type"] == "overloaded_error"
    client.close()
