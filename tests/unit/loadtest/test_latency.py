"""The latency-model backends: shapes, batching, FIFO GPU slots, cancellation, utilisation accounting.
Time scale 0.002-0.01: every test sleeps a few tens of ms and burns no CPU."""

from __future__ import annotations

import asyncio
import json
import time

import numpy as np
import pytest

from services.common.types import Observation
from services.loadtest import latency
from services.loadtest.costmodel import CostModel

OBS = Observation(task="t", state=np.zeros(4, np.float32))


def _cm(**kw) -> CostModel:
    return CostModel(time_scale=0.002, **kw)  # a 25 s video sleeps 50 ms


@pytest.mark.asyncio
async def test_slot_pool_is_fifo_and_counts_busy_time():
    pool = latency.SlotPool(2)
    order = []

    async def job(name, n, hold):
        await pool.acquire(n)
        order.append(name)
        await asyncio.sleep(hold)
        pool.release(n)

    t0 = time.monotonic()
    await asyncio.gather(job("a", 1, 0.05), job("b", 2, 0.02), job("c", 1, 0.0))
    # b needs both slots: c (which would fit beside a) must not overtake it
    assert order == ["a", "b", "c"]
    assert pool.free == 2
    busy = pool.busy_slot_seconds()
    assert 0.05 + 2 * 0.02 - 0.005 <= busy <= (time.monotonic() - t0) * 2
    with pytest.raises(ValueError, match="cannot take 3 of 2 slots"):
        await pool.acquire(3)


@pytest.mark.asyncio
async def test_cancelled_waiter_leaves_the_queue_and_wakes_the_next():
    pool = latency.SlotPool(1)
    await pool.acquire(1)
    waiter = asyncio.ensure_future(pool.acquire(1))
    await asyncio.sleep(0)
    assert pool.queued == 1
    waiter.cancel()
    with pytest.raises(asyncio.CancelledError):
        await waiter
    assert pool.queued == 0
    pool.release(1)
    assert pool.free == 1


@pytest.mark.asyncio
async def test_world_model_places_videos_in_waves_and_reports_stats(tmp_path):
    stats = tmp_path / "s.json"
    wm = latency.LatencyWorldModel(_cm(stats_file=str(stats)))
    cands = np.zeros((5, 32, 4), np.float32)
    t0 = time.monotonic()
    a, b = await asyncio.gather(wm.predict(OBS, cands), wm.predict(OBS, cands))
    took = time.monotonic() - t0
    assert a.shape == (5, 32, 32, 3) and a.dtype == np.uint8 and list(a[:, 0, 0, 0]) == [0, 1, 2, 3, 4]
    # 10 videos on 8 slots: two waves of 50 ms
    assert 0.095 <= took < 0.3
    s = wm.stats()
    assert (s["videos"], s["steps"], s["free"]) == (10, 2, 8)
    assert s["busy_slot_s"] == pytest.approx(10 * 0.05, rel=0.3)
    await asyncio.sleep(0.15)
    assert json.loads(stats.read_text())["videos"] == 10
    with pytest.raises(ValueError, match="candidates must be"):
        await wm.predict(OBS, np.zeros((5, 4)))


@pytest.mark.asyncio
async def test_a_cancelled_step_frees_its_slots_at_once():
    wm = latency.LatencyWorldModel(_cm(gpus=2))
    step = asyncio.ensure_future(wm.predict(OBS, np.zeros((5, 8, 4), np.float32)))
    await asyncio.sleep(0.01)
    assert wm.pool.free == 0 and wm.pool.queued == 3
    step.cancel()
    with pytest.raises(asyncio.CancelledError):
        await step
    await asyncio.sleep(0)
    assert wm.pool.free == 2 and wm.pool.queued == 0 and wm.cancelled == 2


@pytest.mark.asyncio
async def test_policy_and_critic_batch_concurrent_requests():
    cm = _cm(batch_wait_s=5.0, policy_max_batch=4)  # wait 10 ms for a batch to fill
    pol = latency.LatencyPolicy(cm)
    outs = await asyncio.gather(*(pol.sample(OBS, n) for n in (100, 100, 3, 100, 7)))
    assert [o.shape for o in outs] == [(100, 32, 4)] * 2 + [(3, 32, 4), (100, 32, 4), (7, 32, 4)]
    assert all(o.dtype == np.float32 for o in outs)
    assert pol.stats()["batches"] == 2 and pol.stats()["requests"] == 5  # max batch 4: 4 + 1
    with pytest.raises(ValueError, match="n must be a positive integer"):
        await pol.sample(OBS, 0)
    crit = latency.LatencyCritic(cm)
    frames = np.zeros((5, 8, 8, 3), np.uint8)
    i, j = np.triu_indices(5, 1)
    t0 = time.monotonic()
    probs = await asyncio.gather(*(crit.compare_set("t", frames, i, j) for _ in range(3)))
    assert time.monotonic() - t0 < 0.01 * 3 + (1.0 + 2 * 0.25) * 0.002 + 0.05
    assert all(p.shape == (10,) and np.all((p >= 0) & (p <= 1)) for p in probs)
    assert crit.stats() == {"batches": 1, "requests": 3, "mean_batch": 3.0}
    assert (await crit.compare("t", frames[:2], frames[2:4])).shape == (2,)
    with pytest.raises(ValueError, match="index vectors into 5 frames"):
        await crit.compare_set("t", frames, np.array([0, 5]), np.array([1, 2]))


