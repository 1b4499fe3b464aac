"""What the label stage hands in (``LabelRequest``) and gets back (``LabelRow``)."""

from __future__ import annotations

import base64
import hashlib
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
    """

    sample_id: str
    ids: list[int]
    attributes: list[dict]
    image: bytes = b""
    image_mime: str = "image/jpeg"
    image_size: tuple[int, int] = (0, 0)
    reference_order: list[int] | None = None

    @cached_property
    def prompt_text(self) -> str:
        return build_prompt_text(self.attributes, *self.image_size)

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
