"""The batch engine: K labels per sample from every configured labeller, never paying twice.

Outline of a run (``label_requests``):

1. One ``_Endpoint`` per labeller: provider spec, base URL, key (read from the
   environment by name), rate buckets, a shared pause gate, a stop reason.
2. Offline labellers fill their rows at once (no network).
3. Each HTTP labeller gets ``concurrency`` workers on one shared ``httpx.AsyncClient``;
   a worker takes a label slot (request, sample index) and runs ``_label_slot``:
   cache lookup -> send with retries -> cache the answer -> parse -> re-ask or keep.
4. A stopping error (bad key, quota, a too-long Retry-After, ...) stops that
   labeller: its in-flight requests finish, its other slots become failed rows that
   say why, and a later run with the same cache resumes where this one stopped.

Before anything: ``check_credentials`` refuses a run whose labeller needs an API key
that the environment does not hold; it raises before a request is sent or the cache
file is created.

An unreachable endpoint fails within a stated bound: a labeller that has never had
an HTTP response stops after ``UNREACHABLE_ATTEMPTS`` consecutive attempts without
one (connection refused, DNS, TLS, timeouts), and at once on a TLS error. Attempts of
its workers run in parallel, so with the default policy the labeller stops within
``UNREACHABLE_ATTEMPTS * (connect_timeout_s + backoff_base_s * 2)`` seconds when
connections fail (about 36 s; a refused connection fails in milliseconds, so well under
a second), or ``UNREACHABLE_ATTEMPTS * read_timeout_s`` for a server that accepts
connections and never answers. Once an endpoint has answered, failures without a
response are retried per ``vlm_clients.retry``.

Every failed label names its cause (``LabelRow.cause``: connection refused, DNS lookup
failed, TLS error, timeout, non-JSON body, ``HTTP <status>``); the error text holds the
provider's message. ``LabelRunResult.failure_summary()`` is one line counting them.

Exceptions of httpx used here: ``TimeoutException`` (connect/read/write/pool) and the
other ``TransportError`` subclasses (connection refused or dropped, protocol errors);
both count as "no response" (``wire.transport_error_info`` names the root cause) and
are retried, within the bound above.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import time
import urllib.request
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
from tqdm import tqdm

from schemas.progress import bars_enabled
from vlm_clients.answers import parse_answer
from vlm_clients.cache import ResponseCache
from vlm_clients.calls import (
    call_key,
    check_credentials,
    estimate_input_tokens,
    make_call,
    reply_cost,
)
from vlm_clients.config import LabelConfig, LabelerConfig
from vlm_clients.labels import (
    LabelRequest,
    LabelRow,
    LabelRunResult,
    RunTotals,
    samples_without_valid_label,
)
from vlm_clients.offline import simulated_ranking
from vlm_clients.prompt_text import (
    prompt_version,
)
from vlm_clients.providers import PROVIDERS, ProviderSpec
from vlm_clients.ratelimit import Gate, TokenBucket
from vlm_clients.retry import PAUSE_ALL_STATUS, STOP, classify, retry_delay
from vlm_clients.transport import ShardedTransport
from vlm_clients.urls import redact_logger
from vlm_clients.wire import (
    BLOCKED,
    ERROR,
    FINISH_LENGTH,
    NEVER_TRANSIENT,
    Call,
    ErrorInfo,
    Reply,
    transport_error_info,
)

UNREACHABLE_ATTEMPTS = 3
"""Consecutive attempts without any HTTP response, from a labeller that never had one,
after which the endpoint counts as unreachable and the labeller stops."""


@dataclass
class _Endpoint:
    """Runtime state of one labeller."""

    lab: LabelerConfig
    spec: ProviderSpec | None
    base_url: str
    api_key: str
    gate: Gate
    rpm: TokenBucket | None
    tpm: TokenBucket | None
    stop_reason: str = ""
    stopped: asyncio.Event = field(default_factory=asyncio.Event)
    answered: bool = False
    """Whether any HTTP response came back from this endpoint in this run."""
    no_response_streak: int = 0

    def stop(self, reason: str) -> None:
        if not self.stop_reason:
            self.stop_reason = reason
        self.stopped.set()

    def redact(self, text: str) -> str:
        return text.replace(self.api_key, "***") if self.api_key else text


@dataclass
class _Tally:
    """Usage of one label slot across its attempts."""

    input_tokens: int = 0
    output_tokens: int = 0
    cost_usd: float = 0.0
    latency_s: float = 0.0
    attempts: int = 0
    fresh: int = 0

    def add(self, reply: Reply, latency_s: float, lab: LabelerConfig, fresh: bool) -> None:
        self.input_tokens += reply.input_tokens or 0
        self.output_tokens += reply.output_tokens or 0
        self.cost_usd += reply_cost(reply, lab)
        self.latency_s += latency_s
        self.fresh += int(fresh)


@dataclass
class _Failure:
    reason: str
    stop: bool
    cause: str = ""


def _make_endpoint(lab: LabelerConfig) -> _Endpoint:
    spec = None if lab.simulated else PROVIDERS.get(lab.provider)
    if not lab.simulated and spec is None:
        raise ValueError(f"provider: unknown {lab.provider!r}; known: {sorted(PROVIDERS)}")
    ep = _Endpoint(
        lab=lab,
        spec=spec,
        base_url=lab.base_url or (spec.default_base_url if spec else ""),
        api_key=os.environ.get(lab.api_key_env, "") if lab.api_key_env else "",
        gate=Gate(),
        rpm=TokenBucket(lab.rpm) if lab.rpm > 0 else None,
        tpm=TokenBucket(lab.tpm) if lab.tpm > 0 else None,
    )
    if spec is not None and lab.api_key_env and not ep.api_key:
        ep.stop(f"environment variable {lab.api_key_env} is not set (labeller {lab.name})")
    elif spec is not None and spec.needs_key and not lab.api_key_env:
        ep.stop(f"provider {lab.provider} needs a key: set api_key_env (labeller {lab.name})")
    return ep


class _Run:
    """One run's shared state: config, cache, client, rows and totals."""

    def __init__(
        self, requests: list[LabelRequest], cfg: LabelConfig, cache: ResponseCache
    ) -> None:
        self.requests = requests
        self.cfg = cfg
        self.cache = cache
        self.version = prompt_version(cfg.render, cfg.prompt)
        self.rng = np.random.default_rng(cfg.retry.jitter_seed)
        self.totals = RunTotals()
        self.client: httpx.AsyncClient | None = None
        self.lab_index = {lab.name: i for i, lab in enumerate(cfg.labelers)}
        self.timeout = httpx.Timeout(
            connect=cfg.retry.connect_timeout_s,
            read=cfg.retry.read_timeout_s,
            write=cfg.retry.write_timeout_s,
            pool=cfg.retry.pool_timeout_s,
        )

    def row(self, ep: _Endpoint, req: LabelRequest, k: int, tally: _Tally, **kw) -> LabelRow:
        base = {
            "sample_id": req.sample_id,
            "labeler": ep.lab.name,
            "model": ep.lab.model or ep.lab.provider,
            "prompt_version": self.version,
            "sample_index": k,
            "ranking": [],
            "valid": False,
            "error": "",
            "raw_text": "",
            "latency_s": tally.latency_s,
            "input_tokens": tally.input_tokens,
            "output_tokens": tally.output_tokens,
            "cost_usd": tally.cost_usd,
            "simulated": ep.lab.simulated,
            "cached": tally.attempts > 0 and tally.fresh == 0,
            "attempts": tally.attempts,
            "cause": "",
        }
        base.update(kw)
        if "error" in kw:
            base["error"] = ep.redact(kw["error"])
        return LabelRow(**base)

    def offline_row(self, ep: _Endpoint, req: LabelRequest, k: int) -> LabelRow:
        lab = ep.lab
        if req.reference_order is None:
            return self.row(
                ep,
                req,
                k,
                _Tally(),
                error="offline labeller needs reference_order",
                failed=True,
                cause="no reference order",
            )
        ranking = simulated_ranking(
            req.sample_id, lab.name, k, req.reference_order, lab.pl_temperature
        )
        parsed = parse_answer('{"ranking": "' + " -> ".join(map(str, ranking)) + '"}', req.ids)
        model = lab.model or f"plackett-luce(T={lab.pl_temperature:g})"
        return self.row(
            ep,
            req,
            k,
            _Tally(),
            model=model,
            ranking=parsed.ranking,
            valid=parsed.valid,
            error=parsed.error,
            raw_text=" -> ".join(map(str, ranking)),
        )

    async def send(
        self, ep: _Endpoint, call: Call, req: LabelRequest
    ) -> tuple[Reply, float] | _Failure:
        """One request with retries; an answer/block, or why it failed (and whether to stop)."""
        assert ep.spec is not None and self.client is not None
        http = ep.spec.build_request(call, ep.base_url, ep.api_key)
        tokens = estimate_input_tokens(req, ep.spec) + call.max_tokens
        policy = self.cfg.retry
        last: ErrorInfo | None = None
        for attempt in range(policy.max_attempts):
            if ep.stop_reason:
                return _Failure(
                    f"not sent: labeller stopped: {ep.stop_reason}", stop=False, cause="not sent"
                )
            await ep.gate.wait()
            if ep.rpm is not None:
                await ep.rpm.acquire(1)
            if ep.tpm is not None:
                await ep.tpm.acquire(tokens)
            reply, latency = await self._post(ep, http)
            if reply.outcome != ERROR:
                return reply, latency
            last = reply.error
            unreachable = self._unreachable(ep, last)
            if unreachable is not None:
                return unreachable
            decision = classify(last, policy)
            if decision.action == STOP:
                return _Failure(decision.reason, stop=True, cause=last.category)
            if attempt + 1 == policy.max_attempts:
                break
            delay = retry_delay(last, attempt, policy, self.rng)
            if last.status in PAUSE_ALL_STATUS:
                ep.gate.pause(delay)
            await self._sleep(ep, delay)
        summary = last.summary() if last else "no attempt"
        return _Failure(
            f"gave up after {policy.max_attempts} attempts: {summary}",
            stop=False,
            cause=last.category if last else "",
        )

    @staticmethod
    def _unreachable(ep: _Endpoint, err: ErrorInfo) -> _Failure | None:
        """Stop a labeller whose endpoint never answered (see the module docstring's bound)."""
        if err.status != 0:
            ep.answered, ep.no_response_streak = True, 0
            return None
        if ep.answered:
            return None
        ep.no_response_streak += 1
        if err.cause in NEVER_TRANSIENT or ep.no_response_streak >= UNREACHABLE_ATTEMPTS:
            return _Failure(
                f"endpoint {ep.base_url} unreachable ({err.category}) after "
                f"{ep.no_response_streak} attempt(s) without a response: {err.message}",
                stop=True,
                cause=err.category,
            )
        return None

    async def _post(self, ep: _Endpoint, http) -> tuple[Reply, float]:
        t0 = time.perf_counter()
        self.totals.sent += 1
        try:
            resp = await self.client.post(
                http.url, headers=http.headers, content=http.body, timeout=self.timeout
            )
        except httpx.TransportError as exc:  # TimeoutException included
            return Reply(ERROR, error=transport_error_info(exc)), 0.0
        ep.answered, ep.no_response_streak = True, 0
        reply = ep.spec.parse_reply(resp.status_code, resp.headers, resp.content)
        return reply, time.perf_counter() - t0

    @staticmethod
    async def _sleep(ep: _Endpoint, seconds: float) -> None:
        """Sleep, waking early when the labeller stops."""
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(ep.stopped.wait(), timeout=seconds)

    async def label_slot(self, ep: _Endpoint, req: LabelRequest, k: int) -> LabelRow:
        """All attempts of one label: cached or sent, parsed, re-asked per the policy."""
        lab, tally = ep.lab, _Tally()
        reask, note, max_tokens = 0, "", lab.max_tokens
        while True:
            call = make_call(req, lab, ep.spec, k, reask, note, max_tokens)
            key = call_key(lab, call, req, k, reask)
            hit = self.cache.get(key)
            if hit is not None:
                reply, latency, fresh = hit.reply, hit.latency_s, False
                self.totals.cache_hits += 1
            else:
                if ep.stop_reason:
                    return self.row(
                        ep,
                        req,
                        k,
                        tally,
                        failed=True,
                        error=f"not sent: labeller stopped: {ep.stop_reason}",
                        cause="not sent",
                    )
                sent = await self.send(ep, call, req)
                if isinstance(sent, _Failure):
                    if sent.stop:
                        ep.stop(ep.redact(sent.reason))
                    return self.row(
                        ep, req, k, tally, failed=True, error=sent.reason, cause=sent.cause
                    )
                reply, latency = sent
                fresh = True
                self.cache.put(key, lab.provider, lab.model, reply, latency)
                self.totals.cost_usd_sent += reply_cost(reply, lab)
            tally.attempts += 1
            tally.add(reply, latency, lab, fresh)
            if reply.outcome == BLOCKED:
                return self.row(
                    ep,
                    req,
                    k,
                    tally,
                    raw_text=reply.text,
                    error=f"blocked ({reply.finish})",
                    reasks=reask,
                    cause="blocked",
                )
            if reply.finish == FINISH_LENGTH:
                error = f"truncated at max_tokens={max_tokens} (finish_reason length)"
                if reask < self.cfg.max_reasks:
                    reask, note, max_tokens = reask + 1, "the answer was cut off", max_tokens * 2
                    continue
                return self.row(
                    ep,
                    req,
                    k,
                    tally,
                    raw_text=reply.text,
                    error=error,
                    reasks=reask,
                    cause="truncated",
                )
            parsed = parse_answer(reply.text, req.ids)
            if parsed.valid or self.cfg.invalid_policy == "partial" or reask >= self.cfg.max_reasks:
                return self.row(
                    ep,
                    req,
                    k,
                    tally,
                    ranking=parsed.ranking,
                    valid=parsed.valid,
                    error=parsed.error,
                    raw_text=reply.text,
                    reasks=reask,
                    cause="" if parsed.valid else "invalid answer",
                )
            reask, note = reask + 1, parsed.error

    async def worker(self, ep: _Endpoint, queue: deque, rows: dict, bar: tqdm) -> None:
        while queue:
            slot = queue.popleft()
            req_i, k = slot
            rows[(req_i, self.lab_index[ep.lab.name], k)] = await self.label_slot(
                ep, self.requests[req_i], k
            )
            bar.update(1)

    async def run(
        self, transport: httpx.AsyncBaseTransport | None, progress: bool
    ) -> LabelRunResult:
        t0 = time.perf_counter()
        endpoints = [_make_endpoint(lab) for lab in self.cfg.labelers]
        rows: dict[tuple[int, int, int], LabelRow] = {}
        http_eps = [ep for ep in endpoints if ep.spec is not None]
        n_slots = sum(len(self.requests) * ep.lab.samples for ep in endpoints)
        with tqdm(
            total=n_slots, disable=not bars_enabled(progress), desc="label", unit="label"
        ) as bar:
            for li, ep in enumerate(endpoints):
                if ep.spec is None:
                    for ri, req in enumerate(self.requests):
                        for k in range(ep.lab.samples):
                            rows[(ri, li, k)] = self.offline_row(ep, req, k)
                    bar.update(len(self.requests) * ep.lab.samples)
            if http_eps:
                await self._run_http(http_eps, rows, bar, transport)
        result_rows = [rows[key] for key in sorted(rows)]
        self._finish_totals(result_rows, time.perf_counter() - t0)
        stopped = {ep.lab.name: ep.stop_reason for ep in endpoints if ep.stop_reason}
        return LabelRunResult(result_rows, self.totals, stopped)

    async def _run_http(self, eps: list[_Endpoint], rows: dict, bar: tqdm, transport) -> None:
        conns = sum(ep.lab.concurrency for ep in eps)
        redact_logger("httpx")  # httpx logs each request's URL at INFO
        limits = httpx.Limits(max_connections=conns, max_keepalive_connections=conns)
        if transport is None and not (self.cfg.trust_env and urllib.request.getproxies()):
            transport = ShardedTransport(conns)  # env proxies need httpx's own transports
        async with httpx.AsyncClient(
            transport=transport, limits=limits, timeout=self.timeout, trust_env=self.cfg.trust_env
        ) as client:
            self.client = client
            tasks = []
            for ep in eps:
                queue = deque(
                    (ri, k) for ri in range(len(self.requests)) for k in range(ep.lab.samples)
                )
                n = min(ep.lab.concurrency, len(queue))
                tasks += [asyncio.create_task(self.worker(ep, queue, rows, bar)) for _ in range(n)]
            await asyncio.gather(*tasks)
            self.client = None

    def _finish_totals(self, rows: list[LabelRow], wall_s: float) -> None:
        t = self.totals
        t.labels = len(rows)
        t.valid = sum(r.valid for r in rows)
        t.failed = sum(r.failed for r in rows)
        t.invalid = t.labels - t.valid - t.failed
        t.input_tokens = sum(r.input_tokens for r in rows)
        t.output_tokens = sum(r.output_tokens for r in rows)
        t.cost_usd = sum(r.cost_usd for r in rows)
        t.no_valid_label = len(samples_without_valid_label(r.to_dict() for r in rows))
        t.wall_s = wall_s


async def alabel_requests(
    requests: list[LabelRequest],
    cfg: LabelConfig,
    cache_path: str | Path | None,
    transport: httpx.AsyncBaseTransport | None = None,
    progress: bool = True,
) -> LabelRunResult:
    """Async form of ``label_requests`` (for callers that already run an event loop)."""
    check_credentials(cfg)  # before the cache file exists
    with ResponseCache(cache_path) as cache:
        return await _Run(requests, cfg, cache).run(transport, progress)


def label_requests(
    requests: list[LabelRequest],
    cfg: LabelConfig,
    cache_path: str | Path | None,
    transport: httpx.AsyncBaseTransport | None = None,
    progress: bool = True,
) -> LabelRunResult:
    """Label every request with every labeller (K samples each); synchronous entry point.

    cache_path: the SQLite response cache (created if missing; None = in memory).
    transport: an httpx async transport to use instead of the default (tests, proxies).
    Returns rows in (request, labeller, sample index) order, totals, and the reason
    each stopped labeller stopped; rerun with the same cache to resume. Raises
    ``MissingCredentials`` (nothing sent, no cache created) when a key is missing.
    """
    return asyncio.run(alabel_requests(requests, cfg, cache_path, transport, progress))
