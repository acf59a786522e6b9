import math

import numpy as np
import pytest

from services.orchestrator.choice import (
    carried,
    conservative,
    fps_spread,
    in_k,
    seam_distances,
    seam_winner,
    switch_margin,
    wants_tail,
)
from services.orchestrator.selection import chunk_distances, dimension_weights, tournament

W = dimension_weights(4, (3,), 0.5)


def constant_chunks(values, h=8, d=4):
    return np.repeat(np.asarray(values, np.float64)[:, None, None], h, 1).repeat(d, 2)


def test_spread_is_the_largest_pairwise_distance_fps_sees():
    c = constant_chunks([0.0, 0.1, -0.3])
    # constant chunks: |v_i - v_j| * sqrt(H * sum_d w_d^2), joints weigh 1, the gripper 0.5
    assert fps_spread(c, W) == pytest.approx(0.4 * math.sqrt(8 * (3 + 0.25)))
    assert fps_spread(c, W) == pytest.approx(chunk_distances(c, W).max())
    assert fps_spread(c[:1], W) == 0.0


def test_seam_distance_is_rms_over_the_overlap_and_needs_a_tail():
    c = constant_chunks([0.0, 0.2, 1.0])
    tail = np.full((3, 4), 0.2)  # shorter than the horizon: only the first 3 actions count
    d = seam_distances(c, tail, W)
    rms_w = math.sqrt((3 + 0.25) / 4)
    np.testing.assert_allclose(d, np.array([0.2, 0.0, 0.8]) * rms_w)
    assert seam_distances(c, None, W) is None and seam_distances(c, np.zeros((0, 4)), W) is None
    with pytest.raises(ValueError, match="tail"):
        seam_distances(c, np.zeros((3, 5)), W)


def test_seam_tiebreak_only_reorders_equal_votes_and_weight_trades_votes_for_smoothness():
    all_equal = tournament(np.full((3, 3), 0.5))  # every pair split: votes tie, margins tie
    d = np.array([0.5, 0.1, 0.3])
    assert all_equal.winner == 0 and seam_winner(all_equal, d, "tiebreak", 1.0) == 1
    clear = tournament(np.array([[0.5, 0.2, 0.3], [0.8, 0.5, 0.6], [0.7, 0.4, 0.5]]))  # 1 > 2 > 0
    far = np.array([0.0, 2.0, 0.1])
    assert clear.winner == 1 and seam_winner(clear, far, "tiebreak", 1.0) == 1  # votes first
    assert seam_winner(clear, far, "weight", 0.0) == 1
    assert seam_winner(clear, far, "weight", 1.0) == 2  # 2 votes - 2.0 < 1 vote - 0.1
    assert seam_winner(clear, far, "off", 1.0) == 1 and seam_winner(clear, None, "weight", 1.0) == 1


def test_conservative_switch_keeps_candidate_0_unless_the_winner_beats_it_by_delta():
    m = np.array([[0.5, 0.45, 0.3], [0.55, 0.5, 0.6], [0.7, 0.4, 0.5]])  # 1 wins the vote, beats 0 by 0.05
    res = tournament(m)
    assert res.winner == 1 and switch_margin(m, 1) == pytest.approx(0.05) and switch_margin(m, 0) == 0.0
    assert conservative(m, 1, 0.0) == (1, pytest.approx(0.05), False)  # 0: off
    assert conservative(m, 1, 0.04) == (1, pytest.approx(0.05), False)  # P >= 0.5 + delta: switch
    assert conservative(m, 1, 0.1) == (0, pytest.approx(0.05), True)
    cycle = np.array([[0.5, 0.6, 0.2], [0.4, 0.5, 0.7], [0.8, 0.3, 0.5]])  # a vote cycle
    assert conservative(cycle, 1, 1e-6)[0] == 0  # 1 lost its own duel with 0: kept once the switch is on


def test_a_winner_of_a_vote_candidate_0_was_not_in_is_taken_only_with_the_switch_off():
    sub = tournament(np.array([[0.5, 0.2, 0.4], [0.8, 0.5, 0.7], [0.6, 0.3, 0.5]]))
    pairwise = in_k(sub, (1, 2, 3), 4).pairwise  # candidate 0's frame never arrived: NaN against it
    assert switch_margin(pairwise, 2) == 0.0  # no margin to report, not NaN
    assert conservative(pairwise, 2, 0.0) == (2, 0.0, False)
    assert conservative(pairwise, 2, 0.1) == (0, 0.0, True)


def test_a_partial_tournament_is_put_back_in_the_k_candidates_places():
    sub = tournament(np.array([[0.5, 0.2, 0.4], [0.8, 0.5, 0.7], [0.6, 0.3, 0.5]]))  # winner: sub index 1
    full = in_k(sub, (0, 2, 3), 5)
    assert full.winner == 2 and np.isnan(full.votes[[1, 4]]).all()
    np.testing.assert_array_equal(full.votes[[0, 2, 3]], sub.votes)
    assert full.pairwise[2, 0] == pytest.approx(0.8) and np.isnan(full.pairwise[1, 0])
    # a NaN candidate never wins the seam rule either
    assert seam_winner(full, np.array([1.0, 0.0, 1.0, 1.0, 0.0]), "weight", 100.0) in (0, 2, 3)


def test_a_carried_step_continues_the_previous_chunk():
    c = constant_chunks([0.0, 0.5, 0.21, 0.19])
    assert carried(c, np.full((3, 4), 0.2), W) == 2  # nearest the tail; the lowest index of equals
    assert carried(c, np.full((3, 4), 0.6), W) == 1
    assert carried(c, None, W) == 0 and carried(c, np.zeros((0, 4)), W) == 0  # no tail: candidate 0


def test_the_tail_is_kept_for_the_seam_term_and_for_carried_skips_only():
    assert not wants_tail("off", False)
    assert wants_tail("tiebreak", False) and wants_tail("weight", False) and wants_tail("off", True)
