"""What the label stage hands in (``LabelRequest``) and gets back (``LabelRow``).

A sample has a label only through its ``valid`` rows. A sample none of whose rows is
valid has **no valid label** (``samples_without_valid_label``): its rows may carry
partial rankings (``invalid_policy = "partial"``) or none, but no order may be made up
for it; the consumer (aggregate) must exclude it, or keep it with an empty order and
flag it, and count it.
"""

from __future__ import annotations

import base64
import hashlib
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field
from functools import cached_property

import numpy as np

from schemas.records import Label
from vlm_clients.config import LabelConfig
from vlm_clients.prompt_image import render_prompt_image
from vlm_clients.prompt_text import build_prompt_text


@dataclass
class LabelRequest:
    """One sample to label.

    ids: the scene's object ids (the instance-mask values drawn on the image).
    attributes: one dict per object with ``prompt_text.ATTRIBUTE_KEYS``.
    image: the encoded prompt image (``render_prompt_image``); b"" for offline-only runs.
    image_size: (width, height) pixels of ``image`` as sent.
    reference_order: the spatial-priors heuristic order (offline labeller only).
    reasoning: the prompt's reasoning mode, ``none`` or ``step_by_step`` (``PromptConfig``).
    """

    sample_id: str
    ids: list[int]
    attributes: list[dict]
    image: bytes = b""
    image_mime: str = "image/jpeg"
    image_size: tuple[int, int] = (0, 0)
    reference_order: list[int] | None = None
    reasoning: str = "none"

    @cached_property
    def prompt_text(self) -> str:
        return build_prompt_text(self.attributes, *self.image_size, self.reasoning)

    @cached_property
    def image_b64(self) -> str:
        return base64.b64encode(self.image).decode("ascii")

    @cached_property
    def image_sha256(self) -> str:
        return hashlib.sha256(self.image).hexdigest()


def make_request(
    sample_id: str,
    rgb: np.ndarray,
    instances: np.ndarray,
    attributes: list[dict],
    cfg: LabelConfig,
    reference_order: list[int] | None = None,
) -> LabelRequest:
    """Render the prompt image and build the request for one sample.

    rgb: (H, W, 3) uint8. instances: (H, W) uint16 (0 background, k = object id k).
    attributes: per-object dicts (their ``id`` values are the scene's ids).
    """
    ids = [int(a["id"]) for a in attributes]
    needs_image = any(not lab.simulated for lab in cfg.labelers)
    image, size = b"", (int(rgb.shape[1]), int(rgb.shape[0]))
    if needs_image:
        image = render_prompt_image(rgb, instances, ids, cfg.render)
        size = _sent_size(size, cfg.render.max_side)
    return LabelRequest(
        sample_id=sample_id,
        ids=ids,
        attributes=attributes,
        image=image,
        image_mime=cfg.render.mime,
        image_size=size,
        reference_order=reference_order,
        reasoning=cfg.prompt.reasoning,
    )


def _sent_size(size: tuple[int, int], max_side: int) -> tuple[int, int]:
    w, h = size
    if max_side <= 0 or max(w, h) <= max_side:
        return size
    s = max_side / max(w, h)
    return max(1, round(w * s)), max(1, round(h * s))


@dataclass
class LabelRow:
    """One label: a ranking of one sample by one labeller (sample ``sample_index`` of K).

    ranking: object ids, first pick first (partial or empty when not ``valid``).
    error: empty when valid; else why (invalid ids, truncated, blocked, failed, not sent).
    input_tokens / output_tokens / cost_usd: summed over every billed attempt of this
    label, re-asks included. cached: every attempt came from the cache (nothing sent).
    cause: "" when valid; else a short class for summaries: ``invalid answer``,
    ``truncated``, ``blocked``, ``not sent``, or a transport / HTTP cause
    (``connection refused``, ``DNS lookup failed``, ``TLS error``, ``timeout``,
    ``non-JSON body``, ``HTTP 401`` ...); ``error`` has the details.
    """

    sample_id: str
    labeler: str
    model: str
    prompt_version: str
    sample_index: int
    ranking: list[int]
    valid: bool
    error: str
    raw_text: str
    latency_s: float
    input_tokens: int
    output_tokens: int
    cost_usd: float
    simulated: bool
    cached: bool
    failed: bool = False
    attempts: int = 0
    reasks: int = 0
    cause: str = ""

    def to_dict(self) -> dict:
        return asdict(self)

    def to_label(self) -> Label:
        """The record-level ``schemas.records.Label``."""
        return Label(
            labeler=self.labeler,
            model=self.model,
            prompt_version=self.prompt_version,
            ranking=list(self.ranking),
            valid=self.valid,
            error=self.error,
            sample_index=self.sample_index,
            simulated=self.simulated,
        )


