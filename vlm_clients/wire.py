"""Provider-independent request and reply types, and tolerant error-body parsing.

A provider module turns a ``Call`` into an ``HttpRequest`` and an HTTP response into a
``Reply``. Error bodies are normalised into ``ErrorInfo`` whatever their shape:

- OpenAI / DashScope / Ollama: ``{"error": {"message", "type", "param", "code": str|null}}``
- vLLM >= 0.10.1: the same with an int ``code``; older vLLM: flat
  ``{"object": "error", "message", "type", "code": int}``; its 401: ``{"error": "Unauthorized"}``
- OpenRouter: ``{"error": {"code": int, "message", "metadata": {...}}}``
- Anthropic: ``{"type": "error", "error": {"type", "message"}, "request_id"}``
- Gemini: google.rpc Status ``{"error": {"code", "message", "status", "details": [...]}}``,
  possibly wrapped in a one-element list.
"""

from __future__ import annotations

import email.utils
import json
import re
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

ANSWER = "answer"
BLOCKED = "blocked"
ERROR = "error"

FINISH_STOP = "stop"
FINISH_LENGTH = "length"

_DURATION = re.compile(r"^\s*([0-9]*\.?[0-9]+)\s*s\s*$")


@dataclass(frozen=True)
class Call:
    """The content of one model request, before any wire format is applied.

    image_b64: base64 of the encoded prompt image ("" = text only); image_mime its type.
    seed: None for providers/samples without a seed.
    """

    model: str
    system: str
    text: str
    image_b64: str
    image_mime: str
    temperature: float
    top_p: float | None
    seed: int | None
    max_tokens: int
    structured_output: str
    image_detail: str


@dataclass(frozen=True)
class HttpRequest:
    """A POST to send: absolute url, headers (may hold the key: never log), JSON body bytes."""

    url: str
    headers: dict[str, str]
    body: bytes


@dataclass
class ErrorInfo:
    """A failed attempt, normalised. status 0 = no HTTP response (timeout, connection).

    code / type: as strings ("" when absent); details: other machine-readable codes
    found in the body (Anthropic ``details.error_code``, Gemini quota ids, ...).
    retry_after_s: the server's hint, seconds; should_retry: ``x-should-retry``.
    """

    status: int
    message: str
    code: str = ""
    type: str = ""
    details: list[str] = field(default_factory=list)
    retry_after_s: float | None = None
    should_retry: bool | None = None
    cause: str = ""
    """Short failure class for summaries: one of ``CAUSES``, or "" = ``HTTP <status>``."""

    @property
    def category(self) -> str:
        """The cause a run summary counts: ``connection refused``, ``DNS``, ``HTTP 401`` ..."""
        return self.cause or (f"HTTP {self.status}" if self.status else "no response")

    def summary(self) -> str:
        head = f"HTTP {self.status}" if self.status else "no response"
        if self.cause and self.status:
            head = f"{head}, {self.cause}"
        elif self.cause:
            head = self.cause
        tags = ", ".join(t for t in (self.type, self.code, *self.details) if t)
        return f"{head} ({tags}): {self.message}" if tags else f"{head}: {self.message}"


REFUSED = "connection refused"
DNS = "DNS lookup failed"
TLS = "TLS error"
CONNECT_TIMEOUT = "connect timeout"
TIMEOUT = "timeout"
DROPPED = "connection dropped"
CONNECTION = "connection error"
NON_JSON = "non-JSON body"
CAUSES = (REFUSED, DNS, TLS, CONNECT_TIMEOUT, TIMEOUT, DROPPED, CONNECTION, NON_JSON)
"""Failure classes without a usable HTTP answer (``ErrorInfo.cause``)."""
NEVER_TRANSIENT = frozenset({TLS})
"""Causes that a retry cannot fix (a certificate or protocol mismatch)."""


def transport_error_info(exc: BaseException) -> ErrorInfo:
    """``ErrorInfo`` (status 0) for an httpx transport exception, naming its root cause.

    The cause is read from the exception chain: ``ConnectionRefusedError`` -> connection
    refused; ``socket.gaierror`` -> DNS; ``ssl.SSLError`` -> TLS; httpx's
    ``ConnectTimeout`` / other ``TimeoutException`` -> connect timeout / timeout;
    ``RemoteProtocolError`` / ``ReadError`` -> connection dropped.
    """
    import socket
    import ssl

    chain, seen = [], exc
    while seen is not None and len(chain) < 8:
        chain.append(seen)
        seen = seen.__cause__ or seen.__context__
    names = {type(e).__name__ for e in chain}
    text = " ".join(str(e) for e in chain).lower()
    if any(isinstance(e, ssl.SSLError) for e in chain) or "ssl" in text or "certificate" in text:
        cause = TLS
    elif any(isinstance(e, socket.gaierror) for e in chain) or "name or service" in text:
        cause = DNS
    elif any(isinstance(e, ConnectionRefusedError) for e in chain) or "refused" in text:
        cause = REFUSED
    elif "ConnectTimeout" in names:
        cause = CONNECT_TIMEOUT
    elif any("Timeout" in n for n in names):
        cause = TIMEOUT
    elif names & {"RemoteProtocolError", "ReadError", "WriteError"}:
        cause = DROPPED
    else:
        cause = CONNECTION
    detail = str(exc) or type(exc).__name__
    return ErrorInfo(0, f"{type(exc).__name__}: {detail}"[:300], cause=cause)


