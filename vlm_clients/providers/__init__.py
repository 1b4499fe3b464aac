"""The provider registry: one entry per wire-protocol flavour.

Adding a provider is one module that builds a ``ProviderSpec`` and one line here.
The offline simulated labeller (``provider = "offline"``) needs no HTTP and lives in
``vlm_clients.offline``.
"""

from __future__ import annotations

from vlm_clients.providers.anthropic import ANTHROPIC
from vlm_clients.providers.base import ProviderSpec
from vlm_clients.providers.gemini import GEMINI
from vlm_clients.providers.openai_compat import DASHSCOPE, OLLAMA, OPENAI, OPENROUTER, VLLM

PROVIDERS: dict[str, ProviderSpec] = {
    p.name: p for p in (OPENAI, OPENROUTER, VLLM, OLLAMA, DASHSCOPE, ANTHROPIC, GEMINI)
}

__all__ = ["PROVIDERS", "ProviderSpec"]
