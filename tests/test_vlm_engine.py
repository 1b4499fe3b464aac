"""The batch engine against a real loopback server on 127.0.0.1 (three protocols, faults)."""

from __future__ import annotations

import asyncio
import hashlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from tests.fixtures.loopback import Fault, LoopbackServer
from vlm_clients.cache import ResponseCache
from vlm_clients.calls import MissingCredentials, check_credentials, plan
from vlm_clients.config import LabelConfig, LabelerConfig, RetryPolicy
from vlm_clients.engine import UNREACHABLE_ATTEMPTS, label_requests
from vlm_clients.labels import LabelRequest
from vlm_clients.ratelimit import TokenBucket

KEY_ENV = "LABELKIT_TEST_VLM_KEY"
KEY = "fake-test-key-NOT-REAL-4f7c2a9e"
PROTOCOLS = ("openai", "anthropic", "gemini")
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def key_env(monkeypatch):
    monkeypatch.setenv(KEY_ENV, KEY)
    return KEY


def _attrs(ids: list[int]) -> list[dict]:
    return [
        {
            "id": i,
            "is_isolated": i % 2 == 0,
            "is_local_highest": i % 3 != 0,
            "size": "large" if i % 2 else "small",
            "box_area": "small",
            "rotation_degree": "small",
            "relative_position_to_robot": 0.05 * i,
        }
        for i in ids
    ]


def make_requests(n: int, n_obj: int = 5) -> list[LabelRequest]:
    """n small requests with distinct images (fake bytes: the server does not decode them)."""
    reqs = []
    for j in range(n):
        ids = [j % 3 + 2 * i + 1 for i in range(n_obj)]
        image = hashlib.sha256(f"image-{j}".encode()).digest() * 8
        reqs.append(
            LabelRequest(
                sample_id=f"sim-easy-s{j:07d}-t00",
                ids=ids,
                attributes=_attrs(ids),
                image=image,
                image_mime="image/png",
                image_size=(96, 64),
                reference_order=sorted(ids),
            )
        )
    return reqs


def _base_url(srv: LoopbackServer, protocol: str) -> str:
    return srv.url + ("/v1" if protocol == "openai" else "")


def labeler(srv, protocol, name=None, **kw) -> LabelerConfig:
    base = {
        "name": name or protocol,
        "provider": protocol,
        "base_url": _base_url(srv, protocol),
        "model": "loop-1",
        "api_key_env": KEY_ENV,
        "samples": 2,
        "concurrency": 4,
        "price_input_per_mtok": 2.0,
        "price_output_per_mtok": 8.0,
    }
    base.update(kw)
    return LabelerConfig(**base)


FAST = RetryPolicy(
    max_attempts=4,
    backoff_base_s=0.01,
    backoff_max_s=0.05,
    read_timeout_s=0.5,
    connect_timeout_s=1.0,
)


def config(labs, **kw) -> LabelConfig:
    return LabelConfig(labelers=labs, retry=kw.pop("retry", FAST), trust_env=False, **kw)


def _chained(exc: BaseException, cause: BaseException) -> BaseException:
    exc.__cause__ = cause
    return exc


def _pick(ctx, options):
    h = int(ctx.identity[:8], 16)
    return options[h % len(options)]


TRANSIENT = [
    Fault("status", 429, retry_after="0.02"),
    Fault("status", 429, retry_after_ms="20"),
    Fault("status", 429),
    Fault("status", 500),
    Fault("status", 502, style="openrouter"),
    Fault("status", 503),
    Fault("status", 529),
    Fault("status", 503, style="gemini_list"),
    Fault("hang", hang_s=1.0),
    Fault("drop"),
    Fault("malformed_json"),
    Fault("body_error"),
]
ANSWERS = [
    None,
    Fault("missing_ids"),
    Fault("duplicate_ids"),
    Fault("unknown_ids"),
    Fault("prose"),
    Fault("list_ranking"),
    Fault("length"),
    Fault("safety_block"),
]


