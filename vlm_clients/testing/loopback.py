"""A loopback test server on 127.0.0.1 speaking the three wire protocols, with faults.

A test utility (``vlm_clients.testing``): the labelling code never imports it.

Routes: ``POST .../chat/completions`` (OpenAI-compatible), ``POST /v1/messages``
(Anthropic), ``POST /v1beta/models/{model}:generateContent`` (Gemini). It reads the
scene's ids from the prompt's ``"objects"`` lines and answers a deterministic
permutation of them (a function of protocol, model, prompt text and seed, so reruns
get the same answers), with usage in each protocol's own fields.

Faults are injected by a function ``faults(ctx: RequestContext) -> Fault | None`` called
for every request; ``ctx.attempt`` counts earlier requests with the same content, so
"fail the first two attempts" is ``lambda c: Fault("status", 503) if c.attempt < 2 else None``.
Fault kinds (``FAULT_KINDS``): an HTTP error status (per-protocol error body, optional
``retry-after`` / ``retry-after-ms`` / ``x-should-retry`` headers, Gemini ``RetryInfo``),
a hang past the client's read timeout, a dropped connection, a malformed JSON body,
answers with missing / duplicate / unknown ids, answers in prose and code fences or as a
list, an error inside an HTTP 200 body, a safety block, a refusal, a truncated answer.

Answer styles (``REASONING_STYLES``, the server's ``reasoning``): ``none`` answers the
JSON object alone; ``step_by_step`` answers a few lines of reasoning (one per object,
with a draft ranking in JSON halfway) and then the final JSON ranking on the last line,
as a step-by-step prompt asks; ``auto`` (default) answers step by step when the prompt
contains ``prompt_text.STEP_BY_STEP_MARKER``.

Run it in a thread (``with LoopbackServer(...) as srv: srv.url``) or as its own process
(``python -m vlm_clients.testing.loopback --latency 0.25``), which prints ``PORT <n>``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import hashlib
import json
import re
import threading
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from vlm_clients.prompt_text import STEP_BY_STEP_MARKER

FAULT_KINDS = (
    "status",
    "hang",
    "drop",
    "malformed_json",
    "missing_ids",
    "duplicate_ids",
    "unknown_ids",
    "prose",
    "list_ranking",
    "body_error",
    "safety_block",
    "refusal",
    "length",
)
REASONING_STYLES = ("auto", "none", "step_by_step")
ERROR_STYLES = ("native", "vllm", "vllm_legacy", "string", "openrouter", "gemini_list")
UNKNOWN_ID = 9999
_OBJECT_ID = re.compile(r'^\{"id": (\d+)', re.M)
_GEMINI_PATH = re.compile(r"^/v1beta/models/([^/:]+):generateContent$")
_REASONS = {
    200: "OK",
    400: "Bad Request",
    401: "Unauthorized",
    402: "Payment Required",
    403: "Forbidden",
    404: "Not Found",
    408: "Request Timeout",
    409: "Conflict",
    413: "Payload Too Large",
    422: "Unprocessable Entity",
    429: "Too Many Requests",
    500: "Internal Server Error",
    502: "Bad Gateway",
    503: "Service Unavailable",
    504: "Gateway Timeout",
    529: "Overloaded",
}
_OPENAI_TYPES = {
    400: ("invalid_request_error", None),
    401: ("invalid_request_error", "invalid_api_key"),
    402: ("insufficient_credits", None),
    403: ("permission_error", None),
    404: ("invalid_request_error", "model_not_found"),
    429: ("requests", "rate_limit_exceeded"),
    500: ("server_error", None),
    503: ("server_error", "server_is_overloaded"),
}
_ANTHROPIC_TYPES = {
    400: "invalid_request_error",
    401: "authentication_error",
    402: "billing_error",
    403: "permission_error",
    404: "not_found_error",
    409: "conflict_error",
    413: "request_too_large",
    429: "rate_limit_error",
    500: "api_error",
    504: "timeout_error",
    529: "overloaded_error",
}
_GEMINI_STATUS = {
    400: "INVALID_ARGUMENT",
    403: "PERMISSION_DENIED",
    404: "NOT_FOUND",
    429: "RESOURCE_EXHAUSTED",
    500: "INTERNAL",
    503: "UNAVAILABLE",
    504: "DEADLINE_EXCEEDED",
}


@dataclass(frozen=True)
class Fault:
    """One injected misbehaviour (see the module docstring for ``kind``).

    status: HTTP status for ``status`` faults. code / message: override the error body's
    code and message (e.g. ``code="insufficient_quota"``). retry_after /
    retry_after_ms / should_retry: header values to send. retry_delay: Gemini
    ``RetryInfo.retryDelay`` (e.g. ``"2s"``). style: error-body variant (``ERROR_STYLES``).
    hang_s: how long a ``hang`` waits before answering.
    """

    kind: str
    status: int = 0
    code: str | None = None
    message: str = ""
    retry_after: str | None = None
    retry_after_ms: str | None = None
    should_retry: str | None = None
    retry_delay: str | None = None
    style: str = "native"
    hang_s: float = 30.0

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"kind: one of {FAULT_KINDS}, got {self.kind!r}")
        if self.style not in ERROR_STYLES:
            raise ValueError(f"style: one of {ERROR_STYLES}, got {self.style!r}")


@dataclass(frozen=True)
class RequestContext:
    """What the fault function sees about one request.

    identity: hash of (protocol, model, prompt text, image, seed, max_tokens); attempt: how many
    earlier requests had the same identity; index: requests received before this one.
    """

    protocol: str
    model: str
    text: str
    ids: list[int]
    seed: int | None
    max_tokens: int
    identity: str
    attempt: int
    index: int


FaultFn = Callable[[RequestContext], "Fault | None"]


@dataclass
class _Response:
    status: int
    body: bytes
    headers: dict[str, str] = field(default_factory=dict)
    close: bool = False


class LoopbackServer:
    """HTTP/1.1 server (keep-alive, Content-Length bodies) on ``host``:``port`` (0 = any).

    latency_s: delay before every answer. faults: see the module docstring.
    api_key: when set, requests must carry it in the protocol's auth header (else 401).
    reasoning: answer style, one of ``REASONING_STYLES`` (module docstring).
    Counters: ``received`` (all requests), ``attempts`` (per identity), ``answered``
    (HTTP 200 answers sent).
    """

    def __init__(
        self,
        latency_s: float = 0.0,
        faults: FaultFn | None = None,
        api_key: str | None = None,
        host: str = "127.0.0.1",
        port: int = 0,
        reasoning: str = "auto",
    ) -> None:
        if reasoning not in REASONING_STYLES:
            raise ValueError(f"reasoning: one of {REASONING_STYLES}, got {reasoning!r}")
        self.reasoning = reasoning
        self.latency_s = latency_s
        self.faults = faults
        self.api_key = api_key
        self.host = host
        self.port = port
        self.received = 0
        self.answered = 0
        self.attempts: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._server: asyncio.AbstractServer | None = None
        self._handlers: set[asyncio.Task] = set()
        self._ready = threading.Event()

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    # ---- lifecycle -------------------------------------------------------------------
    async def start_async(self) -> None:
        self._server = await asyncio.start_server(self._handle, self.host, self.port)
        self.port = self._server.sockets[0].getsockname()[1]

    async def stop_async(self) -> None:
        if self._server is not None:
            self._server.close()
        for task in list(self._handlers):
            task.cancel()
        await asyncio.gather(*self._handlers, return_exceptions=True)
        if self._server is not None:
            await self._server.wait_closed()

    def start(self) -> LoopbackServer:
        """Serve from a background thread; returns once the port is bound."""
        self._thread = threading.Thread(target=self._thread_main, daemon=True)
        self._thread.start()
        self._ready.wait()
        return self

    def _thread_main(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        loop.run_until_complete(self.start_async())
        self._ready.set()
        loop.run_forever()
        loop.run_until_complete(self.stop_async())
        loop.close()

    def stop(self) -> None:
        if self._loop is not None and self._thread is not None:
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join()
            self._loop = self._thread = None

    def __enter__(self) -> LoopbackServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ---- HTTP ------------------------------------------------------------------------
    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        self._handlers.add(task)
        try:
            while True:
                request = await _read_request(reader)
                if request is None:
                    break
                resp = await self._respond(*request)
                if resp is None:  # dropped connection
                    break
                writer.write(_encode_response(resp))
                await writer.drain()
                if resp.close:
                    break
        except (ConnectionError, asyncio.IncompleteReadError, ValueError):
            pass
        except asyncio.CancelledError:  # server shutting down: end quietly
            pass
        finally:
            self._handlers.discard(task)
            writer.close()

    async def _respond(
        self, method: str, target: str, headers: dict, body: bytes
    ) -> _Response | None:
        path, _, query = target.partition("?")
        with self._lock:
            index = self.received
            self.received += 1
        if method != "POST":
            return _Response(405, b'{"error":"method not allowed"}')
        protocol, model = _route(path)
        if protocol is None:
            return _Response(404, json.dumps({"error": {"message": f"no route {path}"}}).encode())
        try:
            payload = json.loads(body)
        except ValueError:
            return _error(protocol, 400, Fault("status", 400, message="request body is not JSON"))
        auth = self._check_auth(protocol, headers, query)
        if auth is not None:
            return auth
        parsed = _parse_request(protocol, payload, model)
        if isinstance(parsed, _Response):
            return parsed
        model, text, seed, max_tokens = parsed
        image = hashlib.sha256(_image_of(protocol, payload).encode()).hexdigest()
        identity = hashlib.sha256(
            json.dumps([protocol, model, text, image, seed, max_tokens]).encode()
        ).hexdigest()
        with self._lock:
            attempt = self.attempts[identity]
            self.attempts[identity] += 1
        ids = [int(m) for m in _OBJECT_ID.findall(text)]
        ctx = RequestContext(protocol, model, text, ids, seed, max_tokens, identity, attempt, index)
        fault = self.faults(ctx) if self.faults else None
        if fault is not None and fault.kind == "hang":
            await asyncio.sleep(fault.hang_s)
        elif self.latency_s > 0:
            await asyncio.sleep(self.latency_s)
        if fault is not None and fault.kind == "drop":
            return None
        step = self.reasoning == "step_by_step" or (
            self.reasoning == "auto" and STEP_BY_STEP_MARKER in text
        )
        resp = _answer(ctx, fault, step)
        if resp.status == 200:
            with self._lock:
                self.answered += 1
        return resp

    def _check_auth(self, protocol: str, headers: dict, query: str) -> _Response | None:
        if protocol == "anthropic" and "anthropic-version" not in headers:
            return _error(
                protocol, 400, Fault("status", 400, message="anthropic-version header is required")
            )
        if self.api_key is None:
            return None
        if protocol == "openai":
            given = headers.get("authorization", "").removeprefix("Bearer ")
        elif protocol == "anthropic":  # x-api-key; newer SDKs send the key as a Bearer token
            given = headers.get("x-api-key", "") or headers.get("authorization", "").removeprefix(
                "Bearer "
            )
        else:
            given = headers.get("x-goog-api-key", "") or dict(
                p.split("=", 1) for p in query.split("&") if "=" in p
            ).get("key", "")
        if given == self.api_key:
            return None
        fault = Fault("status", 401, message="Incorrect API key provided.")
        return _error(protocol, 403 if protocol == "gemini" else 401, fault)


async def _read_request(reader: asyncio.StreamReader) -> tuple[str, str, dict, bytes] | None:
    line = await reader.readline()
    if not line:
        return None
    method, target, _ = line.decode("latin-1").split(" ", 2)
    headers: dict[str, str] = {}
    while True:
        raw = await reader.readline()
        if raw in (b"\r\n", b"\n", b""):
            break
        name, _, value = raw.decode("latin-1").partition(":")
        headers[name.strip().lower()] = value.strip()
    if headers.get("transfer-encoding", "").lower() == "chunked":
        body = await _read_chunked(reader)
    else:
        n = int(headers.get("content-length", "0"))
        body = await reader.readexactly(n) if n else b""
    return method, target, headers, body


async def _read_chunked(reader: asyncio.StreamReader) -> bytes:
    parts = []
    while True:
        size = int((await reader.readline()).split(b";")[0], 16)
        if size == 0:
            await reader.readline()
            return b"".join(parts)
        parts.append(await reader.readexactly(size))
        await reader.readline()


def _encode_response(resp: _Response) -> bytes:
    head = [f"HTTP/1.1 {resp.status} {_REASONS.get(resp.status, 'Status')}"]
    headers = {"content-type": "application/json", "content-length": str(len(resp.body))}
    headers.update(resp.headers)
    if resp.close:
        headers["connection"] = "close"
    head += [f"{k}: {v}" for k, v in headers.items()]
    return ("\r\n".join(head) + "\r\n\r\n").encode("latin-1") + resp.body


def _route(path: str) -> tuple[str | None, str]:
    if path.endswith("/chat/completions"):
        return "openai", ""
    if path == "/v1/messages":
        return "anthropic", ""
    m = _GEMINI_PATH.match(path)
    return ("gemini", m.group(1)) if m else (None, "")


def _text_of(parts: object, key: str = "text") -> str:
    if isinstance(parts, str):
        return parts
    if isinstance(parts, list):
        return "".join(str(p.get(key, "")) for p in parts if isinstance(p, dict) and key in p)
    return ""


def _parse_request(
    protocol: str, p: dict, model: str
) -> tuple[str, str, int | None, int] | _Response:
    """(model, user text, seed, max_tokens) or a 400 in the protocol's shape."""
    if protocol == "openai":
        msgs = p.get("messages")
        if not isinstance(msgs, list) or not p.get("model"):
            return _error(
                protocol, 400, Fault("status", 400, message="'model' and 'messages' are required")
            )
        text = "".join(_text_of(m.get("content")) for m in msgs if m.get("role") == "user")
        max_tokens = p.get("max_completion_tokens") or p.get("max_tokens") or 4096
        return p["model"], text, p.get("seed"), int(max_tokens)
    if protocol == "anthropic":
        if "max_tokens" not in p or not p.get("model") or not isinstance(p.get("messages"), list):
            return _error(protocol, 400, Fault("status", 400, message="max_tokens: Field required"))
        text = "".join(_text_of(m.get("content")) for m in p["messages"])
        return p["model"], text, None, int(p["max_tokens"])
    contents = p.get("contents")
    if not isinstance(contents, list):
        return _error(protocol, 400, Fault("status", 400, message="contents is required"))
    text = "".join(_text_of(c.get("parts")) for c in contents if isinstance(c, dict))
    gen = p.get("generationConfig") or p.get("generation_config") or {}
    max_tokens = gen.get("maxOutputTokens") or gen.get("max_output_tokens") or 8192
    return model, text, gen.get("seed"), int(max_tokens)


