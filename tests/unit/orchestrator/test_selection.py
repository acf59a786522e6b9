import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from services.orchestrator.selection import (
    all_pairs,
    chunk_distances,
    dimension_weights,
    farthest_point_sample,
    pairwise_from_probs,
    tournament,
)


def brute_force_fps(cands: np.ndarray, k: int, w: np.ndarray) -> list[int]:
    """Reference: the greedy rule written out with Python loops and explicit distances."""

    def dist(a, b):
        return float(
            np.sqrt(
                sum(((w[d] * (a[h, d] - b[h, d])) ** 2) for h in range(a.shape[0]) for d in range(a.shape[1]))
            )
        )

    chosen = [0]
    while len(chosen) < min(k, len(cands)):
        best, best_d = None, -1.0
        for i in range(len(cands)):
            if i in chosen:
                continue
            d = min(dist(cands[i], cands[c]) for c in chosen)
            if d > best_d + 1e-9:  # strict: the lowest index keeps a tie
                best, best_d = i, d
        chosen.append(best)
    return chosen


@settings(max_examples=60, deadline=None)
@given(
    cands=st.integers(2, 12).flatmap(
        lambda n: arrays(np.float64, (n, 3, 4), elements=st.integers(-4, 4).map(float))
    ),
    k=st.integers(1, 6),
    gw=st.sampled_from([0.0, 0.5, 1.0, 2.0]),
)
def test_fps_matches_brute_force(cands, k, gw):
    w = dimension_weights(4, (3,), gw)
    got = farthest_point_sample(cands, k, w).tolist()
    want = brute_force_fps(cands, k, w)
    # Integer-valued inputs make exact distance ties common; both must resolve them the same way, except
    # where float rounding in the vectorised distance differs from the loop by ~1e-12 on a true tie.
    ref_d = [
        min(np.linalg.norm((cands[i] - cands[c]) * w) for c in want[:n]) for n, i in enumerate(want) if n
    ]
    got_d = [min(np.linalg.norm((cands[i] - cands[c]) * w) for c in got[:n]) for n, i in enumerate(got) if n]
    np.testing.assert_allclose(got_d, ref_d, atol=1e-9)
    assert len(got) == len(set(got)) == min(k, len(cands))
    assert got[0] == 0


def test_fps_exact_on_generic_inputs():
    rng = np.random.default_rng(0)
    for _ in range(20):
        cands = rng.normal(size=(15, 5, 4))
        w = dimension_weights(4)
        assert farthest_point_sample(cands, 5, w).tolist() == brute_force_fps(cands, 5, w)
        # the caller's own distance matrix (the steerer's, which its trigger reads too): the same picks
        assert farthest_point_sample(cands, 5, w, chunk_distances(cands, w)).tolist() == brute_force_fps(
            cands, 5, w
        )


def test_fps_honours_gripper_weight():
    # Candidate 1 differs only in the gripper by 3; candidate 2 only in x by 2.
    base = np.zeros((1, 2, 4))
    grip = base.copy()
    grip[..., 3] = 3.0
    xmove = base.copy()
    xmove[..., 0] = 2.0
    cands = np.concatenate([base, grip, xmove])
    assert farthest_point_sample(cands, 2, dimension_weights(4, (3,), 1.0)).tolist() == [0, 1]
    assert farthest_point_sample(cands, 2, dimension_weights(4, (3,), 0.5)).tolist() == [0, 2]
    assert farthest_point_sample(cands, 2, dimension_weights(4, (3,), 0.0)).tolist() == [0, 2]


def test_fps_k_at_least_n_returns_everything_and_rejects_bad_input():
    cands = np.random.default_rng(1).normal(size=(3, 2, 2))
    assert sorted(farthest_point_sample(cands, 10).tolist()) == [0, 1, 2]
    with pytest.raises(ValueError):
        farthest_point_sample(cands[0], 2)
    with pytest.raises(ValueError):
        farthest_point_sample(cands, 0)
    with pytest.raises(ValueError):
        dimension_weights(4, (7,))


def probs_from_scores(scores, noise=None):
    """P(j better than i) for the all_pairs order, from latent progress scores."""
    i, j = all_pairs(len(scores))
    s = np.asarray(scores, dtype=float)
    return 1.0 / (1.0 + np.exp(-(s[j] - s[i]) * 4.0))