def test_every_label_ends_valid_or_with_a_reason(tmp_path, key_env):
    """Each request fails transiently once, then gets a (possibly bad) answer."""

    def faults(ctx):
        if ctx.attempt == 0:
            return _pick(ctx, TRANSIENT)
        return _pick(ctx, ANSWERS) if ctx.attempt == 1 else None

    reqs = make_requests(6)
    with LoopbackServer(latency_s=0.005, faults=faults, api_key=KEY) as srv:
        cfg = config([labeler(srv, p) for p in PROTOCOLS] + [LabelerConfig(samples=2)])
        res = label_requests(reqs, cfg, tmp_path / "cache.db", progress=False)
        assert max(srv.attempts.values()) <= FAST.max_attempts
    assert len(res.rows) == len(reqs) * 2 * 4 and not res.stopped
    by_id = {r.sample_id: r for r in reqs}
    for row in res.rows:
        assert row.valid or row.error, row
        assert not row.failed, row
        if row.valid:
            assert sorted(row.ranking) == sorted(by_id[row.sample_id].ids)
    offline = [r for r in res.rows if r.labeler == "offline"]
    assert all(r.simulated and r.valid and r.cost_usd == 0 for r in offline)
    assert not any(r.simulated for r in res.rows if r.labeler != "offline")
    paid = [r for r in res.rows if not r.simulated]
    assert all(
        r.input_tokens > 0 and r.cost_usd > 0 for r in paid if not r.error.startswith("blocked")
    )
    assert res.totals.valid + res.totals.invalid == res.totals.labels


def test_invalid_answers_reask_then_keep_partial(tmp_path, key_env):
    with LoopbackServer(faults=lambda c: Fault("missing_ids"), api_key=KEY) as srv:
        reqs = make_requests(2)
        res = label_requests(
            reqs, config([labeler(srv, "openai")], max_reasks=2), None, progress=False
        )
        assert srv.received == 2 * 2 * 3  # first answer + 2 re-asks per label
        for row in res.rows:
            assert not row.valid and row.reasks == 2 and "missing ids" in row.error
            assert len(row.ranking) == 4 and row.attempts == 3
        part = config([labeler(srv, "openai", name="p")], invalid_policy="partial")
        res = label_requests(reqs, part, None, progress=False)
        assert all(r.reasks == 0 and len(r.ranking) == 4 for r in res.rows)


def test_retry_budget_is_never_exceeded(tmp_path, key_env):
    with LoopbackServer(faults=lambda c: Fault("status", 503), api_key=KEY) as srv:
        reqs = make_requests(3)
        res = label_requests(reqs, config([labeler(srv, "gemini")]), None, progress=False)
        assert set(srv.attempts.values()) == {FAST.max_attempts}
        assert srv.received == len(reqs) * 2 * FAST.max_attempts
    assert all(r.failed and "gave up after 4 attempts" in r.error for r in res.rows)
    assert not res.complete and res.totals.failed == len(res.rows)


@pytest.mark.parametrize(
    ("protocol", "fault", "reason"),
    [
        ("openai", Fault("status", 401, message=f"Incorrect API key provided: {KEY}"), "HTTP 401"),
        ("openai", Fault("status", 429, code="insufficient_quota"), "quota"),
        ("openai", Fault("status", 402, style="openrouter"), "payment"),
        ("openai", Fault("status", 429, retry_after="3600"), "resume later"),
        ("openai", Fault("status", 400, style="vllm"), "HTTP 400"),
        ("anthropic", Fault("status", 429, code="enforced_spend_limit_reached"), "quota"),
        ("anthropic", Fault("status", 403), "HTTP 403"),
        ("gemini", Fault("status", 429, code="GenerateRequestsPerDayPerProject"), "daily quota"),
    ],
)
def test_non_retryable_errors_stop_quickly(tmp_path, key_env, protocol, fault, reason):
    reqs = make_requests(10)
    with LoopbackServer(faults=lambda c: fault, api_key=KEY) as srv:
        t0 = time.perf_counter()
        res = label_requests(reqs, config([labeler(srv, protocol)]), None, progress=False)
        assert time.perf_counter() - t0 < 2.0
        assert srv.received <= 4  # at most one per worker
    assert reason in res.stopped[protocol]
    assert KEY not in res.stopped[protocol]
    assert all(r.failed and r.error for r in res.rows)
    assert all(KEY not in json.dumps(r.to_dict()) for r in res.rows)


