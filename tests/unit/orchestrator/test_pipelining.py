"""Pipelined steering in the steering service, with instant fake models: hit, miss (the fresh plan's
answer), none and why, the speculation's seed, a real step that preempts it, and the step's deadline
bounding the wait for a hit."""

from __future__ import annotations

import asyncio
import dataclasses
import time

import numpy as np
import pytest

from services.orchestrator.options import step_seed
from services.orchestrator.service import SteeringService
from services.orchestrator.sessions import MemorySessionStore
from services.orchestrator.steerer import Steerer
from tests.unit.orchestrator.fakes import (
    EncodeWorldModel,
    PredictingWorldModel,
    SeededStatePolicy,
    ValueCritic,
    observation,
    robot_next,
    settings,
)


def service(wm=None, critic=None, policy=None, **orchestrator):
    s = settings(**orchestrator)
    s = s.model_copy(update={"steering": s.steering.model_copy(update={"speculate_state_tolerance": 0.05})})
    st = Steerer(policy or SeededStatePolicy(), wm or PredictingWorldModel(), critic or ValueCritic())
    return SteeringService(st, MemorySessionStore(60), s)


async def _settle(svc: SteeringService, timeout: float = 5.0) -> None:
    """Until no speculation is running (they run in the background after a reply)."""
    end = time.monotonic() + timeout
    while svc.limiter.speculative and time.monotonic() < end:
        await asyncio.sleep(0.01)


async def _drive(svc: SteeringService, sid: str, steps: int, noise: float) -> list:
    """A robot executing each reply, its next observation off the prediction by ``noise``."""
    obs = dataclasses.replace(observation(0), images={})
    replies = []
    for _ in range(steps):
        reply = await svc.step(sid, obs)
        replies.append(reply)
        await _settle(svc)
        obs = robot_next(obs, reply.result.actions, reply.result.execute_steps, noise=noise)
    return replies


def test_hit_with_noise_under_tolerance_miss_beyond_it_equals_a_fresh_plan():
    async def main():
        svc = service()
        opened = await svc.open_session({"task": "push", "speculate": True, "seed": 11})
        sid = opened.session_id
        obs0 = dataclasses.replace(observation(0), images={})
        first = await svc.step(sid, obs0)
        assert first.speculation.result == "none" and first.speculation.reason == "first_step"
        await _settle(svc)
        obs1 = robot_next(obs0, first.result.actions, first.result.execute_steps, noise=0.001)
        hit = await svc.step(sid, obs1)
        assert hit.speculation.result == "hit", hit.speculation
        assert 0 < hit.speculation.state_distance <= 0.05 and hit.speculation.saved_ms > 0
        assert svc.steerer.policy.seeds[:2] == [
            step_seed(11, 0),
            step_seed(11, 1),
        ]  # the speculation's: seq 1's own seed
        await _settle(svc)
        obs2 = robot_next(obs1, hit.result.actions, hit.result.execute_steps, noise=0.2)  # far off
        miss = await svc.step(sid, obs2)
        assert miss.speculation.result == "miss" and miss.speculation.reason == "state"
        assert miss.speculation.state_distance > 0.05
        # A session that does not speculate, same seed, same observation: the same answer.
        plain = service()
        other = (await plain.open_session({"task": "push", "seed": 11})).session_id
        for o in (obs0, obs1):
            await plain.step(other, o)
        fresh = await plain.step(other, obs2)
        assert fresh.speculation is None
        np.testing.assert_array_equal(miss.result.actions, fresh.result.actions)
        gap = await svc.step(sid, dataclasses.replace(obs2, seq=5))
        assert gap.speculation.result == "none" and gap.speculation.reason == "seq_gap"
        await svc.end_session(sid)
        assert len(svc.pipeline.table) == 0 and svc.limiter.speculative == 0

    asyncio.run(main())


