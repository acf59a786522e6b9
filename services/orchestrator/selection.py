"""Pure selection logic of the paper's loop: farthest-point pruning and the pairwise tournament (Eq. 1).

numpy only: no ray, grpc, fastapi or torch (tests/unit/orchestrator/test_purity.py enforces it).
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass

import numpy as np


def dimension_weights(
    action_dim: int, gripper_dims: Sequence[int] = (3,), gripper_weight: float = 0.5
) -> np.ndarray:
    """Per-dimension weights: 1 for joints, ``gripper_weight`` for gripper dims (the paper: 0.5, since the
    gripper often dominates the variance). Applied to differences, so a gripper gap counts half."""
    w = np.ones(action_dim, dtype=np.float64)
    for d in gripper_dims:
        if not -action_dim <= d < action_dim:
            raise ValueError(f"gripper dim {d} out of range for action_dim {action_dim}")
        w[d] = gripper_weight
    return w


def chunk_distances(candidates: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Pairwise weighted L2 distance between chunks ``[N, H, D]``: ``sqrt(sum_{h,d} (w_d (a-b))^2)``."""
    flat = (np.asarray(candidates, dtype=np.float64) * weights).reshape(len(candidates), -1)
    sq = np.sum(flat * flat, axis=1)
    d2 = sq[:, None] + sq[None, :] - 2.0 * flat @ flat.T
    np.maximum(d2, 0.0, out=d2)
    np.fill_diagonal(d2, 0.0)
    return np.sqrt(d2)


def farthest_point_sample(
    candidates: np.ndarray, k: int, weights: np.ndarray | None = None, distances: np.ndarray | None = None
) -> np.ndarray:
    """Greedy farthest-point sampling: indices of ``k`` diverse chunks out of ``[N, H, D]``.

    Start rule: index 0. The N samples are i.i.d., so candidate 0 is an unbiased base-policy draw; keeping
    it means "steering" always has the base sample on the table and the rule needs no randomness. Each
    next pick maximises the distance to the nearest already-picked chunk; ties go to the lowest index.
    If ``k >= N`` all indices are returned in greedy order. ``distances``: their
    :func:`chunk_distances` when the caller has them already (the steerer's trigger reads them too).
    """
    cands = np.asarray(candidates)
    if cands.ndim != 3:
        raise ValueError(f"candidates must be [N, H, D], got shape {cands.shape}")
    n = len(cands)
    if n == 0 or k <= 0:
        raise ValueError("farthest_point_sample needs N >= 1 candidates and k >= 1")
    w = np.ones(cands.shape[2]) if weights is None else np.asarray(weights, dtype=np.float64)
    k = min(k, n)
    dist = chunk_distances(cands, w) if distances is None else np.asarray(distances)
    chosen = [0]
    nearest = dist[0].copy()
    nearest[0] = -1.0
    for _ in range(k - 1):
        nxt = int(np.argmax(nearest))  # argmax returns the first maximum: lowest index wins ties
        chosen.append(nxt)
        nearest = np.minimum(nearest, dist[nxt])
        nearest[chosen] = -1.0
    return np.asarray(chosen, dtype=np.int64)


@dataclass(frozen=True)
class TournamentResult:
    """``pairwise[i, j]`` = probability that candidate i shows more progress than j (diagonal 0.5)."""

    votes: np.ndarray  # [K] float (whole votes; 0.5 each on an exact tie)
    pairwise: np.ndarray  # [K, K]
    winner: int
    margins: np.ndarray  # [K] summed (p - 0.5) over opponents, the first tie-break


def all_pairs(k: int) -> tuple[np.ndarray, np.ndarray]:
    """All K-choose-2 pairs ``(i, j)`` with ``i < j``, in row-major order."""
    i, j = np.triu_indices(k, k=1)
    return i.astype(np.int64), j.astype(np.int64)


def pairwise_from_probs(
    k: int, prob_j_better: np.ndarray, prob_i_better_swapped: np.ndarray | None = None
) -> np.ndarray:
    """Build the ``[K, K]`` win-probability matrix from the ``all_pairs(k)`` answers.

    ``prob_j_better[p]`` is the critic's P(j better) asked as (a=i, b=j). With debiasing, the same pair was
    also asked as (a=j, b=i), whose answer ``prob_i_better_swapped[p]`` = P(i better); the two estimates of
    P(j better) are averaged, cancelling a constant preference for either position.
    """
    i, j = all_pairs(k)
    p = np.asarray(prob_j_better, dtype=np.float64)
    if p.shape != i.shape:
        raise ValueError(f"expected {len(i)} pair probabilities for K={k}, got shape {p.shape}")
    if prob_i_better_swapped is not None:
        p = 0.5 * (p + (1.0 - np.asarray(prob_i_better_swapped, dtype=np.float64)))
    if not np.all(np.isfinite(p)) or np.any((p < 0) | (p > 1)):
        raise ValueError("critic probabilities must be finite and within [0, 1]")
    m = np.full((k, k), 0.5)
    m[i, j] = 1.0 - p
    m[j, i] = p
    return m


def tournament(pairwise: np.ndarray) -> TournamentResult:
    """One vote per pair to the preferred candidate; the most votes wins (the paper's Eq. 1).

    An exact 0.5 splits the vote. Ties in votes break on the summed probability margin
    ``sum_j (P(i beats j) - 0.5)`` (the more confident winner), then on the lowest index.
    """
    m = np.asarray(pairwise, dtype=np.float64)
    k = m.shape[0]
    if m.shape != (k, k) or k == 0:
        raise ValueError(f"pairwise must be a non-empty square matrix, got {m.shape}")
    off = ~np.eye(k, dtype=bool)
    wins = np.where(off, (m > 0.5).astype(np.float64) + 0.5 * (m == 0.5), 0.0)
    votes = wins.sum(axis=1)
    margins = np.where(off, m - 0.5, 0.0).sum(axis=1)
    # lexsort: last key is primary. Negate to sort descending; index ascending as the final key.
    # Margins are rounded so sums that are equal but accumulated in another order still tie.
    order = np.lexsort((np.arange(k), -np.round(margins, 9), -votes))
    return TournamentResult(votes=votes, pairwise=m, winner=int(order[0]), margins=margins)


def asked_pairs(k: int, debias: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The ``(a_idx, b_idx)`` a tournament over ``k`` candidates asks about: ``all_pairs(k)``, then, when
    debiasing, the same pairs in swapped order."""
    i, j = all_pairs(k)
    return (np.concatenate([i, j]), np.concatenate([j, i])) if debias else (i, j)


async def rank(
    k: int, ask: Callable[[np.ndarray, np.ndarray], Awaitable[object]], *, debias: bool = False
) -> TournamentResult:
    """The tournament over ``k`` candidates, its pairwise answers from ``ask(a_idx, b_idx)`` (P(b better
    than a) per pair): every pair asked once (both orders when debiasing, the two estimates averaged),
    one vote per pair, the most votes wins. The steering core and the REST critic both rank with it."""
    if k == 1:
        return tournament(np.full((1, 1), 0.5))
    a, b = asked_pairs(k, debias)
    probs = np.asarray(await ask(a, b), dtype=np.float64).reshape(-1)
    if probs.shape != a.shape:
        raise ValueError(f"critic returned {probs.shape[0]} probabilities for {len(a)} pairs")
    half = len(a) // 2 if debias else len(a)
    return tournament(pairwise_from_probs(k, probs[:half], probs[half:] if debias else None))
