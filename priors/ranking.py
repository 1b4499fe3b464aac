"""Agreement between rankings: Kendall tau (the one implementation) and its means.

Rankings are sequences of object ids, first pick first. Pure numpy, so ``priors``,
the fusion, the model metrics and the studies all import it from here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def kendall_tau(a: Sequence[int], b: Sequence[int]) -> float:
    """Kendall tau between two rankings of ids (first pick first), in [-1, 1].

    Partial rankings are compared over their common ids only: tau = (concordant -
    discordant) / (pairs of common ids). Returns nan when fewer than two ids are common.
    Each ranking must list an id at most once.
    """
    pos_b = {int(x): i for i, x in enumerate(b)}
    common = [int(x) for x in a if int(x) in pos_b]
    if len(common) < 2:
        return float("nan")
    pb = np.array([pos_b[x] for x in common], dtype=np.int64)  # (n,) positions in b, a's order
    n = pb.size
    upper = np.triu(np.ones((n, n), dtype=bool), k=1)
    concordant = (pb[None, :] > pb[:, None]) & upper  # (n, n): i before j in both
    num_pairs = n * (n - 1) // 2
    num_concordant = int(concordant.sum())
    return (2 * num_concordant - num_pairs) / num_pairs


def _nanmean(values: list[float]) -> float:
    finite = [v for v in values if not math.isnan(v)]
    return float(np.mean(finite)) if finite else float("nan")


def agreement_to(rankings: Sequence[Sequence[int]], order: Sequence[int]) -> float:
    """Mean Kendall tau of each ranking to ``order`` (undefined taus skipped; nan if none)."""
    return _nanmean([kendall_tau(r, order) for r in rankings])


def pairwise_agreement(rankings: Sequence[Sequence[int]]) -> float:
    """Mean Kendall tau over all pairs of rankings (pairs with undefined tau skipped)."""
    taus = [
        kendall_tau(rankings[i], rankings[j])
        for i in range(len(rankings))
        for j in range(i + 1, len(rankings))
    ]
    return _nanmean(taus)
