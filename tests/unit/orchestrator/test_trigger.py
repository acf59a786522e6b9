"""The learned adaptive trigger: its features, its model file, and the steerer skipping by it."""

import asyncio
import dataclasses
import json

import numpy as np
import pytest

from services.common.types import Observation
from services.orchestrator.selection import chunk_distances
from services.orchestrator.steerer import Steerer, StepOptions
from services.orchestrator.trigger import (
    FEATURES,
    TriggerModel,
    draw_features,
    state_features,
    trigger_features,
)
from tests.unit.orchestrator.fakes import CountingWorldModel, FixedPolicy
from tests.unit.orchestrator.fakes import SigmoidCritic as Critic

W = np.array([1.0, 1.0, 1.0, 0.5])


def model(replan_weight=-2.0, skip_score=0.5):
    """P(decisive) = sigmoid(replan_weight * (replan - 2)): early re-plans decisive, late ones not."""
    return TriggerModel(
        mean=(0.0, 0.0, 0.0, 2.0), scale=(1.0, 1.0, 1.0, 1.0), weights=(0.0, 0.0, 0.0, replan_weight),
        bias=0.0, skip_score=skip_score, fit={"share": 0.5},
    )  # fmt: skip


def test_the_features_are_the_spreads_of_the_chunk_its_executed_part_and_the_gripper():
    cands = np.zeros((3, 8, 4))
    cands[1, 4:, 0] = 1.0  # differs after the executed part only
    cands[2, :4, 3] = 0.5  # closes the gripper a little while executed
    f = trigger_features(cands, W, execute_steps=4, seq=7, gripper_dims=(3,))
    assert set(f) == set(FEATURES)
    assert f["spread"] == pytest.approx(np.sqrt(4 + 4 * 0.25**2))
    assert f["spread_exec"] == pytest.approx(0.5) and f["grip_spread"] == pytest.approx(0.5)
    assert f["replan"] == 7.0
    assert trigger_features(cands, W, 4, 0, ())["grip_spread"] == 0.0  # no gripper: no gripper term
    assert trigger_features(cands, W, 99, 0, (3,))["spread_exec"] == f["spread"]  # executes it all


def test_the_model_scores_round_trip_and_a_bad_file_is_refused_naming_the_setting(tmp_path):
    m = model()
    feats = {"spread": 1.0, "spread_exec": 1.0, "grip_spread": 0.0, "replan": 2.0}
    assert m.p_decisive(feats) == pytest.approx(0.5)
    assert m.p_decisive({**feats, "replan": 0.0}) > 0.98 > 0.02 > m.p_decisive({**feats, "replan": 4.0})
    path = tmp_path / "trigger.json"
    path.write_text(json.dumps(m.to_dict()))
    assert TriggerModel.load(path) == m
    good = m.to_dict()
    for bad in (
        {**good, "features": ["spread"]},
        {**good, "weights": [0.0, 0.0, float("nan"), 1.0]},
        {**good, "scale": [1.0, 0.0, 1.0, 1.0]},
        {**good, "skip_score": 1.5},
        {**good, "bias": "x"},
    ):
        path.write_text(json.dumps(bad))
        with pytest.raises(ValueError, match="steering.skip_model"):
            TriggerModel.load(path)
    with pytest.raises(ValueError, match="steering.skip_model"):
        TriggerModel.load(tmp_path / "missing.json")


def test_the_steerer_skips_a_replan_the_model_calls_undecisive_and_steers_the_rest():
    wm, critic = CountingWorldModel(), Critic()
    st = Steerer(FixedPolicy([0.0, 0.5, -0.5]), wm, critic)
    opts = StepOptions(num_samples=3, num_candidates=3, trigger=model(), skip_score=0.5)

    def at(seq, o=opts):
        obs = Observation(task="push", state=np.zeros((2, 39), np.float32), seq=seq)
        return asyncio.run(st.step(obs, o))

    late = at(4)  # P = sigmoid(-4) < 0.5
    assert late.selection == "skipped" and late.chosen_index == 0 and not late.fallback
    assert wm.calls == 0 and critic.calls == 0
    early = at(0)  # P = sigmoid(4): steered, the largest value wins
    assert early.selection == "" and wm.calls == 1 and early.candidates[early.chosen_index, 0, 0] == 0.5
    assert at(4, dataclasses.replace(opts, skip_score=0.0)).selection == ""  # the session turned it off
    assert at(4, dataclasses.replace(opts, trigger=None)).selection == ""  # no model: never skips


