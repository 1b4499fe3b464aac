"""One label call: what is sent, under which cache key, at what cost; and the plan of a
run, which sends nothing.

- ``make_call``: the content of attempt ``reask`` of sample ``k`` (the seed and the text
  change per re-ask); ``call_key``: its response-cache key (every parameter, the texts
  and the image's hash).
- ``reply_cost``: the USD of one reply; ``estimate_input_tokens`` and
  ``estimate_output_tokens``: the plan's and the token bucket's estimates.
- ``check_credentials``: refuses a run whose labeller needs a key the environment does
  not hold, before any file exists.
- ``plan``: counts labels, estimates tokens and cost, and checks the cache.

The batch engine (``vlm_clients.engine``) sends what ``make_call`` builds.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

from schemas.errors import InputError
from vlm_clients.cache import ResponseCache, cache_key
from vlm_clients.config import LabelConfig, LabelerConfig
from vlm_clients.labels import LabelRequest, PlanSummary
from vlm_clients.prompt_text import expected_output_tokens, reask_text, system_text
from vlm_clients.providers import PROVIDERS, ProviderSpec
from vlm_clients.wire import Call, Reply

REASK_SEED_STRIDE = 1000
"""Seed offset of each re-ask, so re-asks of sample k never reuse another sample's seed."""
CHARS_PER_TOKEN = 4
"""Rough text-token estimate for plans and the tokens-per-minute bucket."""
TOKENS_PER_MILLION = 1e6


class MissingCredentials(InputError):
    """A labeller needs an API key that the environment does not hold (one-line message)."""


def check_credentials(cfg: LabelConfig, environ: Mapping[str, str] | None = None) -> None:
    """Raise ``MissingCredentials`` when an HTTP labeller lacks its key; reads nothing else.

    Call it before creating any file (the label stage's ``prepare``, ``build``'s start):
    it sends nothing and writes nothing. ``environ`` defaults to ``os.environ``.
    """
    environ = os.environ if environ is None else environ
    for lab in cfg.labelers:
        if lab.simulated:
            continue
        spec = PROVIDERS.get(lab.provider)
        if spec is None:
            raise MissingCredentials(
                f"labeller {lab.name}: unknown provider {lab.provider!r}; known: "
                f"{', '.join(sorted(PROVIDERS))}"
            )
        if lab.api_key_env and not environ.get(lab.api_key_env):
            raise MissingCredentials(
                f"labeller {lab.name}: environment variable {lab.api_key_env} is not set "
                f"(it must hold the {lab.provider} API key; or use --provider offline)"
            )
        if spec.needs_key and not lab.api_key_env:
            raise MissingCredentials(
                f"labeller {lab.name}: provider {lab.provider} needs an API key: set "
                "api_key_env (or --api-key-env NAME) to the variable that holds it"
            )


def reply_cost(reply: Reply, lab: LabelerConfig) -> float:
    """USD of one reply: the provider's reported cost, else tokens times the price table."""
    if reply.reported_cost is not None:
        return float(reply.reported_cost)
    return (
        (reply.input_tokens or 0) * lab.price_input_per_mtok
        + (reply.output_tokens or 0) * lab.price_output_per_mtok
    ) / TOKENS_PER_MILLION


def make_call(
    req: LabelRequest,
    lab: LabelerConfig,
    spec: ProviderSpec | None,
    k: int,
    reask: int,
    note: str,
    max_tokens: int,
) -> Call:
    """The content of attempt ``reask`` of sample ``k``: seed and text change per re-ask."""
    seeded = spec is not None and spec.supports_seed
    seed = lab.seed + k + REASK_SEED_STRIDE * reask if seeded else None
    return Call(
        model=lab.model,
        system=system_text(req.reasoning),
        text=req.prompt_text + (reask_text(note, req.ids) if reask else ""),
        image_b64=req.image_b64 if req.image else "",
        image_mime=req.image_mime,
        temperature=lab.temperature,
        top_p=lab.top_p,
        seed=seed,
        max_tokens=max_tokens,
        structured_output=lab.structured_output,
        image_detail=lab.image_detail,
    )


def call_key(lab: LabelerConfig, call: Call, req: LabelRequest, k: int, reask: int) -> str:
    """Cache key: provider, model, every parameter, the texts and the image's hash."""
    return cache_key(
        {
            "provider": lab.provider,
            "model": call.model,
            "system": call.system,
            "text": call.text,
            "image_sha256": req.image_sha256 if req.image else "",
            "image_mime": call.image_mime if req.image else "",
            "image_detail": call.image_detail,
            "temperature": call.temperature,
            "top_p": call.top_p,
            "seed": call.seed,
            "max_tokens": call.max_tokens,
            "structured_output": call.structured_output,
            "sample_index": k,
            "reask": reask,
        }
    )


def estimate_input_tokens(req: LabelRequest, spec: ProviderSpec | None) -> int:
    text = (len(req.prompt_text) + len(system_text(req.reasoning))) // CHARS_PER_TOKEN
    image = spec.image_tokens(*req.image_size) if spec and req.image else 0
    return text + image


def estimate_output_tokens(req: LabelRequest, lab: LabelerConfig) -> int:
    return min(lab.max_tokens, expected_output_tokens(req.reasoning, len(req.ids)))


def plan(
    requests: list[LabelRequest], cfg: LabelConfig, cache_path: str | Path | None = None
) -> PlanSummary:
    """Count labels, estimate tokens and cost, and check the cache; sends nothing."""
    per: dict[str, dict] = {}
    cache = ResponseCache(cache_path) if cache_path is None or Path(cache_path).exists() else None
    try:
        for lab in cfg.labelers:
            per[lab.name] = _plan_labeler(requests, lab, cache)
    finally:
        if cache is not None:
            cache.close()
    return PlanSummary(
        labels=sum(p["labels"] for p in per.values()),
        cached=sum(p["cached"] for p in per.values()),
        to_send=sum(p["to_send"] for p in per.values()),
        est_input_tokens=sum(p["input_tokens"] for p in per.values()),
        est_output_tokens=sum(p["output_tokens"] for p in per.values()),
        est_cost_usd=sum(p["cost_usd"] for p in per.values()),
        per_labeler=per,
    )


def _plan_labeler(
    requests: list[LabelRequest], lab: LabelerConfig, cache: ResponseCache | None
) -> dict:
    labels = len(requests) * lab.samples
    if lab.simulated:
        return {
            "labels": labels,
            "cached": 0,
            "to_send": 0,
            "input_tokens": 0,
            "output_tokens": 0,
            "cost_usd": 0.0,
        }
    spec = PROVIDERS.get(lab.provider)
    if spec is None:
        raise ValueError(f"provider: unknown {lab.provider!r}; known: {sorted(PROVIDERS)}")
    cached = tin = tout = 0
    for req in requests:
        for k in range(lab.samples):
            call = make_call(req, lab, spec, k, 0, "", lab.max_tokens)
            key = call_key(lab, call, req, k, 0)
            if cache is not None and cache.contains(key):
                cached += 1
                continue
            tin += estimate_input_tokens(req, spec)
            tout += estimate_output_tokens(req, lab)
    cost = (tin * lab.price_input_per_mtok + tout * lab.price_output_per_mtok) / TOKENS_PER_MILLION
    return {
        "labels": labels,
        "cached": cached,
        "to_send": labels - cached,
        "input_tokens": tin,
        "output_tokens": tout,
        "cost_usd": cost,
    }
