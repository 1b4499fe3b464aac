"""The response cache: SQLite in WAL mode, one row per answered request.

Only terminal outcomes are stored (answers, whether or not they parse, and refusals or
safety blocks); transient failures and stopping errors are never cached, so a rerun
sends them again. Every row is committed as soon as it arrives (autocommit, WAL,
``synchronous=NORMAL``): a killed process loses only the requests in flight. The key is
a hash of the request content (``cache_key``); API keys, request ids and timestamps are
not part of it and no key is ever written here.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path

from vlm_clients.wire import ANSWER, BLOCKED, Reply

_SCHEMA = """
CREATE TABLE IF NOT EXISTS responses (
    key TEXT PRIMARY KEY,
    provider TEXT NOT NULL,
    model TEXT NOT NULL,
    outcome TEXT NOT NULL,
    text TEXT NOT NULL,
    finish TEXT NOT NULL,
    input_tokens INTEGER,
    output_tokens INTEGER,
    reported_cost REAL,
    request_id TEXT NOT NULL,
    latency_s REAL NOT NULL,
    raw_body TEXT NOT NULL,
    created REAL NOT NULL
)
"""
CACHE_FORMAT = 1
"""Bump when the key recipe changes; part of every key."""


def cache_key(fields: dict) -> str:
    """sha256 of the canonical JSON (sorted keys, no whitespace) of the request fields."""
    blob = json.dumps({"format": CACHE_FORMAT, **fields}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()


@dataclass
class CachedReply:
    reply: Reply
    latency_s: float


class ResponseCache:
    """SQLite response cache at ``path`` (``None`` = in memory, for plans and tests)."""

    def __init__(self, path: str | Path | None) -> None:
        target = ":memory:" if path is None else str(path)
        if path is not None:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(target, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.execute(_SCHEMA)

    def get(self, key: str) -> CachedReply | None:
        row = self._db.execute(
            "SELECT outcome, text, finish, input_tokens, output_tokens, reported_cost,"
            " request_id, raw_body, latency_s FROM responses WHERE key = ?",
            (key,),
        ).fetchone()
        if row is None:
            return None
        reply = Reply(
            outcome=row[0],
            text=row[1],
            finish=row[2],
            input_tokens=row[3],
            output_tokens=row[4],
            reported_cost=row[5],
            request_id=row[6],
            raw_body=row[7],
        )
        return CachedReply(reply, float(row[8]))

    def contains(self, key: str) -> bool:
        return (
            self._db.execute("SELECT 1 FROM responses WHERE key = ?", (key,)).fetchone() is not None
        )

    def put(self, key: str, provider: str, model: str, reply: Reply, latency_s: float) -> None:
        """Store a terminal reply (answer or blocked); raises ValueError for anything else."""
        if reply.outcome not in (ANSWER, BLOCKED):
            raise ValueError(f"only answers and blocks are cached, not {reply.outcome!r}")
        self._db.execute(
            "INSERT OR REPLACE INTO responses VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)",
            (
                key,
                provider,
                model,
                reply.outcome,
                reply.text,
                reply.finish,
                reply.input_tokens,
                reply.output_tokens,
                reply.reported_cost,
                reply.request_id,
                latency_s,
                reply.raw_body,
                time.time(),
            ),
        )

    def __len__(self) -> int:
        return int(self._db.execute("SELECT COUNT(*) FROM responses").fetchone()[0])

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> ResponseCache:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
