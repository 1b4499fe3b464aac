"""Answer parsing: find the ranking in a model's text and check it against the scene's ids.

Tolerates code fences, prose before and after the JSON, JSON objects anywhere in the
text, ``ranking`` as a string (``"3 -> 1 -> 2"``, also commas or ``>``) or as a list of
ints or digit strings, and a bare ``ranking: 3 -> 1`` line when no JSON parses.

The final ranking wins: a step-by-step answer may write draft rankings while it reasons,
so the last JSON object with a ``ranking`` (else the last ``ranking:`` line) is read.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field

_RANKING_LINE = re.compile(r"ranking[\"']?\s*[:=]\s*[\"'\[]?\s*([0-9][0-9\s,>\-]*)", re.I)
_SEPARATORS = re.compile(r"\s*(?:->|→|>|,|;)\s*|\s+")


@dataclass
class ParsedAnswer:
    """A ranking read from the text and its validation against the scene's ids.

    ranking: the usable ids, first pick first: known ids, each once, in answer order.
    valid: the answer listed every scene id exactly once and nothing else.
    unknown / duplicate / missing: the offending ids, sorted.
    error: empty when valid, else a short human-readable reason.
    """

    ranking: list[int]
    valid: bool
    error: str = ""
    unknown: list[int] = field(default_factory=list)
    duplicate: list[int] = field(default_factory=list)
    missing: list[int] = field(default_factory=list)


def _ranking_of(obj: object) -> tuple[bool, object]:
    if isinstance(obj, dict):
        for key, value in obj.items():
            if str(key).strip().lower() == "ranking":
                return True, value
    return False, None


def find_ranking_value(text: str) -> object | None:
    """The ``ranking`` value of the last JSON object in ``text`` that has one, else the
    last ``ranking:`` line's value, else None."""
    decoder = json.JSONDecoder()
    found, value, pos = False, None, 0
    for m in re.finditer(r"\{", text):
        if m.start() < pos:
            continue  # inside an object already read
        try:
            obj, end = decoder.raw_decode(text, m.start())
        except ValueError:
            continue
        has, v = _ranking_of(obj)
        if has:
            found, value, pos = True, v, end
    if found:
        return value
    lines = list(_RANKING_LINE.finditer(text))
    return lines[-1].group(1) if lines else None


def ranking_tokens(value: object) -> list[str] | None:
    """The ranking as a list of tokens (strings), or None when it has the wrong type."""
    if isinstance(value, str):
        return [t for t in _SEPARATORS.split(value.strip()) if t]
    if isinstance(value, list):
        return [str(v).strip() for v in value]
    return None


def parse_answer(text: str, ids: list[int]) -> ParsedAnswer:
    """Parse and validate a model's answer against the scene's object ``ids``."""
    value = find_ranking_value(text)
    if value is None:
        return ParsedAnswer([], False, "no ranking found in the answer", missing=sorted(ids))
    tokens = ranking_tokens(value)
    if tokens is None:
        return ParsedAnswer([], False, f"ranking has type {type(value).__name__}")
    return validate_ranking(tokens, ids)


def validate_ranking(tokens: list[str], ids: list[int]) -> ParsedAnswer:
    """Check tokens against ``ids``: report unknown, duplicate and missing ids."""
    known = set(ids)
    seen: set[int] = set()
    ranking: list[int] = []
    unknown: set[int] = set()
    duplicate: set[int] = set()
    junk: list[str] = []
    for tok in tokens:
        try:
            value = int(tok)
        except ValueError:
            junk.append(tok)
            continue
        if value not in known:
            unknown.add(value)
        elif value in seen:
            duplicate.add(value)
        else:
            seen.add(value)
            ranking.append(value)
    missing = sorted(known - seen)
    problems = []
    if junk:
        problems.append(f"non-integer tokens {junk[:5]}")
    if unknown:
        problems.append(f"unknown ids {sorted(unknown)}")
    if duplicate:
        problems.append(f"duplicate ids {sorted(duplicate)}")
    if missing:
        problems.append(f"missing ids {missing}")
    return ParsedAnswer(
        ranking=ranking,
        valid=not problems,
        error="; ".join(problems),
        unknown=sorted(unknown),
        duplicate=sorted(duplicate),
        missing=missing,
    )