def test_missing_key_is_found_before_any_request_or_file(tmp_path, monkeypatch):
    monkeypatch.delenv(KEY_ENV, raising=False)
    cache = tmp_path / "sub" / "cache.sqlite"
    with LoopbackServer() as srv:
        cfg = config([labeler(srv, "openai")])
        with pytest.raises(MissingCredentials, match=f"labeller openai: .*{KEY_ENV} is not set"):
            check_credentials(cfg)
        with pytest.raises(MissingCredentials, match=KEY_ENV):
            label_requests(make_requests(2), cfg, cache, progress=False)
        assert srv.received == 0
    assert not cache.exists() and not cache.parent.exists()
    check_credentials(config([LabelerConfig(samples=1)]))  # offline: no key needed
    check_credentials(cfg, environ={KEY_ENV: "x"})
    keyless = LabelerConfig(name="o", provider="openai", base_url="http://x/v1", model="m")
    with pytest.raises(MissingCredentials, match="provider openai needs an API key"):
        check_credentials(config([keyless]))


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_refused_connection_stops_the_labeller_quickly_and_says_so(key_env):
    slow = RetryPolicy(max_attempts=6, backoff_base_s=0.2, backoff_max_s=5.0, connect_timeout_s=5.0)
    lab = LabelerConfig(
        name="local", provider="openai", base_url=f"http://127.0.0.1:{_free_port()}/v1",
        model="m", api_key_env=KEY_ENV, samples=2, concurrency=1,
    )  # fmt: skip
    t0 = time.perf_counter()
    res = label_requests(make_requests(6), config([lab], retry=slow), None, progress=False)
    elapsed = time.perf_counter() - t0
    # bound: UNREACHABLE_ATTEMPTS attempts, backoff <= 0.2 + 0.4 between them
    assert elapsed < UNREACHABLE_ATTEMPTS * (0.2 * 2) + 1.0
    assert res.totals.sent == UNREACHABLE_ATTEMPTS
    assert "unreachable (connection refused)" in res.stopped["local"]
    assert res.rows[0].cause == "connection refused" and res.rows[-1].cause == "not sent"
    line = res.failure_summary()
    assert line.startswith("12 of 12 labels failed or invalid: local: 11 not sent")
    assert "local: 1 connection refused" in line and "\n" not in line
    assert res.totals.no_valid_label == 6 and len(res.samples_without_valid_label()) == 6


def test_tls_to_a_plain_http_server_stops_at_once(key_env):
    with LoopbackServer(api_key=KEY) as srv:
        lab = labeler(srv, "openai", base_url=srv.url.replace("http://", "https://") + "/v1")
        res = label_requests(make_requests(3), config([lab]), None, progress=False)
    assert "TLS error" in res.stopped["openai"]
    assert res.totals.sent <= lab.concurrency  # one attempt per worker at most


def _raise(exc):
    def handler(request):
        raise exc

    return handler


@pytest.mark.parametrize(
    ("transport", "cause", "text"),
    [
        (_raise(_chained(httpx.ConnectError("[Errno -2] Name or service not known"),
                         socket.gaierror(-2, "Name or service not known"))), "DNS lookup failed", "Name or service"),
        (_raise(httpx.ConnectTimeout("timed out")), "connect timeout", "ConnectTimeout"),
        (lambda r: httpx.Response(502, text="<html><body>Bad gateway</body></html>"),
         "non-JSON body", "HTTP 502, non-JSON body: '<html><body>Bad gateway"),
        (lambda r: httpx.Response(401, json={"error": {"message": "Incorrect API key provided",
                                                         "type": "invalid_request_error", "code": "invalid_api_key"}}),
         "HTTP 401", "Incorrect API key provided"),
    ],
    ids=["dns", "connect-timeout", "html-502", "http-401"],
)  # fmt: skip
def test_summary_names_the_cause(key_env, transport, cause, text):
    lab = LabelerConfig(
        name="p", provider="openai", base_url="http://api.example/v1", model="m",
        api_key_env=KEY_ENV, samples=1, concurrency=1,
    )  # fmt: skip
    res = label_requests(
        make_requests(2), config([lab]), None, transport=httpx.MockTransport(transport),
        progress=False,
    )  # fmt: skip
    assert res.rows[0].cause == cause, res.rows[0].error
    assert text in res.rows[0].error
    assert f" {cause} (" in res.failure_summary()
    assert KEY not in res.failure_summary()


