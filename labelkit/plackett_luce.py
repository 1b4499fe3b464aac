"""Plackett-Luce choice events and estimators (MAP by Newton, ILSR), vectorised numpy.

The model and both estimators are described in ``labelkit.fusion``, which uses them.
Items are indices 0..N-1; a ranking lists indices, first pick first.

Weights: each ranking may carry a weight w > 0 (its labeller's, ``FusionConfig.weights``).
Every choice event of the ranking then enters the log-likelihood multiplied by w
(weighted likelihood), in both estimators: the MAP objective is
``sum_e w_e log P(winner_e | set_e) - alpha |theta|^2`` and the I-LSR chain rates of an
event are scaled by w_e, whose stationary point is the same weighted-likelihood optimum.
An integer weight w is therefore the same fit as the ranking repeated w times; a
non-integer weight needs no rounding. Unit weights take the unweighted code path, so
they give bit-identical results to a fit without weights.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

_MAX_HALVINGS = 40
"""Newton backtracking: most step halvings before giving up on an ascent step."""


@dataclass(frozen=True)
class ChoiceEvents:
    """All choice events of a scene's rankings, over item indices 0..N-1.

    winners: (E,) int64 index of the object chosen at each event.
    members: (E, N) float64 0/1, the event's choice set (winner included).
    wins: (N,) float64 (weighted) number of events each object won.
    weights: (E,) float64 weight of each event (its ranking's), or None when every
        weight is 1 (the unweighted path).
    """

    winners: np.ndarray
    members: np.ndarray
    wins: np.ndarray
    weights: np.ndarray | None = None


# --------------------------------------------------------------------------- events


def clean_rankings(rankings: Sequence[Sequence[int]], ids: Sequence[int]) -> list[list[int]]:
    """Each ranking without ids not in ``ids`` and without repeats (first one kept)."""
    known = {int(x) for x in ids}
    cleaned: list[list[int]] = []
    for ranking in rankings:
        seen: set[int] = set()
        kept = []
        for x in ranking:
            x = int(x)
            if x in known and x not in seen:
                kept.append(x)
                seen.add(x)
        cleaned.append(kept)
    return cleaned


def check_weights(weights: Sequence[float], count: int) -> np.ndarray | None:
    """(K,) float64 ranking weights, checked (finite, > 0, one per ranking); None if all 1."""
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.size != count:
        raise ValueError(f"weights: expected one per ranking ({count}), got {w.size}")
    if not np.all(np.isfinite(w) & (w > 0.0)):
        raise ValueError("weights: every ranking weight must be a finite number > 0")
    return None if np.all(w == 1.0) else w


def build_events(
    index_rankings: Sequence[Sequence[int]],
    n: int,
    partial: str,
    weights: Sequence[float] | None = None,
) -> ChoiceEvents:
    """Choice events of rankings given as item indices in [0, n).

    prefix: ranking r yields events i < len(r) whose choice set is every item not in
    r[:i] (events with a one-item set carry no information and are skipped).
    subset: ranking r yields events i < len(r) - 1 with choice set r[i:].
    weights: (K,) weight of each ranking (> 0, finite), copied to each of its events;
    None or all ones: unweighted.
    """
    rank_w = None if weights is None else check_weights(weights, len(index_rankings))
    winners: list[np.ndarray] = []
    members: list[np.ndarray] = []
    for ranking in index_rankings:
        r = np.asarray(ranking, dtype=np.int64)
        m = r.size
        steps = np.arange(m)  # (m,) event positions
        if partial == "prefix":
            pos = np.full(n, m, dtype=np.int64)  # unlisted items sit after the prefix
            pos[r] = steps
            keep = steps < n - 1
            sets = pos[None, :] >= steps[keep, None]  # (m', n)
        else:
            pos = np.full(n, -1, dtype=np.int64)  # -1: not in this ranking's subset
            pos[r] = steps
            keep = steps < m - 1
            sets = pos[None, :] >= steps[keep, None]
        winners.append(r[keep])
        members.append(sets)
    if winners:
        w = np.concatenate(winners)
        mem = np.concatenate(members).astype(np.float64)
    else:
        w = np.zeros(0, dtype=np.int64)
        mem = np.zeros((0, n), dtype=np.float64)
    if rank_w is None:
        wins = np.bincount(w, minlength=n).astype(np.float64)
        return ChoiceEvents(winners=w, members=mem, wins=wins)
    event_w = np.repeat(rank_w, [len(x) for x in winners])  # (E,) each ranking's weight
    wins = np.bincount(w, weights=event_w, minlength=n).astype(np.float64)
    return ChoiceEvents(winners=w, members=mem, wins=wins, weights=event_w)


def _weighted_rows(rows: np.ndarray, events: ChoiceEvents) -> np.ndarray:
    """(E, ...) per-event rows times the event weights (unchanged when unweighted)."""
    if events.weights is None:
        return rows
    return rows * events.weights.reshape((-1,) + (1,) * (rows.ndim - 1))


def mean_rank_start(events: ChoiceEvents) -> np.ndarray:
    """Warm start: (N,) float64 centred log-strengths from wins minus expected wins.

    Each event credits its winner 1 and every member 1/|set| (what a uniform model
    expects), both times the event's weight; the sum is a Borda-like mean-rank score,
    scaled to unit spread.
    """
    n = events.members.shape[1]
    if events.winners.size == 0:
        return np.zeros(n)
    sizes = events.members.sum(axis=1)  # (E,)
    expected = _weighted_rows(events.members / sizes[:, None], events).sum(axis=0)  # (N,)
    score = events.wins - expected
    spread = float(np.std(score))
    return (score - score.mean()) / spread if spread > 0 else np.zeros(n)


# --------------------------------------------------------------------------- estimators


def _log_posterior(
    theta: np.ndarray, events: ChoiceEvents, alpha: float
) -> tuple[float, np.ndarray]:
    """Penalised (weighted) PL log-likelihood and the (E, N) choice probabilities."""
    shifted = theta - theta.max()
    z = events.members * np.exp(shifted)[None, :]  # (E, N)
    totals = z.sum(axis=1)  # (E,)
    if events.weights is None:
        loglik = float(shifted[events.winners].sum() - np.log(totals).sum())
    else:  # (E,) log P(winner | set), each times its event's weight
        loglik = float((shifted[events.winners] - np.log(totals)) @ events.weights)
    return loglik - alpha * float(theta @ theta), z / totals[:, None]


def fit_map(
    events: ChoiceEvents, alpha: float, max_iter: int, tol: float
) -> tuple[np.ndarray, int]:
    """MAP log-strengths (N,) under penalty ``alpha * |theta|^2``; Newton + backtracking.

    Same objective as ``choix.opt_rankings`` / ``choix.opt_top1`` with that ``alpha``;
    with event weights, each event's log-likelihood term (and so its gradient and
    Hessian term) is multiplied by its weight. Returns (theta centred, iterations).
    """
    n = events.members.shape[1]
    theta = mean_rank_start(events)
    value, probs = _log_posterior(theta, events, alpha)
    eye = np.eye(n)
    for iteration in range(1, max_iter + 1):
        if events.weights is None:
            expected = probs.sum(axis=0)  # (N,) expected wins
            outer = probs.T @ probs  # (N, N)
        else:  # sqrt-weighted rows keep the symmetric A.T @ A product
            expected = events.weights @ probs
            root = probs * np.sqrt(events.weights)[:, None]  # (E, N)
            outer = root.T @ root
        grad = events.wins - expected - 2.0 * alpha * theta
        neg_hess = np.diag(expected) - outer + 2.0 * alpha * eye  # (N, N) SPD
        step = np.linalg.solve(neg_hess, grad)
        scale = 1.0
        for _ in range(_MAX_HALVINGS):
            new_theta = theta + scale * step
            new_value, new_probs = _log_posterior(new_theta, events, alpha)
            if new_value >= value - 1e-12 * abs(value):
                break
            scale *= 0.5
        theta, value, probs = new_theta, new_value, new_probs
        if float(np.max(np.abs(scale * step))) < tol:
            return theta - theta.mean(), iteration
    raise RuntimeError(f"MAP Plackett-Luce fit did not converge in {max_iter} iterations")


def _stationary(generator: np.ndarray) -> np.ndarray:
    """Stationary distribution (N,) of a CTMC generator, scaled to sum N."""
    n = generator.shape[0]
    system = generator.T.copy()
    system[-1, :] = 1.0  # replace one balance equation by the normalisation
    rhs = np.zeros(n)
    rhs[-1] = float(n)
    return np.linalg.solve(system, rhs)


def fit_ilsr(
    events: ChoiceEvents, alpha: float, max_iter: int, tol: float
) -> tuple[np.ndarray, int]:
    """I-LSR log-strengths (N,): the fixed point of ``choix.ilsr_rankings(alpha)``.

    Chain rate loser -> winner of each event is 1 / (sum of the set's strengths), times
    the event's weight, plus ``alpha`` on every pair (the balance equations of that
    chain are the weighted-likelihood optimality conditions). Converged when the mean absolute change of the centred
    log-strengths is <= ``tol`` (choix's test). Returns (theta centred, iterations).
    """
    n = events.members.shape[1]
    onehot = np.zeros((events.winners.size, n))  # (E, N)
    onehot[np.arange(events.winners.size), events.winners] = 1.0
    theta = mean_rank_start(events)
    for iteration in range(1, max_iter + 1):
        weights = np.exp(theta - theta.max())
        weights *= n / weights.sum()
        inv_totals = _weighted_rows(1.0 / (events.members @ weights), events)  # (E,)
        chain = (events.members * inv_totals[:, None]).T @ onehot + alpha  # (N, N) [l, w]
        np.fill_diagonal(chain, 0.0)
        np.fill_diagonal(chain, -chain.sum(axis=1))
        new_theta = np.log(_stationary(chain))
        new_theta -= new_theta.mean()
        if float(np.abs(new_theta - theta).sum()) <= tol * n:
            return new_theta, iteration
        theta = new_theta
    raise RuntimeError(f"I-LSR Plackett-Luce fit did not converge in {max_iter} iterations")


_FITTERS = {"map": fit_map, "ilsr": fit_ilsr}


def fit_strengths(
    index_rankings: Sequence[Sequence[int]],
    n: int,
    cfg,
    weights: Sequence[float] | None = None,
) -> tuple[np.ndarray, int]:
    """PL log-strengths (n,) float64, centred, from rankings of indices in [0, n).

    weights: (K,) weight of each ranking (weighted likelihood, module docstring), or None.
    """
    events = build_events(index_rankings, n, cfg.partial, weights)
    if events.winners.size == 0:
        return np.zeros(n), 0
    return _FITTERS[cfg.estimator](events, cfg.alpha, cfg.max_iter, cfg.tol)
