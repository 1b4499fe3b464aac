"""Test utilities for the VLM clients; never imported by the labelling code.

- ``vlm_clients.testing.loopback``: ``LoopbackServer``, an HTTP server on 127.0.0.1 that
  speaks the OpenAI-compatible, Anthropic and Gemini protocols, answers deterministic
  rankings (with or without step-by-step reasoning) and injects faults. The tests and
  ``benchmarks/bench_vlm.py`` use it; run it alone with
  ``python -m vlm_clients.testing.loopback``.
"""
