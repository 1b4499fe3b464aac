"""Configuration of the VLM labelling stage: labellers, retry policy, answer policy, rendering.

Every config is a plain dataclass validated in ``__post_init__``; a bad value raises
``ValueError`` naming the field. The TOML loader (``labelkit.config``) builds them.
API keys never live here: a labeller names the environment variable that holds its
key (``api_key_env``) and the engine reads it from ``os.environ`` at run time.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field

from vlm_clients.urls import url_credential

OFFLINE_PROVIDER = "offline"
"""Provider name of the simulated Plackett-Luce labeller (no network)."""
PHYSICS_PROVIDER = "physics"
"""Provider name of the physics labeller (``labelkit.physics``): it tries the picks of a
simulated sample in PyBullet; no network, no model, one deterministic ranking per sample."""

STRUCTURED_MODES = ("none", "json_object", "json_schema")
REASONING_MODES = ("none", "step_by_step")
BUDGET_OBJECTS = 60
"""Objects in the largest scenes (hard: 60); a step-by-step labeller's ``max_tokens`` must
cover ``prompt_text.expected_output_tokens`` for this many objects."""
IMAGE_FORMATS = ("png", "jpeg")
INVALID_POLICIES = ("reask", "partial")
_ENV_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def _require(cond: bool, name: str, why: str) -> None:
    if not cond:
        raise ValueError(f"{name}: {why}")


@dataclass
class RenderConfig:
    """How the prompt image is drawn and encoded (part of ``prompt_version``).

    max_side: downscale so that the longer side is at most this many pixels (0 = keep).
    tint_alpha: opacity of the per-instance colour tint in [0, 1].
    outline_px: outline thickness in pixels (0 = none).
    font_scale: OpenCV Hershey font scale of the ids at a 1024-pixel-high image; it scales
        with the image height. min_font_scale: smallest scale tried for small objects.
    jpeg_quality / png_compression: encoder settings.
    palette_seed: seed of the fixed tint palette (colours are a function of the id).
    """

    image_format: str = "jpeg"
    max_side: int = 0
    tint_alpha: float = 0.35
    outline_px: int = 2
    font_scale: float = 0.9
    min_font_scale: float = 0.35
    jpeg_quality: int = 90
    png_compression: int = 1
    palette_seed: int = 7

    def __post_init__(self) -> None:
        _require(self.image_format in IMAGE_FORMATS, "image_format", f"one of {IMAGE_FORMATS}")
        _require(self.max_side >= 0, "max_side", "must be >= 0")
        _require(0.0 <= self.tint_alpha <= 1.0, "tint_alpha", "must be in [0, 1]")
        _require(self.outline_px >= 0, "outline_px", "must be >= 0")
        _require(self.font_scale > 0, "font_scale", "must be > 0")
        _require(0 < self.min_font_scale <= self.font_scale, "min_font_scale", "in (0, font_scale]")
        _require(1 <= self.jpeg_quality <= 100, "jpeg_quality", "must be in [1, 100]")
        _require(0 <= self.png_compression <= 9, "png_compression", "must be in [0, 9]")

    @property
    def mime(self) -> str:
        return "image/png" if self.image_format == "png" else "image/jpeg"


@dataclass
class PromptConfig:
    """The ``[label.prompt]`` section: what the prompt asks the model to write.

    reasoning: ``none`` asks for the JSON ranking and nothing else; ``step_by_step`` asks
        the model to reason over the objects and criteria first and end with the JSON
        ranking, as the paper's prompt does ("think step by step"). The parser takes the
        last ranking in the answer; ``raw_text`` keeps the reasoning. The mode is part of
        ``prompt_version``, and step-by-step answers are longer: about
        ``prompt_text.expected_output_tokens`` (``--plan`` prices them).
    """

    reasoning: str = "none"

    def __post_init__(self) -> None:
        _require(self.reasoning in REASONING_MODES, "reasoning", f"one of {REASONING_MODES}")


@dataclass
class RetryPolicy:
    """Retries of one HTTP request and the per-attempt timeouts (seconds).

    max_attempts: HTTP attempts per request for transient failures (timeouts, connection
        errors, 408/409/429/5xx/529, errors inside HTTP 200); then the label fails.
    backoff_base_s / backoff_max_s: full-jitter exponential backoff,
        ``uniform(0, min(backoff_max_s, backoff_base_s * 2**retry))``.
    max_retry_after_s: a server hint (``retry-after-ms``, ``retry-after``, Gemini
        ``RetryInfo``) longer than this stops the provider instead of blocking workers.
    jitter_seed: seed of the backoff jitter generator (does not affect labels).
    """

    max_attempts: int = 6
    backoff_base_s: float = 1.0
    backoff_max_s: float = 60.0
    max_retry_after_s: float = 120.0
    connect_timeout_s: float = 10.0
    read_timeout_s: float = 180.0
    write_timeout_s: float = 60.0
    pool_timeout_s: float = 30.0
    jitter_seed: int = 0

    def __post_init__(self) -> None:
        _require(self.max_attempts >= 1, "max_attempts", "must be >= 1")
        _require(self.backoff_base_s >= 0, "backoff_base_s", "must be >= 0")
        _require(self.backoff_max_s >= self.backoff_base_s, "backoff_max_s", ">= backoff_base_s")
        _require(self.max_retry_after_s >= 0, "max_retry_after_s", "must be >= 0")
        for name in ("connect_timeout_s", "read_timeout_s", "write_timeout_s", "pool_timeout_s"):
            _require(getattr(self, name) > 0, name, "must be > 0")


@dataclass
class LabelerConfig:
    """One labeller: a provider endpoint and model, its sampling and its price.

    provider: a key of ``vlm_clients.providers.PROVIDERS`` (``offline`` needs no network).
    base_url: endpoint root; empty = the provider's public default.
    api_key_env: NAME of the environment variable holding the key (empty = no auth,
        e.g. a local vLLM or Ollama).
    samples: K, labels requested per sample; sample k uses seed ``seed + k``.
    structured_output: ``none``, ``json_object`` or ``json_schema`` (mapped per provider).
    price_*_per_mtok: USD per million input / output tokens (OpenRouter's reported
        ``usage.cost`` wins when present).
    concurrency: requests in flight at once; rpm / tpm: client-side limits (0 = none).
    pl_temperature: offline labeller only; Plackett-Luce temperature of the noisy
        rankings around the reference order (0 = the reference itself).
    ``provider = "physics"`` (``PHYSICS_PROVIDER``) is run by the label stage itself, not
    by this package; it needs ``samples = 1`` (its ranking is deterministic).
    """

    name: str = "offline"
    provider: str = OFFLINE_PROVIDER
    base_url: str = ""
    model: str = ""
    api_key_env: str = ""
    temperature: float = 0.0
    max_tokens: int = 512
    seed: int = 0
    top_p: float | None = None
    structured_output: str = "json_schema"
    image_detail: str = "high"
    price_input_per_mtok: float = 0.0
    price_output_per_mtok: float = 0.0
    samples: int = 5
    concurrency: int = 16
    rpm: float = 0.0
    tpm: float = 0.0
    pl_temperature: float = 1.0

    def __post_init__(self) -> None:
        _require(bool(self.name), "name", "must not be empty")
        _require(bool(self.provider), "provider", "must not be empty")
        _require(self.temperature >= 0, "temperature", "must be >= 0")
        _require(self.max_tokens >= 1, "max_tokens", "must be >= 1")
        _require(self.top_p is None or 0 < self.top_p <= 1, "top_p", "must be in (0, 1]")
        _require(
            self.structured_output in STRUCTURED_MODES,
            "structured_output",
            f"one of {STRUCTURED_MODES}",
        )
        _require(self.image_detail in ("auto", "low", "high"), "image_detail", "auto/low/high")
        _require(self.price_input_per_mtok >= 0, "price_input_per_mtok", "must be >= 0")
        _require(self.price_output_per_mtok >= 0, "price_output_per_mtok", "must be >= 0")
        _require(self.samples >= 1, "samples", "must be >= 1")
        _require(self.concurrency >= 1, "concurrency", "must be >= 1")
        _require(self.rpm >= 0, "rpm", "must be >= 0")
        _require(self.tpm >= 0, "tpm", "must be >= 0")
        _require(self.pl_temperature >= 0, "pl_temperature", "must be >= 0")
        credential = url_credential(self.base_url)
        _require(
            credential is None,
            "base_url",
            f"holds a credential ({credential}); never put a key in a URL: store it in an "
            "environment variable and name that variable with api_key_env",
        )
        _require(
            self.api_key_env == "" or _ENV_NAME.fullmatch(self.api_key_env) is not None,
            "api_key_env",
            "must be an environment variable NAME (letters, digits, _), not a key",
        )
        _require(
            not self.needs_network or bool(self.model),
            "model",
            "required for network providers",
        )
        _require(
            not self.physical or self.samples == 1,
            "samples",
            "the physics labeller gives one deterministic ranking per sample; set samples = 1",
        )

    @property
    def simulated(self) -> bool:
        """The offline labeller (its labels are marked ``simulated``)."""
        return self.provider == OFFLINE_PROVIDER

    @property
    def physical(self) -> bool:
        """The physics labeller (tried picks in simulation)."""
        return self.provider == PHYSICS_PROVIDER

    @property
    def needs_network(self) -> bool:
        return not (self.simulated or self.physical)


@dataclass
class LabelConfig:
    """The label stage: which labellers, how to retry, what to do with invalid answers.

    invalid_policy: ``reask`` sends the request again (new seed, a short corrective note)
        up to ``max_reasks`` times, then keeps the last answer as a partial ranking;
        ``partial`` keeps the first answer's valid ids at once. Either way an invalid
        label has ``valid=False`` and an ``error`` saying which ids were wrong.
        A truncated answer (finish reason ``length``) is never accepted: under either
        policy it is re-asked with twice the token limit while ``max_reasks`` allows.
    trust_env: honour proxy environment variables (then httpx's own transport is used
        instead of the sharded one).
    prompt: ``PromptConfig`` (``reasoning``); with ``step_by_step`` every network
        labeller needs ``structured_output = "none"`` (the answer schema holds the ranking
        alone) and a ``max_tokens`` that covers a step-by-step answer for
        ``BUDGET_OBJECTS`` objects.
    """

    labelers: list[LabelerConfig] = field(default_factory=lambda: [LabelerConfig()])
    retry: RetryPolicy = field(default_factory=RetryPolicy)
    render: RenderConfig = field(default_factory=RenderConfig)
    prompt: PromptConfig = field(default_factory=PromptConfig)
    invalid_policy: str = "reask"
    max_reasks: int = 2
    trust_env: bool = True

    def __post_init__(self) -> None:
        _require(len(self.labelers) >= 1, "labelers", "at least one labeller")
        names = [lab.name for lab in self.labelers]
        _require(len(set(names)) == len(names), "labelers", f"duplicate names in {names}")
        _require(
            self.invalid_policy in INVALID_POLICIES, "invalid_policy", f"one of {INVALID_POLICIES}"
        )
        _require(self.max_reasks >= 0, "max_reasks", "must be >= 0")
        need = expected_output_tokens(self.prompt, BUDGET_OBJECTS)
        for i, lab in enumerate(self.labelers):
            _require(
                not lab.needs_network
                or self.prompt.reasoning == "none"
                or lab.structured_output == "none",
                f"labelers[{i}].structured_output",
                f"{lab.structured_output!r} forces a JSON-only answer, which leaves no room for "
                'the reasoning of prompt.reasoning="step_by_step"; set structured_output = "none"',
            )
            _require(
                not lab.needs_network or lab.max_tokens >= need,
                f"labelers[{i}].max_tokens",
                f"{lab.max_tokens} is below the ~{need} output tokens a "
                f"prompt.reasoning={self.prompt.reasoning!r} answer for {BUDGET_OBJECTS} objects "
                f"needs; raise it (e.g. {1 << (need - 1).bit_length()})",
            )


def apply_overrides(
    cfg: LabelConfig,
    *,
    provider: str | None = None,
    base_url: str | None = None,
    model: str | None = None,
    api_key_env: str | None = None,
    samples: int | None = None,
    concurrency: int | None = None,
) -> LabelConfig:
    """Return ``cfg`` with CLI flags applied to every labeller (``None`` = not given).

    A ``provider`` flag replaces the labellers by one labeller of that provider, named
    after it, keeping the first labeller's other settings.
    """
    given = {
        "base_url": base_url,
        "model": model,
        "api_key_env": api_key_env,
        "samples": samples,
        "concurrency": concurrency,
    }
    changes = {k: v for k, v in given.items() if v is not None}
    if provider is not None:
        changes.update(name=provider, provider=provider)
        labelers = [dataclasses.replace(cfg.labelers[0], **changes)]
    else:
        labelers = [dataclasses.replace(lab, **changes) for lab in cfg.labelers]
    return dataclasses.replace(cfg, labelers=labelers)


# Output-token estimate per answer (the reasoning behind it: ``vlm_clients.prompt_text``).
ANSWER_TOKENS_PER_ID = 4
ANSWER_TOKENS_OVERHEAD = 16
REASONING_TOKENS_PER_ID = 30
REASONING_TOKENS_OVERHEAD = 200


def reasoning_mode(prompt: PromptConfig | str | None) -> str:
    mode = prompt.reasoning if isinstance(prompt, PromptConfig) else (prompt or "none")
    if mode not in REASONING_MODES:
        raise ValueError(f"reasoning: one of {REASONING_MODES}, got {mode!r}")
    return mode


def expected_output_tokens(prompt: PromptConfig | str | None, num_objects: int) -> int:
    """Estimated output tokens of one answer for ``num_objects`` objects (reasoning in ``vlm_clients.prompt_text``)."""
    n = max(int(num_objects), 0)
    tokens = ANSWER_TOKENS_OVERHEAD + ANSWER_TOKENS_PER_ID * n
    if reasoning_mode(prompt) == "step_by_step":
        tokens += REASONING_TOKENS_OVERHEAD + REASONING_TOKENS_PER_ID * n
    return tokens
