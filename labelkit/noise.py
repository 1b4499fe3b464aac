"""Simulated label noise for robustness studies (the paper's label-noise table).

Definition of the noise ratio. For a ranking of n ids there are P = n(n-1)/2 object
pairs. Perturbing with ratio r returns a ranking of the same ids in which exactly
D = round(r * P) pairs have their relative order flipped, i.e. whose normalised
Kendall tau distance to the input is D / P (so the realised fraction matches r up to
the rounding to whole pairs, at most 1 / (2P)); Kendall tau = 1 - 2 D / P. Among all
rankings at that distance the output is drawn uniformly at random.

Sampling uses the inversion table of a permutation: inserting the items one by one,
item i (0-based) adds c_i in [0, i] new inversions, and sum(c_i) is the permutation's
number of inversions. The c_i are drawn one after another, each with probability
proportional to the number of ways the remaining items can complete the total
(Mahonian counts, kept per row up to a factor since only ratios within a row matter),
which makes the result exactly uniform over the permutations with D inversions.

r = 0 keeps the ranking, r = 0.5 is on average as far as a random shuffle, r = 1
reverses it. Rankings of fewer than two ids are returned unchanged.

Two readings of the paper's "randomly perturbs a fraction r of pairwise orders"
(``NoiseConfig.mode``):

- ``flip`` (above): the chosen pairs are reversed. D = round(r P) discordant pairs;
  tau = 1 - 2r, so r = 0.5 is already a full shuffle and r = 0.7 anti-correlated
  (tau = -0.4): a model trained on it would pick *worse* than random.
- ``randomize`` (the default of ``labelkit study noise``): the chosen M = round(r P) pairs are re-drawn at random,
  so each comes out reversed with probability 1/2: D ~ Binomial(M, 1/2) discordant
  pairs, then a ranking uniform among those at distance D. E[tau] = 1 - r, so r = 0.7
  keeps a little signal (tau ~ 0.3) and r = 1 is a full shuffle. This is the reading
  that fits the paper's Table 3, where r = 0.7 lands near GT+random rather than below it.

``NoiseConfig.mode`` defaults to ``flip`` so that ``labelkit noise --ratio r`` keeps its
documented meaning (exactly that fraction of pairs flipped); the noise study passes
its ``--mode`` (default ``randomize``).

Reproducibility: every function takes an explicit ``np.random.Generator``;
``sample_rng(seed, sample_id)`` derives a per-sample generator from the noise seed and
the sample id, so a sample's noise does not depend on shard layout or processing order.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from labelkit.fusion import (
    FusionConfig,
    FusionResult,
    agreement_to,
    fuse,
    fuse_labels,
    kendall_tau,
)
from schemas.records import Label

NOISE_TARGETS = ("labels", "order")
NOISE_MODES = ("randomize", "flip")

MAX_ITEMS = 150
"""Longest ranking the sampler supports: its float64 counts span up to ~1e260."""


@dataclass
class NoiseConfig:
    """The label-noise study's settings.

    ratio: fraction of pairwise orders flipped per ranking, in [0, 1].
    seed: noise seed (combined with each sample id, see ``sample_rng``).
    target: ``"labels"`` perturbs every label ranking and re-fuses the consensus (the
        paper's study: noise in the VLM labels); ``"order"`` perturbs the consensus
        order itself and refits its scores from the perturbed order alone.
    mode: ``flip`` reverses each chosen pair (r = 0.5 is a shuffle; the ``labelkit noise``
        default) or ``randomize`` re-draws each chosen pair at random (r = 0.7 is near a
        random order; the noise study's default); see the module docstring.
    """

    ratio: float = 0.0
    seed: int = 0
    target: str = "labels"
    mode: str = "flip"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.ratio) and 0.0 <= self.ratio <= 1.0):
            raise ValueError(f"ratio must lie in [0, 1], got {self.ratio!r}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed!r}")
        if self.target not in NOISE_TARGETS:
            raise ValueError(f"target must be one of {NOISE_TARGETS}, got {self.target!r}")
        if self.mode not in NOISE_MODES:
            raise ValueError(f"mode must be one of {NOISE_MODES}, got {self.mode!r}")


def num_pairs(n: int) -> int:
    """Object pairs of an n-item ranking: n(n-1)/2."""
    return n * (n - 1) // 2


def flips_for_ratio(n: int, ratio: float) -> int:
    """Pairs to flip in an n-item ranking for ``ratio`` (round half to even)."""
    return int(round(ratio * num_pairs(n)))


class InversionSampler:
    """Uniform sampler of permutations of n items with a given number of inversions.

    ``counts[i]`` is (up to a positive factor) the number of ways items i..n-1 add
    d inversions, for d = 0..P; built once per n and reused across rankings.
    """

    def __init__(self, n: int) -> None:
        if not 0 <= n <= MAX_ITEMS:
            raise ValueError(f"n must lie in [0, {MAX_ITEMS}], got {n}")
        self.n = n
        total = num_pairs(n)
        counts = np.zeros((n + 1, total + 1))  # (n+1, P+1), float64, row-normalised
        counts[n, 0] = 1.0
        for i in range(n - 1, -1, -1):
            # item i adds c in [0, i]: windowed sum of the next row over i + 1 entries
            csum = np.concatenate([[0.0], np.cumsum(counts[i + 1])])  # (P+2,)
            d = np.arange(total + 1)
            row = csum[d + 1] - csum[np.maximum(d - i, 0)]
            counts[i] = row / row.max()
        self._counts = counts

    def sample(self, inversions: int, rng: np.random.Generator) -> np.ndarray:
        """(n,) int64 permutation of 0..n-1 with exactly ``inversions`` inversions."""
        if not 0 <= inversions <= num_pairs(self.n):
            raise ValueError(f"inversions must lie in [0, {num_pairs(self.n)}], got {inversions}")
        remaining = inversions
        uniforms = rng.random(self.n)  # (n,) one draw per item, in [0, 1)
        table = np.zeros(self.n, dtype=np.int64)
        for i in range(self.n):
            c = np.arange(min(i, remaining) + 1)
            cdf = np.cumsum(self._counts[i + 1, remaining - c])  # ways to finish after c
            pick = int(np.searchsorted(cdf, uniforms[i] * cdf[-1], side="right"))
            table[i] = min(pick, c.size - 1)
            remaining -= int(table[i])
        return _permutation_from_table(table)


def _permutation_from_table(table: np.ndarray) -> np.ndarray:
    """Insert item i c_i places from the end: it then precedes c_i earlier items."""
    perm: list[int] = []
    for i, c in enumerate(table.tolist()):
        perm.insert(len(perm) - c, i)
    return np.asarray(perm, dtype=np.int64)


def perturb_ranking(
    ranking: Sequence[int],
    ratio: float,
    rng: np.random.Generator,
    sampler: InversionSampler | None = None,
    mode: str = "flip",
) -> list[int]:
    """The ranking with ``flips_for_ratio(len(ranking), ratio)`` pairs perturbed.

    ranking: ids, first pick first (distinct). sampler: a reusable
    ``InversionSampler(len(ranking))``; built here when None. mode ``flip``: exactly
    that many pairs reversed; ``randomize``: that many pairs re-drawn, each reversed
    with probability 1/2 (see the module docstring).
    """
    n = len(ranking)
    if not 0.0 <= ratio <= 1.0:
        raise ValueError(f"ratio must lie in [0, 1], got {ratio!r}")
    if mode not in NOISE_MODES:
        raise ValueError(f"mode must be one of {NOISE_MODES}, got {mode!r}")
    if n < 2:
        return [int(x) for x in ranking]
    if sampler is None or sampler.n != n:
        sampler = InversionSampler(n)
    chosen = flips_for_ratio(n, ratio)
    discordant = chosen if mode == "flip" else int(rng.binomial(chosen, 0.5))
    perm = sampler.sample(discordant, rng)
    return [int(ranking[j]) for j in perm]


def perturb_rankings(
    rankings: Sequence[Sequence[int]],
    ratio: float,
    rng: np.random.Generator,
    mode: str = "flip",
) -> list[list[int]]:
    """``perturb_ranking`` over a batch, in order, sharing samplers per length."""
    samplers: dict[int, InversionSampler] = {}
    out = []
    for ranking in rankings:
        n = len(ranking)
        if n >= 2 and n not in samplers:
            samplers[n] = InversionSampler(n)
        out.append(perturb_ranking(ranking, ratio, rng, samplers.get(n), mode))
    return out


def discordant_fraction(a: Sequence[int], b: Sequence[int]) -> float:
    """Fraction of pairs of common ids ordered differently in a and b: (1 - tau) / 2."""
    return (1.0 - kendall_tau(a, b)) / 2.0


def sample_rng(seed: int, sample_id: str) -> np.random.Generator:
    """Generator for one sample's noise, from the noise seed and the sample id."""
    digest = hashlib.sha256(sample_id.encode("utf-8")).digest()
    words = [int.from_bytes(digest[i : i + 4], "little") for i in range(0, 16, 4)]
    return np.random.default_rng(np.random.SeedSequence([seed, *words]))


@dataclass
class NoisyLabels:
    """A sample after noise: its labels, the re-fused consensus, and how far it moved.

    consensus_discordance: fraction of object pairs whose order differs between the
    original and the new consensus order.
    """

    labels: list[Label]
    fusion: FusionResult
    consensus_discordance: float


def perturb_labels(
    labels: Sequence[Label], ratio: float, rng: np.random.Generator, mode: str = "flip"
) -> list[Label]:
    """Copies of ``labels`` with each ranking perturbed (other fields unchanged)."""
    rankings = perturb_rankings([lab.ranking for lab in labels], ratio, rng, mode)
    return [replace(lab, ranking=r) for lab, r in zip(labels, rankings, strict=True)]


def _refit_order(
    noisy_order: list[int], labels: Sequence[Label], ids: Sequence[int], fusion: FusionConfig
) -> FusionResult:
    """Consensus = ``noisy_order``; scores from it alone; agreement of the labels to it."""
    result = fuse([noisy_order], ids, fusion)
    from_labels = fuse_labels(labels, ids, fusion)
    result.agreement = agreement_to(from_labels.rankings, result.order)
    result.pairwise_agreement = from_labels.pairwise_agreement
    result.num_input = from_labels.num_input
    result.num_rankings = from_labels.num_rankings
    result.invalid_fraction = from_labels.invalid_fraction
    return result


def apply_noise(
    labels: Sequence[Label],
    ids: Sequence[int],
    order: Sequence[int],
    noise: NoiseConfig,
    fusion: FusionConfig,
    rng: np.random.Generator,
) -> NoisyLabels:
    """Noise one sample per ``noise.target`` and re-fuse.

    labels: the sample's labels; ids: its N object ids; order: its current consensus.
    ``"order"`` target: the labels are kept and the consensus is replaced by the
    perturbed ``order`` (fused as a single ranking so scores stay PL log-strengths).
    """
    if noise.target == "labels":
        new_labels = perturb_labels(labels, noise.ratio, rng, noise.mode)
        result = fuse_labels(new_labels, ids, fusion)
    else:
        new_labels = list(labels)
        noisy = perturb_ranking(order, noise.ratio, rng, mode=noise.mode)
        result = _refit_order(noisy, labels, ids, fusion)
    return NoisyLabels(
        labels=new_labels,
        fusion=result,
        consensus_discordance=discordant_fraction(order, result.order),
    )