def _image_of(protocol: str, p: dict) -> str:
    """The base64 image payload of a request ("" when none), for the request identity."""
    found = []
    for m in p.get("messages") or p.get("contents") or []:
        parts = m.get("content") if protocol != "gemini" else m.get("parts")
        for part in parts if isinstance(parts, list) else []:
            if not isinstance(part, dict):
                continue
            img = part.get("image_url") or part.get("source") or part.get("inlineData") or {}
            if isinstance(img, dict):
                found.append(str(img.get("url") or img.get("data") or ""))
    return "".join(found)


def _ranking(ctx: RequestContext) -> list[int]:
    digest = hashlib.sha256(ctx.identity.encode()).digest()
    rng = np.random.default_rng(int.from_bytes(digest[:8], "little"))
    return [ctx.ids[i] for i in rng.permutation(len(ctx.ids))]


def _reasoning_text(ctx: RequestContext, ranking: list[int]) -> str:
    """A short step-by-step preamble: one line per object and a draft ranking (reversed)."""
    lines = ["Let me go through the objects step by step."]
    for rank, i in enumerate(ranking):
        lines.append(f"- Object {i}: I would pick it as number {rank + 1}.")
    draft = " -> ".join(str(i) for i in reversed(ranking))
    lines.append(f'A first draft was {{"ranking": "{draft}"}}, but the criteria favour:')
    return "\n".join(lines)


