import asyncio
import json
import math
import time

import numpy as np
import pytest

from services.common.settings import SteeringSettings
from services.orchestrator.errors import (
    DeadlineExceeded,
    InvalidArgument,
    ResourceExhausted,
    SessionNotFound,
    Unavailable,
)
from services.orchestrator.service import SteeringService
from services.orchestrator.sessions import MemorySessionStore
from services.orchestrator.steerer import Steerer
from tests.unit.orchestrator.fakes import (
    AsyncScalarPolicy,
    EncodeWorldModel,
    ScalarPolicy,
    SeedRecordingPolicy,
    ValueCritic,
    observation,
    settings,
)


def service(policy=None, critic=None, s=None, **orchestrator):
    st = Steerer(policy or ScalarPolicy(), EncodeWorldModel(), critic or ValueCritic())
    return SteeringService(st, MemorySessionStore(60), s or settings(max_sessions=3, **orchestrator))


def run(coro):
    return asyncio.run(coro)


def test_options_default_clamp_and_reject_nonsense():
    svc = service(s=settings(max_num_samples=32, max_num_candidates=4, max_deadline_s=5.0))
    o = svc.resolve_options({"task": "push"})
    assert (o.num_samples, o.num_candidates, o.execute_steps, o.deadline_s, o.steering) == (
        16,
        4,
        4,
        2.0,
        True,
    )
    assert isinstance(o.seed, int)  # a seed is always chosen and reported
    o = svc.resolve_options(
        {"num_samples": 1000, "num_candidates": 10, "deadline_s": 99.0, "execute_steps": 99, "seed": 7}
    )
    assert (o.num_samples, o.num_candidates, o.deadline_s, o.execute_steps, o.seed) == (32, 4, 5.0, 8, 7)
    assert svc.resolve_options({"num_samples": 2}).num_candidates == 2  # the default K follows a small N
    for bad, field in [
        ({"num_samples": 4, "num_candidates": 5}, "options.num_candidates"),
        ({"num_samples": 0}, "options.num_samples"),
        ({"execute_steps": -1}, "options.execute_steps"),
        ({"deadline_s": math.nan}, "options.deadline_s"),
        ({"deadline_s": -1.0}, "options.deadline_s"),
        ({"steering": "yes"}, "options.steering"),
        ({"colour": 1}, "options.colour"),
    ]:
        with pytest.raises(InvalidArgument) as e:
            svc.resolve_options(bad)
        assert e.value.field == field and str(e.value).startswith(field)
        assert isinstance(e.value, ValueError)


def test_step_runs_the_session_options_and_counts():
    async def main():
        svc = service()
        opened = await svc.open_session({"task": "push", "num_samples": 10, "num_candidates": 3}, "robot")
        sid = opened.session_id
        assert opened.action_horizon == 8 and opened.action_dim == 4
        for seq in range(3):
            reply = await svc.step(sid, observation(seq))
            assert reply.result.candidates.shape[0] == 3 and not reply.result.fallback
            assert reply.num_samples == 10 and reply.record.steps == seq + 1
        with pytest.raises(InvalidArgument, match="observation.seq"):
            await svc.step(sid, observation(1))  # older than the last one served
        rec = await svc.end_session(sid, "success")
        assert (rec.steps, rec.fallbacks) == (3, 0)
        with pytest.raises(SessionNotFound):
            await svc.step(sid, observation(5))
        with pytest.raises(SessionNotFound):
            await svc.end_session(sid)
        with pytest.raises(InvalidArgument, match="outcome"):
            await svc.end_session(sid, "maybe")

    run(main())


def test_max_sessions_is_resource_exhausted():
    async def main():
        svc = service()
        for _ in range(3):
            await svc.open_session({}, "r")
        with pytest.raises(ResourceExhausted, match="max_sessions=3"):
            await svc.open_session({}, "r")

    run(main())


