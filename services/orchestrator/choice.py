"""The choice rules layered on the tournament (issue 19): the adaptive trigger's spread, seam-aware
selection, the conservative switch, and a partial tournament's votes put back in the K candidates'
places. (An executed episode's ``seam_jerk`` is in ``services/episodes/smoothness.py``.)

numpy only: no ray, grpc, fastapi or torch (tests/unit/orchestrator/test_purity.py enforces it).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from services.orchestrator.selection import TournamentResult, chunk_distances

SEAM_MODES = ("off", "tiebreak", "weight")


def fps_spread(candidates: np.ndarray, weights: np.ndarray) -> float:
    """The K candidates' largest pairwise distance in FPS's metric (:func:`chunk_distances`): below a
    threshold the candidates barely differ, so the tournament has little to choose between."""
    if len(candidates) < 2:
        return 0.0
    return float(chunk_distances(candidates, weights).max())


def seam_distances(candidates: np.ndarray, tail: np.ndarray | None, weights: np.ndarray) -> np.ndarray | None:
    """Per candidate ``[K, H, D]``, the RMS weighted distance of its first ``L`` actions to ``tail``
    ``[L, D]``, the previous chunk's not-yet-executed actions (what the robot would have done next; BID's
    backward coherence). RMS per action element, so it reads the same whatever ``L`` or ``D``. None
    without a tail."""
    if tail is None:
        return None
    tail = np.asarray(tail, dtype=np.float64)
    cands = np.asarray(candidates, dtype=np.float64)
    if tail.ndim != 2 or tail.shape[1] != cands.shape[2]:
        raise ValueError(f"previous chunk tail must be [L, {cands.shape[2]}], got {tail.shape}")
    n = min(len(tail), cands.shape[1])
    if n == 0:
        return None
    diff = (cands[:, :n] - tail[None, :n]) * weights
    return np.sqrt(np.mean(diff * diff, axis=(1, 2)))


def wants_tail(seam: str, skip_carry: bool) -> bool:
    """Whether a step with these options reads the previous chunk's unexecuted tail (the seam term, a
    carried skip): the one rule for the service's and the in-process selector's tail keeping."""
    return seam != "off" or skip_carry


def carried(candidates: np.ndarray, tail: np.ndarray | None, weights: np.ndarray) -> int:
    """The candidate that continues the previous chunk (the smallest seam distance to its unexecuted
    ``tail``; the lowest index on ties): a skipped step's pick under ``skip_carry``. 0 without a tail."""
    distances = seam_distances(candidates, tail, weights)
    return 0 if distances is None else int(np.argmin(distances))


def seam_winner(result: TournamentResult, distances: np.ndarray | None, mode: str, weight: float) -> int:
    """The winner with the seam term: ``tiebreak``: most votes, then the smallest seam distance, then the
    tournament's own tie-breaks (margin, lowest index); ``weight``: the largest ``votes - weight x
    distance``, then margin, then index. ``off`` or no distances: the tournament's winner. Candidates
    with NaN votes (not voted on: a partial tournament) never win."""
    if mode == "off" or distances is None:
        return result.winner
    if mode not in SEAM_MODES:
        raise ValueError(f"seam must be one of {SEAM_MODES}, got {mode!r}")
    votes = np.asarray(result.votes, dtype=np.float64)
    voted = np.isfinite(votes)
    d = np.where(voted, np.asarray(distances, dtype=np.float64), np.inf)
    v = np.where(voted, votes, -np.inf)
    margins = np.where(voted, result.margins, -np.inf)
    idx = np.arange(len(v))
    # lexsort: the last key is primary; rounded so equal sums accumulated in another order still tie
    if mode == "tiebreak":
        order = np.lexsort((idx, -np.round(margins, 9), np.round(d, 9), -v))
    else:
        score = np.where(voted, v - float(weight) * d, -np.inf)
        order = np.lexsort((idx, -np.round(margins, 9), -np.round(score, 9)))
    return int(order[0])


def switch_margin(pairwise: np.ndarray, winner: int) -> float:
    """P(``winner`` beats candidate 0) - 0.5; 0 when candidate 0 is the winner or was not voted on (a
    partial tournament without it)."""
    p = 0.5 if winner == 0 else float(pairwise[winner, 0])
    return p - 0.5 if np.isfinite(p) else 0.0


def conservative(pairwise: np.ndarray, winner: int, delta: float) -> tuple[int, float, bool]:
    """The conservative switch: ``(chosen, margin, kept_base)``. Leaving candidate 0 (the base draw)
    swaps a known sample for the critic's pick; with ``delta`` > 0 that takes a winner that beats
    candidate 0 with P >= 0.5 + delta (``pairwise`` is already debiased when debiasing is on), so a
    winner of a vote candidate 0 was not in cannot show it and candidate 0 is kept. ``delta`` 0 is off:
    the tournament's winner stands, even one that lost its own duel with candidate 0 (a vote cycle), as
    before the switch existed."""
    margin = switch_margin(pairwise, winner)  # 0 for a winner never matched with candidate 0
    kept = delta > 0 and winner != 0 and margin < delta
    return (0 if kept else winner), margin, kept


def in_k(result: TournamentResult, arrived: Sequence[int], k: int) -> TournamentResult:
    """A tournament among the candidates at positions ``arrived`` (of K) as one over all K: votes,
    margins and pairwise NaN where a candidate was not voted on, the winner by its K position."""
    pos = np.asarray(arrived, dtype=np.int64)
    votes, margins = np.full(k, np.nan), np.full(k, np.nan)
    pairwise = np.full((k, k), np.nan)
    votes[pos], margins[pos] = result.votes, result.margins
    pairwise[np.ix_(pos, pos)] = result.pairwise
    return TournamentResult(votes=votes, pairwise=pairwise, winner=int(pos[result.winner]), margins=margins)