def _answer_text(ctx: RequestContext, fault: Fault | None, step: bool = False) -> str:
    ranking = _ranking(ctx)
    kind = fault.kind if fault else ""
    if kind == "missing_ids" and ranking:
        ranking = ranking[:-1]
    elif kind == "duplicate_ids" and ranking:
        ranking = [*ranking, ranking[0]]
    elif kind == "unknown_ids":
        ranking = [*ranking, UNKNOWN_ID]
    if kind == "list_ranking":
        text = json.dumps({"ranking": ranking})
    else:
        text = json.dumps({"ranking": " -> ".join(str(i) for i in ranking)})
    if step:
        text = _reasoning_text(ctx, _ranking(ctx)) + "\n" + text
    if kind == "prose":
        return f"Let me think step by step.\n```json\n{text}\n```\nThat is the order."
    if kind == "length":
        return text[: max(1, len(text) // 2)]
    return text


def _answer(ctx: RequestContext, fault: Fault | None, step: bool = False) -> _Response:
    kind = fault.kind if fault else ""
    if kind == "status":
        return _error(ctx.protocol, fault.status, fault)
    if kind == "malformed_json":
        return _Response(200, b'{"id": "x", "choices": [{"message": {"content": "{\\"ranking')
    if kind == "body_error":
        return _body_error(ctx, fault)
    text = _answer_text(ctx, fault, step)
    usage_in = max(1, len(ctx.text) // 4)
    usage_out = max(1, len(text) // 4)
    rid = f"req_{ctx.identity[:12]}_{ctx.attempt}"
    build = {"openai": _openai_body, "anthropic": _anthropic_body, "gemini": _gemini_body}
    body = build[ctx.protocol](ctx, text, kind, usage_in, usage_out)
    id_header = "request-id" if ctx.protocol == "anthropic" else "x-request-id"
    return _Response(200, json.dumps(body).encode(), {id_header: rid})


def _openai_body(ctx: RequestContext, text: str, kind: str, n_in: int, n_out: int) -> dict:
    message = {"role": "assistant", "content": text, "refusal": None}
    finish = "length" if kind == "length" else "stop"
    if kind == "refusal":
        message = {"role": "assistant", "content": None, "refusal": "I can't help with that."}
    elif kind == "safety_block":
        message, finish = {"role": "assistant", "content": None, "refusal": None}, "content_filter"
    return {
        "id": f"chatcmpl-{ctx.identity[:10]}",
        "object": "chat.completion",
        "created": 1741570283,
        "model": ctx.model,
        "choices": [{"index": 0, "message": message, "logprobs": None, "finish_reason": finish}],
        "usage": {"prompt_tokens": n_in, "completion_tokens": n_out, "total_tokens": n_in + n_out},
        "system_fingerprint": "fp_loopback",
    }


def _anthropic_body(ctx: RequestContext, text: str, kind: str, n_in: int, n_out: int) -> dict:
    stop = {"length": "max_tokens", "refusal": "refusal", "safety_block": "refusal"}.get(
        kind, "end_turn"
    )
    content = [] if stop == "refusal" else [{"type": "text", "text": text}]
    return {
        "id": f"msg_{ctx.identity[:12]}",
        "type": "message",
        "role": "assistant",
        "model": ctx.model,
        "content": content,
        "stop_reason": stop,
        "stop_sequence": None,
        "usage": {
            "input_tokens": n_in,
            "output_tokens": n_out,
            "cache_creation_input_tokens": 0,
            "cache_read_input_tokens": 0,
        },
    }


def _gemini_body(ctx: RequestContext, text: str, kind: str, n_in: int, n_out: int) -> dict:
    usage = {
        "promptTokenCount": n_in,
        "candidatesTokenCount": n_out,
        "totalTokenCount": n_in + n_out,
    }
    if kind in ("safety_block", "refusal"):
        return {"promptFeedback": {"blockReason": "SAFETY"}, "usageMetadata": usage}
    finish = "MAX_TOKENS" if kind == "length" else "STOP"
    cand = {
        "content": {"role": "model", "parts": [{"text": text}]},
        "finishReason": finish,
        "index": 0,
    }
    return {"candidates": [cand], "usageMetadata": usage, "modelVersion": ctx.model}


def _body_error(ctx: RequestContext, fault: Fault) -> _Response:
    msg = fault.message or "Provider returned error"
    if ctx.protocol == "openai":  # OpenRouter: the model started, the error is in the choice
        choice = {
            "index": 0,
            "message": {"role": "assistant", "content": ""},
            "finish_reason": "error",
            "error": {"code": 502, "message": msg},
        }
        return _Response(200, json.dumps({"id": "gen-1", "choices": [choice]}).encode())
    if ctx.protocol == "anthropic":
        body = {"type": "error", "error": {"type": "api_error", "message": msg}}
        return _Response(200, json.dumps(body).encode())
    return _Response(
        200, json.dumps({"error": {"code": 500, "message": msg, "status": "INTERNAL"}}).encode()
    )


def _error(protocol: str, status: int, fault: Fault) -> _Response:
    """An error response in the protocol's (and the fault's style's) shape."""
    msg = fault.message or _REASONS.get(status, "error")
    headers = {}
    if fault.retry_after is not None:
        headers["retry-after"] = fault.retry_after
    if fault.retry_after_ms is not None:
        headers["retry-after-ms"] = fault.retry_after_ms
    if fault.should_retry is not None:
        headers["x-should-retry"] = fault.should_retry
    if protocol == "anthropic":
        body: object = _anthropic_error(status, fault, msg)
        headers["request-id"] = "req_loopback_error"
    elif protocol == "gemini":
        body = _gemini_error(status, fault, msg)
    else:
        body = _openai_error(status, fault, msg)
        headers["x-request-id"] = "req_loopback_error"
    return _Response(status, json.dumps(body).encode(), headers)


def _openai_error(status: int, fault: Fault, msg: str) -> dict:
    etype, code = _OPENAI_TYPES.get(status, ("server_error" if status >= 500 else "error", None))
    code = fault.code if fault.code is not None else code
    if fault.style == "string":
        return {"error": msg}
    if fault.style == "vllm":
        return {
            "error": {
                "message": msg,
                "type": _REASONS.get(status, "Error"),
                "param": None,
                "code": status,
            }
        }
    if fault.style == "vllm_legacy":
        return {
            "object": "error",
            "message": msg,
            "type": "BadRequestError",
            "param": None,
            "code": status,
        }
    if fault.style == "openrouter":
        meta = {
            "raw": json.dumps({"error": {"code": 500, "status": "INTERNAL"}}),
            "provider_name": "Loopback",
        }
        return {"error": {"message": msg, "code": status, "metadata": meta}, "user_id": "user_1"}
    return {"error": {"message": msg, "type": etype, "param": None, "code": code}}


def _anthropic_error(status: int, fault: Fault, msg: str) -> dict:
    err: dict = {"type": _ANTHROPIC_TYPES.get(status, "api_error"), "message": msg}
    if fault.code is not None:
        err["details"] = {"error_code": fault.code}
    return {"type": "error", "error": err, "request_id": "req_loopback_error"}


def _gemini_error(status: int, fault: Fault, msg: str) -> object:
    details = []
    if fault.code is not None:
        details.append(
            {
                "@type": "type.googleapis.com/google.rpc.QuotaFailure",
                "violations": [{"quotaId": fault.code}],
            }
        )
    if fault.retry_delay is not None:
        details.append(
            {"@type": "type.googleapis.com/google.rpc.RetryInfo", "retryDelay": fault.retry_delay}
        )
    body = {
        "error": {
            "code": status,
            "message": msg,
            "status": _GEMINI_STATUS.get(status, "UNKNOWN"),
            "details": details,
        }
    }
    return [body] if fault.style == "gemini_list" else body


async def _serve_forever(latency_s: float, port: int, reasoning: str) -> None:
    server = LoopbackServer(latency_s=latency_s, port=port, reasoning=reasoning)
    await server.start_async()
    print(f"PORT {server.port}", flush=True)
    await asyncio.Event().wait()


def main(argv: list[str] | None = None) -> None:
    """Serve (no faults) until killed; prints ``PORT <n>`` once listening."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--latency", type=float, default=0.0, help="seconds before each answer")
    ap.add_argument("--port", type=int, default=0)
    ap.add_argument("--reasoning", choices=REASONING_STYLES, default="auto", help="answer style")
    args = ap.parse_args(argv)
    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(_serve_forever(args.latency, args.port, args.reasoning))


if __name__ == "__main__":
    main()
