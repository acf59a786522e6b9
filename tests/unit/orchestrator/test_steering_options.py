"""Issue 19's steering options in the core: the adaptive trigger, the conservative switch, the anytime
tournament and seam-aware selection, with in-process models (tests/unit/orchestrator/fakes.py)."""

import asyncio
import time

import numpy as np
import pytest

from services.common.capabilities import Capabilities
from services.common.types import Observation
from services.orchestrator.steerer import Steerer, StepOptions
from tests.unit.orchestrator.fakes import CountingWorldModel, FixedPolicy, SlowForSomeWorldModel
from tests.unit.orchestrator.fakes import SigmoidCritic as Critic

H, D = 8, 4
OBS = Observation(task="push", state=np.zeros((2, 39), np.float32))


def step(steerer, previous=None, **opts):
    return asyncio.run(steerer.step(OBS, StepOptions(**opts), previous=previous))


def value(res):
    """The chosen chunk's constant value (positions among K follow FPS's order, not the samples')."""
    return float(res.candidates[res.chosen_index, 0, 0])


# ------------------------------------------------------------------------------------- adaptive trigger


def test_candidates_that_agree_skip_the_models_and_return_candidate_0():
    wm, critic = CountingWorldModel(), Critic()
    st = Steerer(FixedPolicy([0.1, 0.1001, 0.1002, 0.1003]), wm, critic)
    res = step(st, num_samples=4, num_candidates=4, skip_spread=0.01)
    assert res.selection == "skipped" and not res.fallback and res.fallback_reason == ""
    assert res.chosen_index == 0 and wm.calls == 0 and critic.calls == 0 and res.result is None
    np.testing.assert_array_equal(res.actions, res.candidates[0])
    assert 0 < res.fps_spread < 0.01
    # the default (0) never skips; nor does a threshold below the spread
    res = step(st, num_samples=4, num_candidates=4)
    assert res.selection == "" and wm.calls == 1 and res.result is not None and 0 < res.fps_spread
    res = step(st, num_samples=4, num_candidates=4, skip_spread=res.fps_spread)  # strict: below
    assert res.selection == "" and wm.calls == 2


def test_a_carried_skip_takes_the_candidate_nearest_the_previous_tail():
    wm, critic = CountingWorldModel(), Critic()
    st = Steerer(FixedPolicy([0.0, 0.5, -0.5, 0.3]), wm, critic)
    tail = np.full((3, D), 0.45)
    res = step(st, previous=tail, num_samples=4, num_candidates=4, skip_spread=99.0, skip_carry=True)
    assert res.selection == "skipped" and not res.fallback and wm.calls == 0 and critic.calls == 0
    assert value(res) == pytest.approx(0.5)  # not candidate 0 (0.0): the one continuing the tail
    np.testing.assert_array_equal(res.actions, res.candidates[res.chosen_index])
    # without a tail, or without skip_carry, candidate 0 as before
    assert step(st, num_samples=4, num_candidates=4, skip_spread=99.0, skip_carry=True).chosen_index == 0
    assert step(st, previous=tail, num_samples=4, num_candidates=4, skip_spread=99.0).chosen_index == 0
    # a step that is not skipped ignores skip_carry: the tournament picks (the largest value)
    res = step(st, previous=np.full((3, D), -0.5), num_samples=4, num_candidates=4, skip_carry=True)
    assert res.selection == "" and value(res) == pytest.approx(0.5) and wm.calls == 1


def test_a_flagged_step_with_trigger_k_runs_a_smaller_tournament():
    wm, critic = CountingWorldModel(), Critic()
    st = Steerer(FixedPolicy([0.0, 0.5, -0.5, 0.3]), wm, critic)
    res = step(st, num_samples=4, num_candidates=4, skip_spread=99.0, trigger_k=2)
    assert res.selection == "reduced" and not res.fallback and wm.calls == 1
    assert res.arrived == (0, 1) and critic.calls == 1  # one pair: candidate 0 and the farthest from it
    assert np.isnan(res.result.votes[2:]).all() and not np.isnan(res.result.votes[:2]).any()
    # FPS's second pick is 0.5 or -0.5 (equally far from 0.0); the critic prefers the larger value
    assert abs(res.candidates[1, 0, 0]) == pytest.approx(0.5)
    assert value(res) == pytest.approx(max(0.0, float(res.candidates[1, 0, 0])))
    # not flagged: the full tournament; trigger_k at or above K: the full tournament too
    assert step(st, num_samples=4, num_candidates=4, trigger_k=2).selection == ""
    full = step(st, num_samples=4, num_candidates=4, skip_spread=99.0, trigger_k=4)
    assert full.selection == "" and full.arrived == ()
    # 0 or 1: skipped as before
    assert step(st, num_samples=4, num_candidates=4, skip_spread=99.0, trigger_k=1).selection == "skipped"