@dataclass
class Reply:
    """One provider response, normalised.

    outcome: ``answer`` (text to parse), ``blocked`` (refusal or safety block: terminal,
    cacheable) or ``error`` (see ``error``; retried or stopping per ``retry.classify``).
    finish: ``stop``, ``length`` or the provider's own reason, lower-cased.
    input_tokens / output_tokens: billed tokens (None = not reported).
    reported_cost: USD reported by the provider (OpenRouter ``usage.cost``), else None.
    """

    outcome: str
    text: str = ""
    finish: str = ""
    input_tokens: int | None = None
    output_tokens: int | None = None
    reported_cost: float | None = None
    error: ErrorInfo | None = None
    request_id: str = ""
    raw_body: str = ""


def load_json(body: bytes) -> object | None:
    """Decoded JSON, or None when the body is not JSON."""
    try:
        return json.loads(body)
    except (ValueError, UnicodeDecodeError):
        return None


def parse_duration(value: str) -> float | None:
    """Seconds from a google.protobuf.Duration string such as ``"37s"`` or ``"1.5s"``."""
    m = _DURATION.match(value)
    return float(m.group(1)) if m else None


def retry_after_from_headers(headers: Mapping[str, str], now: float | None = None) -> float | None:
    """Seconds to wait per ``retry-after-ms``, then ``retry-after`` (seconds or HTTP-date)."""
    ms = headers.get("retry-after-ms")
    if ms is not None:
        try:
            return max(0.0, float(ms) / 1000.0)
        except ValueError:
            pass
    ra = headers.get("retry-after")
    if ra is None:
        return None
    try:
        return max(0.0, float(ra))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(ra)
    except (TypeError, ValueError):
        return None
    if when is None:
        return None
    return max(0.0, when.timestamp() - (time.time() if now is None else now))


def _should_retry(headers: Mapping[str, str]) -> bool | None:
    value = headers.get("x-should-retry", "").strip().lower()
    return {"true": True, "false": False}.get(value)


def _as_str(value: object) -> str:
    return "" if value is None else str(value)


def _detail_codes(err: Mapping) -> tuple[list[str], float | None]:
    """Machine-readable codes in ``details`` / ``metadata`` and a Gemini RetryInfo delay."""
    codes: list[str] = []
    delay = None
    details = err.get("details")
    if isinstance(details, Mapping):
        details = [details]
    for d in details if isinstance(details, list) else []:
        if not isinstance(d, Mapping):
            continue
        if "error_code" in d:
            codes.append(_as_str(d["error_code"]))
        if "retryDelay" in d:
            delay = parse_duration(_as_str(d["retryDelay"]))
        for v in d.get("violations", []) if isinstance(d.get("violations"), list) else []:
            if isinstance(v, Mapping) and v.get("quotaId"):
                codes.append(_as_str(v["quotaId"]))
        if d.get("reason"):
            codes.append(_as_str(d["reason"]))
    meta = err.get("metadata")
    if isinstance(meta, Mapping) and meta.get("provider_name"):
        codes.append(f"provider={meta['provider_name']}")
    return codes, delay


def error_from_body(status: int, headers: Mapping[str, str], body: object) -> ErrorInfo:
    """Normalise any documented error body (or a non-JSON one) into ``ErrorInfo``."""
    if isinstance(body, list) and body:
        body = body[0]  # Gemini sometimes wraps the Status in a list
    hint = retry_after_from_headers(headers)
    should = _should_retry(headers)
    if isinstance(body, (str, bytes)):
        text = body.decode("utf-8", "replace") if isinstance(body, bytes) else body
        message = f"{text.strip()[:200]!r}" if text.strip() else "empty body"
        return ErrorInfo(status, message, retry_after_s=hint, should_retry=should, cause=NON_JSON)
    if not isinstance(body, Mapping):
        text = "" if body is None else json.dumps(body)
        return ErrorInfo(
            status, text[:300] or "no error body", retry_after_s=hint, should_retry=should
        )
    err = body.get("error", body)
    if isinstance(err, str):
        return ErrorInfo(status, err, retry_after_s=hint, should_retry=should)
    if not isinstance(err, Mapping):
        return ErrorInfo(status, json.dumps(body)[:300], retry_after_s=hint, should_retry=should)
    codes, delay = _detail_codes(err)
    return ErrorInfo(
        status=status,
        message=_as_str(err.get("message")) or json.dumps(err)[:300],
        code=_as_str(err.get("code")),
        type=_as_str(err.get("type") or err.get("status")),
        details=codes,
        retry_after_s=hint if hint is not None else delay,
        should_retry=should,
    )


def header_request_id(headers: Mapping[str, str]) -> str:
    return headers.get("x-request-id") or headers.get("request-id") or ""


def as_int(value: object) -> int | None:
    """An int from a usage field, or None when absent or not a number."""
    if isinstance(value, bool):
        return None
    if isinstance(value, (int, float)):
        return int(value)
    return None