def test_caller_deadline_caps_the_session_deadline():
    async def main():
        svc = service(critic=ValueCritic(delay=5.0))
        sid = (await svc.open_session({"deadline_s": 10.0}, "r")).session_id
        t = time.monotonic()
        reply = await svc.step(sid, observation(0), received_at=t, deadline_at=t + 0.3)
        elapsed = time.monotonic() - t
        assert reply.result.fallback and reply.result.fallback_reason == "critic_deadline"
        assert elapsed < 0.3 + 0.1  # target 0.26 s; slack for a loaded 2-core CI machine
        assert reply.record.fallbacks == 1
        with pytest.raises(DeadlineExceeded):
            await svc.step(sid, observation(1), received_at=t, deadline_at=time.monotonic() + 0.01)

    run(main())


def test_policy_failures_map_to_deadline_and_unavailable():
    async def main():
        svc = service(policy=ScalarPolicy(fail=True))
        sid = (await svc.open_session({}, "r")).session_id
        with pytest.raises(Unavailable, match="policy failed"):
            await svc.step(sid, observation(0))
        svc = service(policy=AsyncScalarPolicy(delay=1.0))
        sid = (await svc.open_session({"deadline_s": 0.2}, "r")).session_id
        with pytest.raises(DeadlineExceeded, match="policy did not answer"):
            await svc.step(sid, observation(0))
        assert (await svc.store.get(sid)).steps == 0  # a failed step is not counted

    run(main())


def test_concurrency_limit_refuses_at_once_beyond_the_queue():
    async def main():
        svc = service(policy=AsyncScalarPolicy(delay=0.3), max_concurrent_steps=1, max_queued_steps=1)
        sid = (await svc.open_session({}, "r")).session_id
        t = time.monotonic()
        results = await asyncio.gather(
            *[svc.step(sid, observation(0)) for _ in range(3)], return_exceptions=True
        )
        kinds = sorted(type(r).__name__ for r in results)
        assert kinds == ["ResourceExhausted", "StepReply", "StepReply"]
        refused = next(r for r in results if isinstance(r, ResourceExhausted))
        assert "max_concurrent_steps=1" in str(refused)
        assert time.monotonic() - t < 1.5
        assert svc.limiter.active == 0 and svc.limiter.waiting == 0

    run(main())


def test_queue_wait_counts_against_the_deadline():
    async def main():
        svc = service(policy=AsyncScalarPolicy(delay=0.4), max_concurrent_steps=1, max_queued_steps=4)
        sid = (await svc.open_session({"deadline_s": 0.3}, "r")).session_id
        with pytest.raises(ResourceExhausted, match="no planning slot"):
            await asyncio.gather(svc.step(sid, observation(0)), svc.step(sid, observation(0)))

    # The first step itself exceeds its deadline too; gather raises whichever fails first.
    with pytest.raises((ResourceExhausted, DeadlineExceeded)):
        run(main())


def test_draining_refuses_new_work_and_waits_for_in_flight_steps():
    async def main():
        svc = service(policy=AsyncScalarPolicy(delay=0.3))
        sid = (await svc.open_session({}, "r")).session_id
        task = asyncio.create_task(svc.step(sid, observation(0)))
        await asyncio.sleep(0.05)
        svc.start_draining()
        assert not await svc.wait_idle(0.01)
        with pytest.raises(Unavailable, match="draining"):
            await svc.step(sid, observation(1))
        with pytest.raises(Unavailable):
            await svc.open_session({}, "r")
        assert await svc.wait_idle(2.0)
        assert isinstance((await task).result.actions, np.ndarray)

    run(main())


def test_the_session_seed_makes_each_steps_policy_seed():
    pol = SeedRecordingPolicy()
    svc = service(policy=pol)

    async def session(seed, steps):
        sid = (await svc.open_session({"task": "push", "seed": seed, "deadline_s": 2.0})).session_id
        for q in range(steps):
            await svc.step(sid, observation(q))
        await svc.end_session(sid, "unknown")

    run(session(11, 3))
    run(session(11, 2))
    run(session(12, 1))
    a, b, c = pol.seeds[:3], pol.seeds[3:5], pol.seeds[5:]
    assert all(isinstance(x, int) for x in pol.seeds) and len(set(a)) == 3  # distinct per step
    assert b == a[:2]  # same session seed and seq: same policy seed (reproducible sessions)
    assert c[0] != a[0]


