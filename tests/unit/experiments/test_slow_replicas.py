"""A world model behind slow replicas (services/experiments/slow_replicas.py), the anytime measurement's."""

import asyncio
import dataclasses
import time

import numpy as np
import pytest

from services.common.capabilities import Capabilities
from services.common.types import Observation
from services.experiments.slow_replicas import SlowReplicas, SlowReplicaWorldModel, episode_counts
from services.orchestrator.steerer import Steerer, StepOptions
from tests.unit.orchestrator.fakes import CountingWorldModel, FixedPolicy, chunks
from tests.unit.orchestrator.fakes import SigmoidCritic as Critic

OBS = Observation(task="push", state=np.zeros((2, 39), np.float32))
VALUES = [0.0, 0.3, 0.9, 0.5, 0.8]


def test_the_route_is_random_per_step_the_same_for_the_same_step_and_slow_at_the_set_share():
    r = SlowReplicas(replicas=5, slow=1)
    a = chunks(np.linspace(-1, 1, 5))
    np.testing.assert_array_equal(r.late(a), r.late(a.copy()))  # two arms meeting one step route it alike
    draws = np.concatenate([r.late(chunks(np.random.default_rng(i).uniform(-1, 1, 5))) for i in range(400)])
    assert 0.15 < draws.mean() < 0.25  # one replica in five
    assert not SlowReplicas(slow=0).late(a).any() and SlowReplicas(slow=5).late(a).all()


@pytest.mark.parametrize("bad", [dict(replicas=0), dict(slow=6), dict(slow=-1), dict(delay_s=-1.0)])
def test_a_bad_setup_is_refused(bad):
    with pytest.raises(ValueError):
        SlowReplicas(**bad)


def _slow_steerer(delay_s=30.0):
    # a seed whose route for this step sends some but not all of it to the slow replicas, two or more fast
    cands = chunks([0.0, 0.9, 0.5, 0.3, 0.8])  # VALUES in FPS's order, as the step routes them
    seed = next(s for s in range(100) if 2 <= (~SlowReplicas(5, 2, delay_s, s).late(cands)).sum() < 5)
    wm = SlowReplicaWorldModel(
        CountingWorldModel(), SlowReplicas(replicas=5, slow=2, delay_s=delay_s, seed=seed)
    )
    assert Capabilities.of(None, wm, None).worldmodel.incremental
    return wm, Steerer(FixedPolicy(VALUES), wm, Critic())


def _step(st, seq, **opts):
    return asyncio.run(
        st.step(dataclasses.replace(OBS, seq=seq), StepOptions(num_samples=5, num_candidates=5, **opts))
    )


def test_anytime_votes_among_the_fast_replicas_answers_and_off_waits_for_the_slowest():
    wm, st = _slow_steerer()
    res = _step(st, 0, anytime=True, deadline_s=0.8)
    fast, sent = wm.take_routes()[0]
    late = wm.replicas.late(res.candidates)
    assert sent == 5 and fast == int((~late).sum()) and 2 <= fast < 5
    assert not res.fallback and res.selection == "partial"
    assert res.arrived == tuple(int(i) for i in np.flatnonzero(~late))
    t = time.monotonic()
    off = _step(st, 0, deadline_s=0.5)
    assert off.fallback and off.fallback_reason == "world_model_deadline" and time.monotonic() - t < 2.0
    assert wm.take_routes() == {0: (fast, 5)} and wm.take_routes() == {}


def test_without_slow_replicas_every_step_is_a_full_tournament():
    wm = SlowReplicaWorldModel(CountingWorldModel(), SlowReplicas(slow=0))
    st = Steerer(FixedPolicy(VALUES), wm, Critic())
    res = _step(st, 0, anytime=True, deadline_s=1.0)
    assert (
        res.selection == ""
        and not res.fallback
        and res.candidates[res.chosen_index, 0, 0] == pytest.approx(0.9)
    )
    assert wm.take_routes() == {0: (5, 5)}


def test_an_episodes_counts_name_the_fallbacks_that_had_two_fast_requests():
    routes = {0: (5, 5), 1: (3, 5), 2: (1, 5), 3: (4, 5)}
    assert episode_counts(routes, [False, False, True, True]) == {
        "slow_steps": 3,
        "fell_back_with_two_fast": 1,
    }
    assert episode_counts({}, [True]) == {"slow_steps": 0, "fell_back_with_two_fast": 0}  # no model call