def test_without_a_predictor_every_step_says_none_and_why():
    async def main():
        svc = service(wm=EncodeWorldModel())
        sid = (await svc.open_session({"task": "push", "speculate": True})).session_id
        await svc.step(sid, observation(0))
        second = await svc.step(sid, observation(1))
        assert second.speculation.result == "none" and second.speculation.reason == "no_predictor"
        off = (await svc.open_session({"task": "push"})).session_id
        assert (await svc.step(off, observation(0))).speculation is None  # off: nothing said

    asyncio.run(main())


def test_a_real_step_preempts_a_speculation_holding_the_only_slot():
    async def main():
        critic = ValueCritic(delay=0.4)
        svc = service(critic=critic, max_concurrent_steps=1, max_queued_steps=0)
        a = (await svc.open_session({"task": "push", "speculate": True})).session_id
        b = (await svc.open_session({"task": "push"})).session_id
        obs0 = dataclasses.replace(observation(0), images={})
        first = await svc.step(a, obs0)
        assert svc.limiter.speculative == 1 and svc.limiter.full  # the speculation took the free slot
        t = time.monotonic()
        other = await svc.step(b, observation(0))  # never refused, never queued behind it
        assert not other.result.fallback and time.monotonic() - t < 1.5
        assert svc.limiter.speculative == 0
        nxt = robot_next(obs0, first.result.actions, first.result.execute_steps)
        again = await svc.step(a, nxt)
        assert again.speculation.result == "none" and again.speculation.reason == "preempted"

    asyncio.run(main())


def test_a_hit_never_waits_past_the_step_deadline():
    async def main():
        svc = service(critic=ValueCritic(delay=1.0))
        sid = (await svc.open_session({"task": "push", "speculate": True})).session_id
        obs0 = dataclasses.replace(observation(0), images={})
        first = await svc.step(sid, obs0)
        nxt = robot_next(obs0, first.result.actions, first.result.execute_steps)
        t = time.monotonic()
        reply = await svc.step(sid, nxt, received_at=t, deadline_at=t + 0.3)  # the caller's deadline
        took = time.monotonic() - t
        assert took < 0.3, took
        assert reply.speculation.result == "hit"
        assert reply.result.fallback and reply.result.fallback_reason == "speculation_deadline"

    asyncio.run(main())


def test_draining_cancels_speculations():
    async def main():
        svc = service(critic=ValueCritic(delay=0.5))
        sid = (await svc.open_session({"task": "push", "speculate": True})).session_id
        await svc.step(sid, dataclasses.replace(observation(0), images={}))
        assert svc.limiter.speculative == 1
        svc.start_draining()
        assert svc.limiter.speculative == 0 and len(svc.pipeline.table) == 0
        await asyncio.sleep(0.05)  # the cancelled task unwinds without complaint

    asyncio.run(main())


@pytest.mark.parametrize("value", ["yes", 1])
def test_speculate_must_be_a_boolean(value):
    from services.orchestrator.errors import InvalidArgument

    with pytest.raises(InvalidArgument, match="options.speculate"):
        service().resolve_options({"speculate": value})


def test_a_speculation_never_takes_a_slot_a_real_step_waits_for():
    async def main():
        svc = service(critic=ValueCritic(delay=0.2), max_concurrent_steps=1, max_queued_steps=1)
        a = (await svc.open_session({"task": "push", "speculate": True})).session_id
        b = (await svc.open_session({"task": "push"})).session_id
        obs0 = dataclasses.replace(observation(0), images={})
        first, other = await asyncio.gather(svc.step(a, obs0), svc.step(b, observation(0)))
        assert not other.result.fallback  # b waited for a's slot, then got it: a's speculation did not
        await _settle(svc)
        nxt = robot_next(obs0, first.result.actions, first.result.execute_steps)
        again = await svc.step(a, nxt)
        assert (again.speculation.result, again.speculation.reason) == ("none", "busy")
        assert svc.limiter.active in (0, 1) and svc.limiter.waiting == 0

    asyncio.run(main())