def test_step_options_carry_the_servers_steering_settings():
    s = settings()
    s = s.model_copy(
        update={
            "steering": s.steering.model_copy(
                update={"shed": False, "gripper_weight": 0.25, "pace": True, "pace_window": 3}
            )
        }
    )
    svc = service(s=s)
    so = svc.step_options(svc.resolve_options({"task": "push"}), 1.5, seq=0)
    assert so.shed is False and so.gripper_weight == 0.25 and so.deadline_s == 1.5
    assert so.pace is True and so.pace_window == 3
    assert service().step_options(svc.resolve_options({"task": "push"}), 1.5).shed is True  # the default


def test_issue_19_options_are_session_options_with_the_servers_defaults():
    s = settings()
    s = s.model_copy(
        update={"steering": s.steering.model_copy(update={"skip_spread": 0.2, "seam": "tiebreak"})}
    )
    svc = service(s=s)
    o = svc.resolve_options({"task": "push"})
    assert (o.skip_spread, o.switch_delta, o.anytime, o.seam, o.seam_weight) == (
        0.2,
        0.0,
        False,
        "tiebreak",
        1.0,
    )
    o = svc.resolve_options(
        {"skip_spread": 0, "switch_delta": 0.1, "anytime": True, "seam": "weight", "seam_weight": 2}
    )
    assert (o.skip_spread, o.switch_delta, o.anytime, o.seam, o.seam_weight) == (
        0.0,
        0.1,
        True,
        "weight",
        2.0,
    )
    so = svc.step_options(o, 1.0, seq=0)
    assert (so.skip_spread, so.switch_delta, so.anytime, so.seam, so.seam_weight) == (
        0.0,
        0.1,
        True,
        "weight",
        2.0,
    )
    for bad, field in [
        ({"skip_spread": -1.0}, "options.skip_spread"),
        ({"skip_spread": math.inf}, "options.skip_spread"),
        ({"switch_delta": 0.6}, "options.switch_delta"),
        ({"anytime": 1}, "options.anytime"),
        ({"skip_carry": "yes"}, "options.skip_carry"),
        ({"trigger_k": -1}, "options.trigger_k"),
        ({"trigger_k": 1.5}, "options.trigger_k"),
        ({"skip_budget": -1}, "options.skip_budget"),
        ({"skip_budget": 2.0}, "options.skip_budget"),
        ({"skip_budget": True}, "options.skip_budget"),
        ({"seam": "smooth"}, "options.seam"),
        ({"seam_weight": "a"}, "options.seam_weight"),
    ]:
        with pytest.raises(InvalidArgument) as e:
            svc.resolve_options(bad)
        assert e.value.field == field


def test_a_sessions_trigger_threshold_defaults_to_its_tasks_then_the_servers():
    s = settings()
    st = s.steering.model_copy(update={"skip_spread": 0.2, "skip_spread_tasks": {"push": 3.5, "hammer": 0.0}})
    svc = service(s=s.model_copy(update={"steering": st}))
    assert svc.resolve_options({"task": "push"}).skip_spread == 3.5
    assert svc.resolve_options({"task": "hammer"}).skip_spread == 0.0  # listed: never skips
    assert svc.resolve_options({"task": "reach"}).skip_spread == 0.2  # not listed: the server's
    assert svc.resolve_options({"task": "push", "skip_spread": 1.0}).skip_spread == 1.0  # the session's own
    for bad in ({"push": -1.0}, {"push": math.nan}):
        with pytest.raises(ValueError, match="skip_spread_tasks"):
            SteeringSettings.model_validate({"skip_spread_tasks": bad})


def test_seam_aware_sessions_measure_each_step_against_the_previous_chunks_tail():
    async def main():
        svc = service()
        sid = (await svc.open_session({"task": "push", "seam": "tiebreak"}, "robot")).session_id
        first = await svc.step(sid, observation(0))
        assert first.result.seam_distances is None  # no previous chunk yet
        second = await svc.step(sid, observation(1))
        tail = first.result.actions[first.result.execute_steps :]
        expect = np.sqrt(
            np.mean(((second.result.candidates[:, : len(tail)] - tail) * [1, 1, 1, 0.5]) ** 2, axis=(1, 2))
        )
        np.testing.assert_allclose(second.result.seam_distances, expect, rtol=1e-5)
        skipped = await svc.step(sid, observation(5))  # observations 2-4 never came: the timeline is unknown
        assert skipped.result.seam_distances is None
        plain = (await svc.open_session({"task": "push"}, "robot")).session_id
        await svc.step(plain, observation(0))
        assert (await svc.step(plain, observation(1))).result.seam_distances is None  # seam off

    run(main())