def test_an_endpoint_that_answered_once_is_retried_not_declared_unreachable(key_env):
    calls = {"n": 0}

    def flaky(request):
        calls["n"] += 1
        if calls["n"] == 1 or calls["n"] > 5:
            return httpx.Response(503, json={"error": {"message": "busy"}})
        raise httpx.ConnectError("[Errno 111] Connection refused")

    lab = LabelerConfig(
        name="p", provider="openai", base_url="http://api.example/v1", model="m",
        api_key_env=KEY_ENV, samples=1, concurrency=1,
    )  # fmt: skip
    res = label_requests(
        make_requests(1), config([lab]), None, transport=httpx.MockTransport(flaky), progress=False
    )
    assert not res.stopped and res.totals.sent == FAST.max_attempts
    assert res.rows[0].cause == "connection refused"  # the last attempt's cause
    assert "gave up after 4 attempts" in res.rows[0].error


def test_stopped_run_resumes_and_sends_only_what_is_missing(tmp_path, key_env):
    cache = tmp_path / "cache.db"
    reqs = make_requests(8)
    quota = {"on": False}

    def faults(ctx):
        return Fault("status", 429, code="insufficient_quota") if quota["on"] else None

    with LoopbackServer(faults=faults, api_key=KEY) as srv:
        cfg = config([labeler(srv, "anthropic", concurrency=1)])
        first = label_requests(reqs[:5], cfg, cache, progress=False)
        assert first.complete and srv.received == 10
        quota["on"] = True
        second = label_requests(reqs, cfg, cache, progress=False)
        assert "quota" in second.stopped["anthropic"]
        assert sum(r.cached for r in second.rows) == 10 and srv.received == 11
        quota["on"] = False
        assert plan(reqs, cfg, cache).to_send == 6
        third = label_requests(reqs, cfg, cache, progress=False)
        assert third.complete and srv.received == 11 + 6
        assert [r.ranking for r in third.rows[:10]] == [r.ranking for r in first.rows]


def test_plan_counts_tokens_cost_and_cache(tmp_path, key_env):
    reqs = make_requests(4)
    with LoopbackServer(api_key=KEY) as srv:
        cfg = config([labeler(srv, "openai"), labeler(srv, "gemini"), LabelerConfig(samples=3)])
        before = plan(reqs, cfg, tmp_path / "c.db")
        assert (before.labels, before.cached, before.to_send) == (4 * 7, 0, 16)
        assert before.est_input_tokens > 0 and before.est_cost_usd > 0
        assert srv.received == 0 and not (tmp_path / "c.db").exists()
        res = label_requests(reqs[:2], cfg, tmp_path / "c.db", progress=False)
        after = plan(reqs, cfg, tmp_path / "c.db")
        assert after.cached == 8 and after.to_send == 8
        assert after.est_cost_usd < before.est_cost_usd
        assert res.totals.cost_usd == pytest.approx(sum(r.cost_usd for r in res.rows))


def test_openrouter_reported_cost_wins(monkeypatch, key_env):
    import tests.fixtures.loopback as lb

    body = lb._openai_body

    def with_cost(*a):
        out = body(*a)
        out["usage"]["cost"] = 0.5
        return out

    monkeypatch.setattr(lb, "_openai_body", with_cost)
    with LoopbackServer(api_key=KEY) as srv:
        cfg = config([labeler(srv, "openai", provider="openrouter", samples=1)])
        res = label_requests(make_requests(2), cfg, None, progress=False)
    assert [r.cost_usd for r in res.rows] == [0.5, 0.5]


