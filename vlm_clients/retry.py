"""Which failed attempts are retried, which stop the provider, and how long to wait.

Order of the rules (``classify``):

1. No HTTP response (timeout, refused or dropped connection): retry.
2. Billing and "never succeeds" errors stop the provider: ``insufficient_quota``,
   Anthropic ``enforced_spend_limit_reached``, "Request too large", DashScope
   ``Arrearage`` / ``AllocationQuota``, a Gemini per-day quota, HTTP 402 without a
   Retry-After.
3. A server hint longer than ``RetryPolicy.max_retry_after_s`` stops the provider
   (resume later) instead of blocking every worker.
4. ``x-should-retry: true|false`` is obeyed.
5. 408, 409, 429, 5xx (529 included) and errors inside an HTTP 200 body: retry.
6. Everything else (400, 401, 403, 404, 413, 422, ...): stop the provider.

Delay: the server's hint when there is one, else full-jitter exponential backoff.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vlm_clients.config import RetryPolicy
from vlm_clients.wire import ErrorInfo

RETRY = "retry"
STOP = "stop"

RETRYABLE_STATUS = frozenset({408, 409, 429})
TERMINAL_MARKERS = (
    "insufficient_quota",
    "enforced_spend_limit_reached",
    "request too large",
    "arrearage",
    "allocationquota",
    "billing_error",
)
DAILY_QUOTA_MARKER = "perday"
PAUSE_ALL_STATUS = frozenset({429, 529})
"""Statuses after which every worker of the provider waits out the delay together."""


@dataclass(frozen=True)
class Decision:
    """What to do after a failed attempt: ``retry`` or ``stop``, and why."""

    action: str
    reason: str


def classify(err: ErrorInfo, policy: RetryPolicy) -> Decision:
    """Apply the rules of the module docstring to one failed attempt."""
    if err.status == 0:
        return Decision(RETRY, err.summary())
    text = " ".join([err.code, err.type, err.message, *err.details]).lower()
    if any(m in text for m in TERMINAL_MARKERS):
        return Decision(STOP, f"quota, billing or size limit: {err.summary()}")
    if DAILY_QUOTA_MARKER in text:
        return Decision(STOP, f"daily quota exhausted, resume after its reset: {err.summary()}")
    if err.status == 402 and err.retry_after_s is None:
        return Decision(STOP, f"payment required: {err.summary()}")
    if err.retry_after_s is not None and err.retry_after_s > policy.max_retry_after_s:
        return Decision(
            STOP,
            f"server asks to wait {err.retry_after_s:.0f} s (> max_retry_after_s="
            f"{policy.max_retry_after_s:.0f}); resume later: {err.summary()}",
        )
    if err.should_retry is not None:
        return Decision(RETRY if err.should_retry else STOP, err.summary())
    if err.status == 402:  # OpenRouter's in-flight budget case: it came with a Retry-After
        return Decision(RETRY, err.summary())
    if err.status == 200 or err.status in RETRYABLE_STATUS or err.status >= 500:
        return Decision(RETRY, err.summary())
    return Decision(STOP, err.summary())


def retry_delay(
    err: ErrorInfo, retry_index: int, policy: RetryPolicy, rng: np.random.Generator
) -> float:
    """Seconds before retry number ``retry_index`` (0 = first retry).

    The server's hint when given, else ``uniform(0, min(max, base * 2**retry_index))``.
    """
    if err.retry_after_s is not None:
        return err.retry_after_s
    cap = min(policy.backoff_max_s, policy.backoff_base_s * 2.0**retry_index)
    return float(rng.uniform(0.0, cap))