class _FailingOnCue(PredictingWorldModel):
    """Its video model raises while ``failing`` is set (a replica that died under the speculation)."""

    def __init__(self) -> None:
        super().__init__()
        self.failing = False

    def predict(self, obs, cands):
        if self.failing:
            raise RuntimeError("replica lost")
        return super().predict(obs, cands)


def test_a_speculation_that_fell_back_is_not_used_the_real_state_is_planned_afresh():
    async def main():
        wm = _FailingOnCue()
        svc = service(wm=wm)
        sid = (await svc.open_session({"task": "push", "speculate": True, "seed": 3})).session_id
        obs0 = dataclasses.replace(observation(0), images={})
        wm.failing = True
        first = await svc.step(sid, obs0)  # the fresh plan falls back, and so does its speculation
        assert first.result.fallback and first.result.fallback_reason == "world_model_error"
        await _settle(svc)
        wm.failing = False
        obs1 = robot_next(obs0, first.result.actions, first.result.execute_steps)
        reply = await svc.step(sid, obs1)
        assert reply.speculation.result == "none" and reply.speculation.reason == "fell_back"
        assert not reply.result.fallback  # planned afresh on the real observation, steered

    asyncio.run(main())


def test_a_speculation_gets_the_real_steps_deadline_counted_from_when_its_observation_is_due():
    async def main():
        svc = service()
        sid = (await svc.open_session({"task": "push", "speculate": True, "deadline_s": 2.0})).session_id
        seen: list[float] = []
        plan = svc.steerer.step

        async def recording(obs, options=None, **kw):
            seen.append(options.deadline_s)
            return await plan(obs, options, **kw)

        svc.steerer.step = recording
        obs = dataclasses.replace(observation(0), images={})
        reply = await svc.step(sid, obs)
        await _settle(svc)
        assert seen[-1] == pytest.approx(2.0)  # no gap measured yet: the session's deadline
        for _ in range(2):
            await asyncio.sleep(0.3)  # the robot executes
            obs = robot_next(obs, reply.result.actions, reply.result.execute_steps)
            reply = await svc.step(sid, obs)
            assert reply.speculation.result == "hit"
            await _settle(svc)
        assert 2.3 <= seen[-1] < 2.6, seen  # the deadline plus the gap the robot took

    asyncio.run(main())


def test_a_session_whose_speculations_keep_missing_stops_speculating_but_probes():
    async def main():
        s = settings()
        st = s.steering.model_copy(update={"speculate_state_tolerance": 0.05, "speculate_min_hit_rate": 0.5})
        steerer = Steerer(SeededStatePolicy(), PredictingWorldModel(), ValueCritic())
        svc = SteeringService(steerer, MemorySessionStore(60), s.model_copy(update={"steering": st}))
        sid = (await svc.open_session({"task": "push", "speculate": True})).session_id
        replies = await _drive(svc, sid, 10, noise=0.5)  # always off
        seen = [(r.speculation.result, r.speculation.reason) for r in replies]
        gated = ("none", "low_hit_rate")
        assert seen[:5] == [("none", "first_step")] + [("miss", "state")] * 4, seen
        assert seen[5:8] == [gated] * 3, seen  # 4 checked, none hit: seqs 5-7 plan only afresh
        assert seen[8] == ("miss", "state") and seen[9] == gated, seen  # seq 8 probes
        assert steerer.worldmodel.predictions == 5  # seqs 1-4 and the probe

    asyncio.run(main())


def test_a_speculation_spends_the_sessions_skip_budget_as_the_fresh_plan_would():
    async def main():
        svc = service()
        opts = {"task": "push", "speculate": True, "seed": 3, "skip_spread": 1e9, "skip_budget": 1}
        sid = (await svc.open_session(opts)).session_id
        got = [(r.speculation.result, r.result.selection) for r in await _drive(svc, sid, 3, noise=0.001)]
        # the first step spends the budget; the speculations made after it plan in full, and hit
        assert got == [("none", "skipped"), ("hit", ""), ("hit", "")]
        assert (await svc.end_session(sid)).flagged == 1

    asyncio.run(main())
