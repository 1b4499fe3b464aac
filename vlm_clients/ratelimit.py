"""Client-side pacing per provider: requests/tokens-per-minute buckets and a shared pause."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable

SECONDS_PER_MINUTE = 60.0


class TokenBucket:
    """A token bucket refilled at ``per_minute / 60`` per second.

    burst: capacity (default one minute's worth, as providers count per minute); the
    bucket starts full. ``acquire(n)`` waits until ``n`` tokens are available (n is
    capped at the capacity, so one oversized request cannot wait forever).
    """

    def __init__(
        self,
        per_minute: float,
        burst: float | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if per_minute <= 0:
            raise ValueError("per_minute: must be > 0")
        self.capacity = per_minute if burst is None else burst
        if self.capacity <= 0:
            raise ValueError("burst: must be > 0")
        self.rate = per_minute / SECONDS_PER_MINUTE
        self._clock = clock
        self._level = self.capacity
        self._stamp = clock()
        self._lock = asyncio.Lock()

    def _refill(self) -> None:
        now = self._clock()
        self._level = min(self.capacity, self._level + (now - self._stamp) * self.rate)
        self._stamp = now

    async def acquire(self, n: float) -> None:
        n = min(n, self.capacity)
        async with self._lock:  # first come, first served
            self._refill()
            while self._level < n:
                await asyncio.sleep((n - self._level) / self.rate)
                self._refill()
            self._level -= n


class Gate:
    """A pause shared by all workers of one provider (after a 429 / 529)."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._until = 0.0

    def pause(self, seconds: float) -> None:
        self._until = max(self._until, self._clock() + seconds)

    async def wait(self) -> None:
        while (left := self._until - self._clock()) > 0:
            await asyncio.sleep(left)