def test_a_spent_skip_budget_runs_the_full_tournament_for_either_trigger():
    wm, critic = CountingWorldModel(), Critic()
    st = Steerer(FixedPolicy([0.0, 0.5, -0.5, 0.3]), wm, critic)
    base = dict(num_samples=4, num_candidates=4, skip_spread=99.0, skip_budget=2)
    assert step(st, flagged_so_far=1, **base).selection == "skipped" and wm.calls == 0
    spent = step(st, flagged_so_far=2, **base)
    assert spent.selection == "" and spent.flagged is False and wm.calls == 1 and critic.calls == 1
    assert spent.result is not None and not np.isnan(spent.result.votes).any()  # all four voted
    assert step(st, flagged_so_far=5, **{**base, "trigger_k": 2}).selection == ""  # no reduced one either
    assert step(st, flagged_so_far=99, **{**base, "skip_budget": 0}).flagged  # 0: no limit


def test_diverse_candidates_are_steered_and_their_spread_reported():
    st = Steerer(FixedPolicy([0.0, 0.5, -0.5]), CountingWorldModel(), Critic())
    res = step(st, num_samples=3, num_candidates=3, skip_spread=0.01)
    assert res.selection == "" and value(res) == pytest.approx(0.5)  # the largest value wins
    assert res.fps_spread == pytest.approx(1.0 * np.sqrt(H * (3 + 0.25)))  # |0.5 - -0.5|, gripper at 0.5


# ------------------------------------------------------------------------------------ conservative switch


def test_the_switch_leaves_candidate_0_only_for_a_clear_winner():
    # 0.02 above candidate 0: 3 pixel levels, P = sigmoid(0.3) = 0.574
    st = Steerer(FixedPolicy([0.0, 0.02, -0.9]), CountingWorldModel(), Critic())
    res = step(st, num_samples=3, num_candidates=3)  # delta 0: today's behaviour
    assert value(res) == pytest.approx(0.02) and not res.kept_base
    assert res.switch_margin == pytest.approx(1 / (1 + np.exp(-0.3)) - 0.5)
    res = step(st, num_samples=3, num_candidates=3, switch_delta=0.05)
    assert value(res) == pytest.approx(0.02) and not res.kept_base
    res = step(st, num_samples=3, num_candidates=3, switch_delta=0.1)
    assert res.chosen_index == 0 and res.kept_base and not res.fallback and res.selection == ""
    np.testing.assert_array_equal(res.actions, res.candidates[0])
    assert res.candidates[res.result.winner, 0, 0] == pytest.approx(0.02)  # the tournament's own winner


def test_the_switch_margin_is_debiased_when_debiasing_is_on():
    st = Steerer(FixedPolicy([0.0, 0.02, -0.9]), CountingWorldModel(), Critic(bias=0.2))
    biased = step(st, num_samples=3, num_candidates=3)
    fair = step(st, num_samples=3, num_candidates=3, debias=True)
    truth = 1 / (1 + np.exp(-0.3)) - 0.5
    assert fair.switch_margin == pytest.approx(truth, abs=1e-6)  # the position bias cancels
    assert biased.switch_margin != pytest.approx(truth, abs=0.05)
    assert step(st, num_samples=3, num_candidates=3, debias=True, switch_delta=0.1).kept_base


# ------------------------------------------------------------------------------------------ seam-aware


def test_seam_tiebreak_picks_the_candidate_nearest_the_unexecuted_tail():
    st = Steerer(FixedPolicy([0.0, 0.6, -0.3, 0.3]), CountingWorldModel(), Critic(flat=True))
    tail = np.full((4, D), 0.25, np.float32)
    assert step(st, num_samples=4, num_candidates=4, previous=tail).chosen_index == 0  # off: lowest index
    res = step(st, num_samples=4, num_candidates=4, seam="tiebreak", previous=tail)
    assert value(res) == pytest.approx(0.3) and res.seam_distances.shape == (4,)
    assert int(np.argmin(res.seam_distances)) == res.chosen_index
    # without a previous chunk there is no seam term
    res = step(st, num_samples=4, num_candidates=4, seam="tiebreak")
    assert res.chosen_index == 0 and res.seam_distances is None


def test_seam_weight_trades_votes_for_a_smooth_seam():
    st = Steerer(FixedPolicy([0.0, 0.9, -0.9, 0.1]), CountingWorldModel(), Critic(scale=1.0))
    tail = np.zeros((4, D), np.float32)
    loose = step(st, num_samples=4, num_candidates=4, seam="weight", seam_weight=0.0, previous=tail)
    assert value(loose) == pytest.approx(0.9)
    tight = step(st, num_samples=4, num_candidates=4, seam="weight", seam_weight=10.0, previous=tail)
    assert value(tight) in (pytest.approx(0.0), pytest.approx(0.1))