def test_rate_limits_pace_requests(key_env):
    bucket_times = asyncio.run(_bucket_times(TokenBucket(600.0, burst=1.0), 5))
    assert bucket_times[-1] - bucket_times[0] >= 0.35  # 10 per second after the first
    with LoopbackServer(api_key=KEY) as srv:
        cfg = config([labeler(srv, "openai", rpm=6000.0, tpm=1e7, samples=1)])
        res = label_requests(make_requests(4), cfg, None, progress=False)
    assert res.complete


async def _bucket_times(bucket: TokenBucket, n: int) -> list[float]:
    out = []
    for _ in range(n):
        await bucket.acquire(1)
        out.append(time.perf_counter())
    return out


def test_no_key_in_any_written_file(tmp_path, key_env):
    faults = [Fault("status", 401, message=f"bad key {KEY}"), None]
    flip = {"i": 0}

    def fault_fn(ctx):
        return faults[min(flip["i"], 1)]

    with LoopbackServer(faults=fault_fn, api_key=KEY) as srv:
        cfg = config([labeler(srv, p) for p in PROTOCOLS])
        label_requests(make_requests(3), cfg, tmp_path / "cache.db", progress=False)
        flip["i"] = 1
        res = label_requests(make_requests(3), cfg, tmp_path / "cache.db", progress=False)
        assert res.complete
    (tmp_path / "rows.json").write_text(json.dumps([r.to_dict() for r in res.rows]))
    files = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert any(p.name == "cache.db" for p in files)
    for p in files:
        assert KEY.encode() not in p.read_bytes(), p
    with ResponseCache(tmp_path / "cache.db") as cache:
        assert len(cache) == 3 * 2 * 3


CHILD = """
import sys
sys.path.insert(0, {repo!r})
sys.path.insert(0, {tests!r})
from test_vlm_engine import make_requests, run_child
run_child(sys.argv[1], sys.argv[2])
"""


def _child_config(url: str) -> LabelConfig:
    lab = LabelerConfig(
        name="openai",
        provider="openai",
        base_url=url + "/v1",
        model="loop-1",
        api_key_env=KEY_ENV,
        samples=2,
        concurrency=2,
    )
    return LabelConfig(labelers=[lab], retry=FAST, trust_env=False)


def run_child(url: str, cache: str) -> None:
    """Entry point of the subprocess that gets killed mid-run."""
    label_requests(make_requests(20), _child_config(url), cache, progress=False)


def test_kill_9_mid_run_loses_only_in_flight_requests(tmp_path, key_env):
    cache = tmp_path / "cache.db"
    script = tmp_path / "child.py"
    script.write_text(CHILD.format(repo=str(REPO), tests=str(REPO / "tests")))
    with LoopbackServer(latency_s=0.02, api_key=KEY) as srv:
        env = {**os.environ, KEY_ENV: KEY}
        child = subprocess.Popen([sys.executable, str(script), srv.url, str(cache)], env=env)
        deadline = time.monotonic() + 30
        while srv.answered < 12 and time.monotonic() < deadline and child.poll() is None:
            time.sleep(0.005)
        os.kill(child.pid, signal.SIGKILL)
        child.wait()
        assert child.returncode == -signal.SIGKILL
        answered = srv.answered
        with ResponseCache(cache) as c:
            kept = len(c)
        assert 0 < kept < 40 and answered - kept <= 2  # at most the 2 in flight were lost
        before = srv.received
        resumed = label_requests(make_requests(20), _child_config(srv.url), cache, progress=False)
        assert srv.received - before == 40 - kept
        fresh = label_requests(make_requests(20), _child_config(srv.url), None, progress=False)
    assert resumed.complete and sum(r.cached for r in resumed.rows) == kept
    assert [r.ranking for r in resumed.rows] == [r.ranking for r in fresh.rows]
