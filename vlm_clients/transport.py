"""A sharded httpx transport: many connections without httpcore's quadratic pool scans.

httpcore's connection pool rescans every connection for every queued request each
time a request starts or ends, so one pool of C connections costs O(C^2) per request:
at C = 64 that is most of the client's CPU. ``ShardedTransport`` keeps the single
shared ``httpx.AsyncClient`` but spreads requests over several small pools (least
in-flight first), which keeps each scan short.
"""

from __future__ import annotations

import math
from collections.abc import AsyncIterator

import httpx

CONNECTIONS_PER_SHARD = 8


class _CountedStream(httpx.AsyncByteStream):
    """Response body stream that tells its shard when the connection is released."""

    def __init__(self, stream: httpx.AsyncByteStream, release) -> None:
        self._stream = stream
        self._release = release

    async def __aiter__(self) -> AsyncIterator[bytes]:
        async for chunk in self._stream:
            yield chunk

    async def aclose(self) -> None:
        try:
            await self._stream.aclose()
        finally:
            self._release()
            self._release = _noop


def _noop() -> None:
    return None


class ShardedTransport(httpx.AsyncBaseTransport):
    """``connections`` keep-alive connections split into pools of ``per_shard``."""

    def __init__(self, connections: int, per_shard: int = CONNECTIONS_PER_SHARD) -> None:
        if connections < 1 or per_shard < 1:
            raise ValueError("connections, per_shard: must be >= 1")
        n = math.ceil(connections / per_shard)
        size = math.ceil(connections / n)
        limits = httpx.Limits(max_connections=size, max_keepalive_connections=size)
        ssl_context = httpx.create_ssl_context()  # one CA bundle load, not one per shard
        self._shards = [
            httpx.AsyncHTTPTransport(verify=ssl_context, limits=limits) for _ in range(n)
        ]
        self._inflight = [0] * n

    async def handle_async_request(self, request: httpx.Request) -> httpx.Response:
        i = min(range(len(self._shards)), key=self._inflight.__getitem__)
        self._inflight[i] += 1

        def release() -> None:
            self._inflight[i] -= 1

        try:
            resp = await self._shards[i].handle_async_request(request)
        except BaseException:
            release()
            raise
        return httpx.Response(
            status_code=resp.status_code,
            headers=resp.headers,
            stream=_CountedStream(resp.stream, release),
            extensions=resp.extensions,
        )

    async def aclose(self) -> None:
        for shard in self._shards:
            await shard.aclose()