def test_register_makes_latency_a_backend_of_every_factory(tmp_path):
    from services.common.settings import load_settings
    from services.critic.factory import make_critic
    from services.policy.factory import make_policy
    from services.worldmodel.factory import make_worldmodel

    latency.register()
    path = _cm(gpus=3).write(tmp_path / "c.json")
    s = load_settings(environ={}, overrides={"worldmodel": {"backend": "latency", "path": str(path)}})
    assert make_worldmodel(s.worldmodel).pool.slots == 3
    assert isinstance(make_policy("latency", str(path)), latency.LatencyPolicy)
    assert isinstance(make_critic("latency", str(path)), latency.LatencyCritic)


@pytest.mark.asyncio
async def test_a_step_that_cannot_finish_in_time_is_refused_at_once_and_takes_no_slot():
    from services.common.deadlines import WouldMissDeadline

    cm = _cm(gpus=2)  # a video sleeps 50 ms; 5 videos on 2 slots take 3 waves = 150 ms
    wm = latency.LatencyWorldModel(cm)
    assert wm.projected_s(5) == pytest.approx(0.15, abs=0.005)
    first = asyncio.ensure_future(wm.predict(OBS, np.zeros((5, 8, 4), np.float32), deadline_s=1.0))
    await asyncio.sleep(0.01)
    # Behind the first step's 5 videos, 2 more end after 4 waves in all (~190 ms from now).
    assert 0.17 < wm.projected_s(2) < 0.2
    t0 = time.monotonic()
    with pytest.raises(WouldMissDeadline, match="model s left"):
        await wm.predict(OBS, np.zeros((2, 8, 4), np.float32), deadline_s=0.1)
    assert time.monotonic() - t0 < 0.01 and wm.refused == 1
    assert wm.pool.queued == 3  # only the first step's videos: the refused one queued nothing
    frames = await wm.predict(OBS, np.zeros((2, 8, 4), np.float32), deadline_s=0.5)  # fits: runs
    assert frames.shape[0] == 2 and (await first).shape[0] == 5
    assert latency.LatencyWorldModel(cm, shed=False).projected_s(5) > 0  # the projection works unshedding too
    unshed = latency.LatencyWorldModel(cm, shed=False)
    assert (await unshed.predict(OBS, np.zeros((5, 8, 4), np.float32), deadline_s=0.001)).shape[0] == 5


def test_the_production_factories_do_not_name_the_latency_backends():
    import subprocess
    import sys

    code = (
        "from services.critic.factory import available_backends as c\n"
        "from services.policy.factory import available_backends as p\n"
        "from services.worldmodel.factory import available_backends as w\n"
        "print('latency' in c() + p() + w())"
    )
    assert (
        subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True
        ).stdout.strip()
        == "False"
    )


@pytest.mark.asyncio
async def test_per_candidate_videos_arrive_one_by_one_and_the_late_ones_are_refused_without_a_slot():
    from services.common.capabilities import WorldModelCapabilities
    from services.common.deadlines import WouldMissDeadline
    from services.orchestrator.anytime import arrivals

    wm = latency.LatencyWorldModel(CostModel(time_scale=0.008, gpus=2))  # 200 ms videos on 2 slots
    assert WorldModelCapabilities.of(wm).incremental
    parts = wm.predict_each(OBS, np.zeros((5, 8, 4), np.float32), deadline_s=0.5)  # two waves fit, not three
    got, errors = await arrivals(parts, 1.0)
    assert sorted(got) == [0, 1, 2, 3] and list(errors) == [4] and isinstance(errors[4], WouldMissDeadline)
    assert [int(got[i][0, 0, 0, 0]) for i in range(4)] == [0, 1, 2, 3] and wm.videos == 4
    assert wm.join([got[0], got[3]]).shape == (2, 32, 32, 3)
    # cut off after the first wave: the second wave is cancelled and frees its slots
    got, errors = await arrivals(wm.predict_each(OBS, np.zeros((4, 8, 4), np.float32)), 0.3)
    assert sorted(got) == [0, 1] and not errors and wm.pool.free == 2 and wm.cancelled == 2