# -------------------------------------------------------------------------------------------- anytime


VALUES = [0.0, 0.3, 0.9, 0.5, 0.8]
FPS_ORDER = [0.0, 0.9, 0.5, 0.3, 0.8]  # the K positions' values: the best is at 1, the second best at 4


def test_a_slow_world_model_for_some_candidates_gives_a_partial_tournament_not_a_fallback():
    wm, critic = SlowForSomeWorldModel([0.0, 30.0, 0.01, 0.02, 30.0]), Critic()  # the two best are slow
    assert Capabilities.of(None, wm, None).worldmodel.incremental
    st = Steerer(FixedPolicy(VALUES), wm, critic)
    t = time.monotonic()
    res = step(st, num_samples=5, num_candidates=5, anytime=True, deadline_s=1.0)
    took = time.monotonic() - t
    np.testing.assert_allclose(res.candidates[:, 0, 0], FPS_ORDER, atol=1e-6)
    assert not res.fallback and res.selection == "partial" and res.arrived == (0, 2, 3)
    assert value(res) == pytest.approx(0.5)  # the best that arrived
    assert np.isnan(res.result.votes[[1, 4]]).all() and np.nansum(res.result.votes) == 3  # C(3, 2) pairs
    assert critic.seen == [3] and wm.cancelled == 2  # the late ones were cancelled
    assert took < 1.0  # within the step's deadline, with the critic's share left
    # off: the same world model's one batched request misses the deadline, the step falls back
    off = step(st, num_samples=5, num_candidates=5, deadline_s=0.5)
    assert off.fallback and off.fallback_reason == "world_model_deadline" and off.selection == ""


def test_failed_candidates_drop_out_of_the_vote():
    st = Steerer(FixedPolicy(VALUES), SlowForSomeWorldModel([0.0] * 5, fail={1}), Critic())
    res = step(st, num_samples=5, num_candidates=5, anytime=True, deadline_s=1.0)
    assert res.selection == "partial" and res.arrived == (0, 2, 3, 4)
    assert value(res) == pytest.approx(0.8)


def test_all_arrived_is_a_full_tournament():
    st = Steerer(FixedPolicy(VALUES), SlowForSomeWorldModel([0.0] * 5), Critic())
    res = step(st, num_samples=5, num_candidates=5, anytime=True, deadline_s=1.0)
    assert res.selection == "" and res.arrived == () and value(res) == pytest.approx(0.9)


@pytest.mark.parametrize("fail", [(), {0}])
def test_a_late_or_failed_candidate_0_costs_its_vote_not_the_step(fail):
    # its replica is slow (or dead): the other four are draws of the same policy, and they arrived
    delays = [0.0] * 5 if fail else [30.0, 0.0, 0.0, 0.0, 0.0]
    st = Steerer(FixedPolicy(VALUES), SlowForSomeWorldModel(delays, fail=fail), Critic())
    res = step(st, num_samples=5, num_candidates=5, anytime=True, deadline_s=0.6)
    assert not res.fallback and res.selection == "partial" and res.arrived == (1, 2, 3, 4)
    assert value(res) == pytest.approx(0.9) and np.isnan(res.result.votes[0])
    assert res.switch_margin == 0.0 and not res.kept_base  # nothing to measure against candidate 0
    # the conservative switch cannot show the winner beats candidate 0, so it keeps it
    kept = step(st, num_samples=5, num_candidates=5, anytime=True, deadline_s=0.6, switch_delta=0.1)
    assert kept.kept_base and kept.chosen_index == 0 and not kept.fallback and kept.selection == "partial"


@pytest.mark.parametrize(
    "delays, fail, reason",
    [
        ([0.0, 30.0, 30.0, 30.0, 30.0], (), "world_model_deadline"),  # only candidate 0 in: no vote
        ([30.0, 30.0, 30.0, 30.0, 0.0], (), "world_model_deadline"),  # only candidate 4 in
        ([0.0, 0.0, 0.0, 0.0, 30.0], {0, 1, 2, 3}, "world_model_error"),  # four died: at once
    ],
)
def test_with_fewer_than_two_candidates_in_the_step_falls_back(delays, fail, reason):
    wm = SlowForSomeWorldModel(delays, fail=fail)
    st = Steerer(FixedPolicy(VALUES), wm, Critic())
    t = time.monotonic()
    res = step(st, num_samples=5, num_candidates=5, anytime=True, deadline_s=0.6)
    assert res.fallback and res.fallback_reason == reason and res.chosen_index == 0
    if fail:
        assert time.monotonic() - t < 0.3  # candidate 0 failing ends the wait