@dataclass
class RunTotals:
    """Totals of one run. ``sent``: HTTP attempts made; ``cost_usd_sent``: paid this run."""

    labels: int = 0
    valid: int = 0
    invalid: int = 0
    failed: int = 0
    sent: int = 0
    cache_hits: int = 0
    input_tokens: int = 0
    output_tokens: int = 0
    cost_usd: float = 0.0
    cost_usd_sent: float = 0.0
    wall_s: float = 0.0
    no_valid_label: int = 0
    """Samples without a single valid row (see the module docstring)."""


@dataclass
class LabelRunResult:
    """Rows in (request, labeller, sample index) order, totals, and why providers stopped."""

    rows: list[LabelRow]
    totals: RunTotals
    stopped: dict[str, str] = field(default_factory=dict)

    @property
    def complete(self) -> bool:
        """No provider stopped and no label failed to come back (resume when False)."""
        return not self.stopped and self.totals.failed == 0

    def failure_summary(self, limit: int = 4) -> str:
        """One line naming why labels failed or are invalid, most frequent cause first.

        e.g. ``12 of 40 labels failed or invalid: openai: 8 connection refused (endpoint
        http://127.0.0.1:9/v1 unreachable ...), 4 not sent``; "" when every label is valid.
        """
        bad = [r for r in self.rows if not r.valid]
        if not bad:
            return ""
        counts = Counter((r.labeler, r.cause or "error") for r in bad)
        example = {}
        for r in bad:
            example.setdefault((r.labeler, r.cause or "error"), r.error)
        parts = []
        for (labeler, cause), n in counts.most_common(limit):
            detail = example[(labeler, cause)]
            parts.append(f"{labeler}: {n} {cause}" + (f" ({detail[:160]})" if detail else ""))
        more = len(counts) - limit
        tail = f"; and {more} more cause(s)" if more > 0 else ""
        return (
            f"{len(bad)} of {len(self.rows)} labels failed or invalid: " + "; ".join(parts) + tail
        )

    def samples_without_valid_label(self) -> list[str]:
        return samples_without_valid_label(r.to_dict() for r in self.rows)


NO_VALID_LABEL = "no valid label"
"""What a consumer records for a sample none of whose label rows is valid."""


def samples_without_valid_label(rows: Iterable[Mapping]) -> list[str]:
    """Sample ids (first-seen order) none of whose rows has ``valid`` true.

    ``rows``: label rows as dicts with ``sample_id`` and ``valid`` (``LabelRow.to_dict()``
    or rows of a label shard, ``schemas.arrow.LABEL_SCHEMA``).
    """
    any_valid: dict[str, bool] = {}
    for row in rows:
        sid = row["sample_id"]
        any_valid[sid] = any_valid.get(sid, False) or bool(row["valid"])
    return [sid for sid, ok in any_valid.items() if not ok]


@dataclass
class PlanSummary:
    """What a run would do, computed without sending anything.

    per_labeler: name -> {labels, cached, to_send, input_tokens, output_tokens, cost_usd}.
    Estimates count first attempts only (re-asks and retries are extra).
    """

    labels: int
    cached: int
    to_send: int
    est_input_tokens: int
    est_output_tokens: int
    est_cost_usd: float
    per_labeler: dict[str, dict] = field(default_factory=dict)