def test_carrying_sessions_keep_the_previous_tail_for_their_skipped_steps():
    async def main():
        svc = service()
        opts = {"task": "push", "skip_spread": 1e9, "skip_carry": True}
        sid = (await svc.open_session(opts, "robot")).session_id
        first = await svc.step(sid, observation(0))
        assert first.result.selection == "skipped" and first.result.chosen_index == 0  # no tail yet
        second = await svc.step(sid, observation(1))
        tail = first.result.actions[first.result.execute_steps :]
        d = np.mean(((second.result.candidates[:, : len(tail)] - tail) * [1, 1, 1, 0.5]) ** 2, axis=(1, 2))
        assert second.result.selection == "skipped" and second.result.chosen_index == int(np.argmin(d))
        assert svc.resolve_options({"task": "push"}).skip_carry is False  # off unless asked

    run(main())


def test_a_sessions_skip_budget_caps_its_flagged_steps_counted_in_its_record():
    async def main():
        svc = service()
        assert svc.resolve_options({"task": "push"}).skip_budget == 0  # no limit unless asked
        opts = {"task": "push", "skip_spread": 1e9, "skip_budget": 2}
        sid = (await svc.open_session(opts, "robot")).session_id
        got = [(await svc.step(sid, observation(i))).result.selection for i in range(4)]
        assert got == ["skipped", "skipped", "", ""]  # the third step on: the full tournament
        ended = await svc.end_session(sid)
        assert (ended.steps, ended.flagged) == (4, 2)
        # without a budget every step is flagged, and the record counts each one
        sid = (await svc.open_session({"task": "push", "skip_spread": 1e9}, "robot")).session_id
        for i in range(3):
            assert (await svc.step(sid, observation(i))).record.flagged == i + 1

    run(main())


def test_trigger_k_is_a_session_option_capped_at_k():
    svc = service()
    assert svc.resolve_options({"task": "push"}).trigger_k == 0  # off unless asked
    assert svc.resolve_options({"num_candidates": 3, "trigger_k": 2}).trigger_k == 2
    assert svc.resolve_options({"num_candidates": 3, "trigger_k": 9}).trigger_k == 3  # a full tournament


def test_gripper_dims_past_the_policys_action_layout_fail_start_up():
    # The fakes' policy has action_dim 4: steering.gripper_dims [3] fits, [5] would fail every step.
    run(service().start())
    s = settings()
    s = s.model_copy(update={"steering": s.steering.model_copy(update={"gripper_dims": (5,)})})
    with pytest.raises(
        ValueError, match=r"steering\.gripper_dims: \[5\] out of range for the policy's action_dim 4"
    ):
        run(service(s=s).start())


def test_a_learned_trigger_needs_the_servers_model_and_its_steps_carry_it(tmp_path):
    from services.orchestrator.trigger import TriggerModel

    with pytest.raises(InvalidArgument) as e:
        service().resolve_options({"task": "push", "skip_score": 0.1})
    assert e.value.field == "options.skip_score" and "steering.skip_model" in str(e.value)
    path = tmp_path / "trigger.json"
    m = TriggerModel((0.0,) * 4, (1.0,) * 4, (0.0, 0.0, 0.0, -1.0), 0.0, 0.2, {})
    path.write_text(json.dumps(m.to_dict()))
    s = settings()
    svc = service(
        s=s.model_copy(update={"steering": s.steering.model_copy(update={"skip_model": str(path)})})
    )
    o = svc.resolve_options({"task": "push", "skip_score": 0.1})
    so = svc.step_options(o, 1.0, seq=3)
    assert o.skip_score == 0.1 and so.skip_score == 0.1 and so.trigger == m
    assert svc.resolve_options({"task": "push"}).skip_score == 0.0  # off unless asked (or set server-wide)
    with pytest.raises(InvalidArgument) as e:
        svc.resolve_options({"skip_score": 1.5})
    assert e.value.field == "options.skip_score"