def test_tournament_transitive_critic_picks_best():
    scores = [0.1, 0.9, 0.3, 0.5, 0.2]
    res = tournament(pairwise_from_probs(5, probs_from_scores(scores)))
    assert res.winner == 1
    np.testing.assert_array_equal(res.votes, [0, 4, 2, 3, 1])
    assert res.votes.sum() == 10  # one vote per pair
    np.testing.assert_allclose(res.pairwise + res.pairwise.T, np.ones((5, 5)))


def test_tournament_cyclic_breaks_on_margin_then_index():
    # Rock-paper-scissors: each candidate wins exactly once.
    m = np.full((3, 3), 0.5)
    m[0, 1], m[1, 2], m[2, 0] = 0.9, 0.6, 0.7
    m[1, 0], m[2, 1], m[0, 2] = 0.1, 0.4, 0.3
    res = tournament(m)
    np.testing.assert_array_equal(res.votes, [1, 1, 1])
    # margins: 0 -> 0.4-0.2 = 0.2, 1 -> -0.4+0.1 = -0.3, 2 -> -0.1+0.2 = 0.1
    assert res.winner == 0
    # A perfectly symmetric cycle ties on votes and margins: the lowest index wins.
    sym = np.full((3, 3), 0.5)
    sym[0, 1] = sym[1, 2] = sym[2, 0] = 0.8
    sym[1, 0] = sym[2, 1] = sym[0, 2] = 0.2
    assert tournament(sym).winner == 0


def test_tournament_exact_ties_split_votes():
    res = tournament(np.full((4, 4), 0.5))
    np.testing.assert_array_equal(res.votes, [1.5] * 4)
    assert res.winner == 0


def test_debiasing_cancels_a_position_bias():
    scores = [0.2, 0.8, 0.4, 0.6, 0.1]
    k = len(scores)
    i, j = all_pairs(k)
    true = probs_from_scores(scores)
    bias = 0.45  # the critic always leans towards the second image
    asked = np.clip(true + bias, 0, 1)
    swapped = np.clip((1 - true) + bias, 0, 1)  # asked (a=j, b=i): P(i better) + bias
    biased = tournament(pairwise_from_probs(k, asked))
    debiased = tournament(pairwise_from_probs(k, asked, swapped))
    # The bias makes every later-indexed candidate win its pairs; debiasing restores the true order.
    assert biased.winner == k - 1 and scores[k - 1] != max(scores)
    assert debiased.winner == int(np.argmax(scores))


def test_pairwise_rejects_bad_probabilities():
    with pytest.raises(ValueError):
        pairwise_from_probs(3, np.array([0.5, 0.5]))
    with pytest.raises(ValueError):
        pairwise_from_probs(3, np.array([0.5, np.nan, 0.2]))
    with pytest.raises(ValueError):
        pairwise_from_probs(3, np.array([0.5, 1.2, 0.2]))


def test_all_pairs_is_k_choose_2():
    for k in range(1, 7):
        i, j = all_pairs(k)
        assert list(zip(i.tolist(), j.tolist(), strict=True)) == list(itertools.combinations(range(k), 2))


def test_rank_asks_every_pair_once_or_both_ways_and_votes():
    import asyncio

    from services.orchestrator.selection import asked_pairs, rank

    quality = np.array([0.1, 0.9, 0.5, 0.3])
    asked = []

    async def ask(a, b):
        asked.append((a.copy(), b.copy()))
        return 1.0 / (1.0 + np.exp(-(quality[b] - quality[a]) * 10))

    res = asyncio.run(rank(4, ask))
    assert res.winner == 1 and list(res.votes) == [0.0, 3.0, 2.0, 1.0]
    assert [len(a) for a, _ in asked] == [6]
    a, b = asked_pairs(4, debias=True)
    assert len(a) == 12 and np.array_equal(a[6:], b[:6]) and np.array_equal(b[6:], a[:6])
    biased = asyncio.run(rank(4, lambda a, b: ask(a, b), debias=True))
    np.testing.assert_allclose(biased.pairwise, res.pairwise)  # a symmetric critic: debiasing changes nothing
    assert asyncio.run(rank(1, ask)).winner == 0 and len(asked) == 2  # one candidate: nothing to ask

    async def short(a, b):
        return np.zeros(len(a) - 1)

    with pytest.raises(ValueError, match="probabilities for 6 pairs"):
        asyncio.run(rank(4, short))