@pytest.mark.asyncio
async def test_policy_and_critic_keep_their_batch_histograms_beside_the_stats_file(tmp_path):
    from services.loadtest.robots import PointResult, StepSample, _read_batches

    stats = str(tmp_path / "wm.json")
    cm = _cm(batch_wait_s=0.0, stats_file=stats)
    pol, crit = latency.LatencyPolicy(cm), latency.LatencyCritic(cm)
    assert _read_batches(stats) == {"policy": {}, "critic": {}}
    await pol.sample_many([OBS] * 3, 4)
    await pol.sample(OBS, 4)
    frames = np.zeros((3, 8, 8, 3), np.uint8)
    i, j = np.triu_indices(3, 1)
    await crit.compare_sets(["t", "t"], [frames] * 2, [i] * 2, [j] * 2)
    assert _read_batches(stats) == {"policy": {"3": 1, "1": 1}, "critic": {"2": 1}}
    pt = PointResult(
        2, 1.0, [StepSample(0.0, 0.1, robot=0)], batches={"policy": {"1": 2, "3": 1}, "critic": {}}
    )
    s = pt.summary(1.0, 25.0, 0.01)
    assert s["batch_sizes"]["policy"] == {"1": 2, "3": 1} and s["mean_policy_batch"] == round(5 / 3, 3)
    assert s["mean_critic_batch"] is None


def test_candidate_spreads_follow_the_given_quantiles_and_survive_a_json_round_trip(tmp_path):
    """The adaptive trigger in the load test: FPS's K = 5 spread of each request's chunks is drawn from the
    cost model's quantiles (else the raw noise's ~9-10, which no threshold skips)."""
    from services.loadtest.costmodel import CostModel, preset
    from services.loadtest.latency import LatencyPolicy
    from services.orchestrator.choice import fps_spread
    from services.orchestrator.selection import dimension_weights, farthest_point_sample

    q = ((0.1, 1.95), (0.25, 2.41), (0.5, 4.2), (0.75, 6.19), (0.9, 7.12))
    cm = CostModel.load(preset("paper-h100").with_(spread_quantiles=q).write(tmp_path / "c.json"))
    assert cm.spread_quantiles == q
    w = dimension_weights(4)

    def spreads(cost, n=300):
        p = LatencyPolicy(cost, seed=1)
        return np.array(
            [fps_spread(c[farthest_point_sample(c, 5, w)], w) for c in (p._chunks(100) for _ in range(n))]
        )

    got = spreads(cm)
    assert abs(np.mean(got < 2.41) - 0.25) < 0.07 and abs(np.median(got) - 4.2) < 0.5
    assert spreads(preset("paper-h100"), 20).min() > 8  # unscaled
    for bad in (((0.5, 1.0), (0.2, 2.0)), ((0.1, -1.0),), ("x",)):
        with pytest.raises(ValueError, match="spread_quantiles"):
            preset("paper-h100").with_(spread_quantiles=bad)


def test_the_predicted_observation_is_the_one_a_robot_sends_unless_it_misses():
    from services.common.capabilities import ObservationPredictor
    from services.loadtest.robots import next_observation
    from services.orchestrator.client import Chunk

    wm = latency.LatencyWorldModel(CostModel())
    assert isinstance(wm, ObservationPredictor)  # what pipelined steering is declared by
    rng = np.random.default_rng(0)
    obs = Observation(
        task="t",
        state=rng.normal(size=(2, 39)).astype(np.float32),
        seq=4,
        images={"c": np.zeros((4, 4, 3), np.uint8)},
    )
    actions = rng.normal(size=(32, 4)).astype(np.float32)
    predicted = wm.predict_observation(obs, actions, 16)
    assert predicted.seq == 5 and predicted.images == {} and predicted.state.shape == (2, 39)
    np.testing.assert_array_equal(predicted.state[0], obs.state[1])  # the history rolled forward
    assert not np.allclose(predicted.state[1], obs.state[1])  # the executed actions moved the state
    assert set(wm.predict_observation(obs, actions, 16, images=True).images) == {"c"}
    chunk = Chunk(seq=4, actions=actions, execute_steps=16, chosen_index=0, fallback=False, fallback_reason="",
                  fallback_detail="", dropped_observations=0, timings_ms={})  # fmt: skip
    hit = next_observation(obs, chunk, rng, miss_rate=0.0)
    np.testing.assert_array_equal(hit.state, predicted.state)
    assert hit.seq == 5 and hit.images is obs.images
    missed = next_observation(obs, chunk, rng, miss_rate=1.0)
    assert np.linalg.norm(missed.state - predicted.state) > 1.0  # beyond any sensible tolerance
    again = next_observation(obs, None, rng, miss_rate=0.0)  # the step failed: same state, next seq
    np.testing.assert_array_equal(again.state, obs.state)
    assert again.seq == 5
    with pytest.raises(ValueError, match="steps"):
        wm.predict_observation(obs, actions, 0)


def test_a_miss_rate_outside_0_1_is_refused():
    with pytest.raises(ValueError, match="spec_miss_rate"):
        CostModel(spec_miss_rate=1.5)
    with pytest.raises(ValueError, match="spec_miss_rate"):
        CostModel(spec_miss_rate=-0.1)
