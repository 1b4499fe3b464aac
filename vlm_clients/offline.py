"""The offline labeller: noisy rankings around a reference order, no network.

Each ranking is one Plackett-Luce sample whose log-strengths fall linearly with the
position in the reference order (the spatial-priors heuristic order):
``log w_i = -position_i / temperature``. Sampling uses the Gumbel-max identity: sorting
``log w + Gumbel noise`` in decreasing order draws exactly from Plackett-Luce.
Temperature 0 returns the reference itself. Every label it makes is ``simulated``.
"""

from __future__ import annotations

import hashlib

import numpy as np

SEED_BYTES = 8


def offline_seed(sample_id: str, labeler: str, sample_index: int) -> int:
    """Deterministic 64-bit seed from the sample id, the labeller name and the sample index."""
    digest = hashlib.sha256(f"{sample_id}\x00{labeler}\x00{sample_index}".encode()).digest()
    return int.from_bytes(digest[:SEED_BYTES], "little")


def plackett_luce_sample(
    reference: list[int], temperature: float, rng: np.random.Generator
) -> list[int]:
    """One ranking of the ids in ``reference`` (first = most likely first)."""
    n = len(reference)
    if temperature == 0 or n < 2:
        return list(reference)
    log_strength = -np.arange(n, dtype=np.float64) / temperature  # (n,)
    order = np.argsort(-(log_strength + rng.gumbel(size=n)), kind="stable")
    return [int(reference[i]) for i in order]


def simulated_ranking(
    sample_id: str, labeler: str, sample_index: int, reference: list[int], temperature: float
) -> list[int]:
    """The offline label for one (sample, labeller, sample index): reproducible anywhere."""
    rng = np.random.default_rng(offline_seed(sample_id, labeler, sample_index))
    return plackett_luce_sample(reference, temperature, rng)