def gripper_model(skip_score=0.5):
    """P(decisive) = sigmoid(4 (state[3] - 0.5)): an open gripper (1) decisive, a closed one (0) not."""
    return TriggerModel(
        mean=(0.5,), scale=(1.0,), weights=(4.0,), bias=0.0, skip_score=skip_score, fit={},
        features=("state[3]",),
    )  # fmt: skip


def test_a_model_may_read_the_robots_proprio_state_and_skips_by_it():
    m = gripper_model()
    assert state_features(np.arange(5.0), m.features) == {"state[3]": 3.0}
    assert state_features(np.array([[9.0] * 5, [0, 0, 0, 0.25, 0]]), m.features) == {"state[3]": 0.25}
    assert state_features(np.zeros(3), m.features) is None  # the robot's state has no index 3
    assert state_features(np.zeros(3), FEATURES) == {}
    wm, critic = CountingWorldModel(), Critic()
    st = Steerer(FixedPolicy([0.0, 0.5, -0.5]), wm, critic)
    opts = StepOptions(num_samples=3, num_candidates=3, trigger=m, skip_score=0.5)

    def with_gripper(opening, dims=39):
        state = np.zeros((2, dims), np.float32)
        state[-1, 3 % dims] = opening
        return asyncio.run(st.step(Observation(task="push", state=state, seq=1), opts))

    closed = with_gripper(0.0)
    assert closed.selection == "skipped" and wm.calls == 0
    assert with_gripper(1.0).selection == "" and wm.calls == 1
    assert with_gripper(0.0, dims=3).selection == "" and wm.calls == 2  # unknown: never skipped by it


def test_a_models_feature_names_are_checked(tmp_path):
    good = gripper_model().to_dict()
    path = tmp_path / "trigger.json"
    path.write_text(json.dumps(good))
    assert TriggerModel.load(path) == gripper_model()
    for names in ([], ["state[-1]"], ["state[01]"], ["gripper"], ["state[3]", "state[3]"], "state[3]"):
        n = len(names) if isinstance(names, list) else 1
        path.write_text(json.dumps({**good, "features": names, "mean": [0.0] * n, "scale": [1.0] * n,
                                    "weights": [0.0] * n}))  # fmt: skip
        with pytest.raises(ValueError, match=r"steering.skip_model .*features"):
            TriggerModel.load(path)
    path.write_text(json.dumps({**good, "features": ["spread", "state[3]"]}))  # one weight for two
    with pytest.raises(ValueError, match="mean must be a list of 2 numbers"):
        TriggerModel.load(path)


def test_a_model_may_read_the_whole_draws_dispersion_computed_only_when_named():
    one = np.zeros((1, 4, 4))
    assert draw_features(chunk_distances(one, W)) == {"n_p50": 0.0}
    draw = np.zeros((3, 4, 4))
    draw[1] += 1.0  # distances: 0-1 sqrt(4 * 3.25), 0-2 0, 1-2 sqrt(4 * 3.25): median sqrt(13)
    assert draw_features(chunk_distances(draw, W))["n_p50"] == pytest.approx(np.sqrt(13.0))
    m = TriggerModel(
        mean=(1.0,), scale=(1.0,), weights=(4.0,), bias=0.0, skip_score=0.5, fit={}, features=("n_p50",)
    )  # P(decisive) = sigmoid(4 (n_p50 - 1))
    wm, critic = CountingWorldModel(), Critic()
    obs = Observation(task="push", state=np.zeros((2, 39), np.float32), seq=1)
    opts = StepOptions(num_samples=5, num_candidates=2, trigger=m, skip_score=0.5)
    # FPS keeps 0 and the far one: the candidates' spread is the same, the draws' median is not
    tight = asyncio.run(Steerer(FixedPolicy([0.0, 0.0, 0.0, 0.0, 0.9]), wm, critic).step(obs, opts))
    assert tight.selection == "skipped" and wm.calls == 0
    loose = asyncio.run(Steerer(FixedPolicy([0.0, 0.9, -0.9, 0.9, -0.9]), wm, critic).step(obs, opts))
    assert loose.selection == "" and wm.calls == 1
    assert TriggerModel.from_dict(m.to_dict()) == m
