"""The orchestrator over real gRPC on loopback, driven by the thin robot client (fake instant models)."""

from __future__ import annotations

import concurrent.futures
import time

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from services.common import codec
from services.common.pb.robocritic.v1 import steering_pb2, tensor_pb2
from services.episodes.store import EpisodeStore
from services.orchestrator.client import RobotClient
from tests.unit.orchestrator.fakes import AsyncScalarPolicy, ScalarPolicy, ValueCritic, observation, settings

pytestmark = pytest.mark.integration


def client(srv, **kw):
    return RobotClient(f"127.0.0.1:{srv.port}", **kw)


def test_short_episode_over_step_then_stream_is_recorded(loop_thread, tmp_path):
    srv = loop_thread.start(settings(record_dir=str(tmp_path)))
    with client(srv) as c:
        info = c.open_session(task="push-v3", num_samples=12, num_candidates=3, seed=5)
        assert info.options["num_candidates"] == 3 and info.options["seed"] == 5
        assert (info.action_horizon, info.action_dim, info.cameras) == (
            8,
            4,
            ("corner",),
        )  # the models' metadata
        assert info.limits.payload.max_image_pixels > 0 and info.limits.max_num_samples == 256
        for seq in range(3):
            ch = c.step(observation(seq), timeout=5)
            assert ch.seq == seq and ch.actions.shape == (8, 4) and ch.actions.dtype == np.float32
            assert not ch.fallback and 0 <= ch.chosen_index < 3 and len(ch.candidate_indices) == 3
            assert ch.pairwise.shape == (3, 3) and sum(ch.votes) == 3
            assert ch.timings_ms["total"] > 0 and ch.execute_steps == 4
        with c.stream() as s:
            for i in range(3):
                s.send(observation(10 + i))
                ch = s.recv(timeout=5)
                assert ch.seq == 3 + i and ch.dropped_observations == 0
        totals = c.end_session("success")
    assert totals == {"steps": 6, "fallbacks": 0, "dropped_observations": 0, "flagged": 0}
    assert srv.service.recorder.drain(10)
    store = EpisodeStore(tmp_path / "episodes")
    ep = store.load(0)
    assert ep.success and ep.kind == "steered" and ep.length == 6 * 4 and ep.n_frames == 6
    assert ep.meta["outcome"] == "success" and list(ep.extras["seq"]) == list(range(6))


def test_a_skip_budget_over_grpc_flags_that_many_steps_then_steers(loop_thread):
    srv = loop_thread.start()
    with client(srv) as c:
        info = c.open_session(
            task="push-v3", num_samples=12, num_candidates=3, skip_spread=1e9, skip_budget=2
        )
        assert info.options["skip_budget"] == 2
        got = [c.step(observation(seq), timeout=5).selection for seq in range(2)]
        with c.stream() as s:  # the count is the session's, whichever call path steps it
            s.send(observation(2))
            got.append(s.recv(timeout=5).selection)
        assert got == ["skipped", "skipped", ""]
        assert c.end_session("success") == {
            "steps": 3,
            "fallbacks": 0,
            "dropped_observations": 0,
            "flagged": 2,
        }


def test_stream_plans_on_the_newest_observation_and_counts_the_dropped(loop_thread):
    srv = loop_thread.start(policy=AsyncScalarPolicy(delay=0.4))
    with client(srv) as c:
        c.open_session(task="push-v3")
        with c.stream() as s:
            s.send(observation(0))
            time.sleep(0.15)  # planning of seq 0 has begun
            for i in range(1, 5):
                s.send(observation(i))
            s.done_sending()
            got = []
            while (ch := s.recv(timeout=5)) is not None:
                got.append((ch.seq, ch.dropped_observations))
        assert got == [(0, 0), (4, 3)]
        assert c.end_session()["dropped_observations"] == 3


def test_bad_inputs_are_invalid_argument_naming_the_field(loop_thread, raw_stub):
    srv = loop_thread.start()
    stub = raw_stub(srv.port)
    sid = stub.OpenSession(steering_pb2.OpenSessionRequest(), timeout=5).session_id
    good = codec.observation_to_proto(observation(0))
    good.session_id = sid

    def send(mutate):
        msg = type(good)()
        msg.CopyFrom(good)
        mutate(msg)
        with pytest.raises(grpc.RpcError) as e:
            stub.Step(msg, timeout=5)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, e.value.details()
        assert "Traceback" not in e.value.details()
        return e.value.details()

    nan = np.zeros((2, 39), np.float32)
    nan[1, 3] = np.nan
    assert send(
        lambda m: m.state.CopyFrom(
            tensor_pb2.Tensor(dtype=tensor_pb2.DTYPE_FLOAT32, shape=[2, 39], data=nan.tobytes())
        )
    ).startswith("observation.state.data")
    assert send(lambda m: m.state.CopyFrom(codec.tensor_to_proto(np.zeros((2, 39), np.int32)))).startswith(
        "observation.state.dtype"
    )
    huge = tensor_pb2.Image(encoding=tensor_pb2.IMAGE_ENCODING_PNG, width=5000, height=5000, data=b"\x89PNG")
    assert send(lambda m: m.images["corner"].CopyFrom(huge)).startswith('observation.images["corner"]')
    assert send(lambda m: setattr(m, "task", "")).startswith("observation.task")
    assert send(lambda m: setattr(m, "session_id", "")).startswith("observation.session_id")
    with pytest.raises(grpc.RpcError) as e:
        stub.OpenSession(
            steering_pb2.OpenSessionRequest(
                options=steering_pb2.SessionOptions(num_samples=4, num_candidates=8)
            ),
            timeout=5,
        )
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and e.value.details().startswith(
        "options.num_candidates"
    )
    with pytest.raises(grpc.RpcError) as e:  # a stream is aborted by its first bad observation
        bad = type(good)()
        bad.CopyFrom(good)
        bad.task = ""
        list(stub.Session(iter([bad]), timeout=5))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "observation.task" in e.value.details()


def test_unknown_session_is_not_found(loop_thread):
    srv = loop_thread.start()
    with client(srv) as c:
        c.resume("no-such-session")
        for call in (lambda: c.step(observation(0), timeout=5), lambda: c.end_session("failure", timeout=5)):
            with pytest.raises(grpc.RpcError) as e:
                call()
            assert e.value.code() == grpc.StatusCode.NOT_FOUND


def test_limits_are_resource_exhausted(loop_thread):
    s = settings(max_sessions=2, max_message_bytes=256 * 1024, max_concurrent_steps=1, max_queued_steps=0)
    srv = loop_thread.start(s, policy=AsyncScalarPolicy(delay=0.5))
    c1, c2, c3 = client(srv), client(srv), client(srv)
    c1.open_session(task="t")
    c2.open_session(task="t")
    with pytest.raises(grpc.RpcError) as e:
        c3.open_session(task="t")
    assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "max_sessions=2" in e.value.details()
    # Concurrency: one step plans, the next is refused at once (no queue configured).
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        first = pool.submit(c1.step, observation(0), 5)
        time.sleep(0.15)
        t = time.monotonic()
        with pytest.raises(grpc.RpcError) as e:
            c2.step(observation(0), timeout=5)
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and time.monotonic() - t < 0.3
        assert first.result().seq == 0
    # A message over max_message_bytes is refused by gRPC itself.
    big = observation(1, size=400)  # 400x400 RAW = 480 kB > 256 kB
    c1.image_encoding = "raw"
    with pytest.raises(grpc.RpcError) as e:
        c1.step(big, timeout=5)
    assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    for c in (c1, c2, c3):
        c.close()


def test_slow_critic_falls_back_within_the_deadline_and_dead_policy_is_unavailable(loop_thread):
    srv = loop_thread.start(critic=ValueCritic(delay=5.0))
    with client(srv) as c:
        c.open_session(task="t", deadline_s=0.3)
        t = time.monotonic()
        ch = c.step(observation(0), timeout=2)
        assert time.monotonic() - t < 0.3 + 0.15
        assert ch.fallback and ch.fallback_reason == "critic_deadline" and ch.chosen_index == -1
        assert "critic" in ch.fallback_detail and ch.actions.shape == (8, 4)
        # The caller's own deadline caps the session's: a 0.6 s call on a 10 s session still gets a chunk.
        c.open_session(task="t", deadline_s=10.0)
        t = time.monotonic()
        ch = c.step(observation(0), timeout=0.6)
        assert ch.fallback and time.monotonic() - t < 0.6
        # Steering off: the base policy's sample, not a fallback.
        c.open_session(task="t", steering=False)
        ch = c.step(observation(0), timeout=2)
        assert not ch.fallback and ch.chosen_index == -1
    dead = loop_thread.start(policy=ScalarPolicy(fail=True))
    with client(dead) as c:
        c.open_session(task="t")
        t = time.monotonic()
        with pytest.raises(grpc.RpcError) as e:
            c.step(observation(0), timeout=0.5)  # UNAVAILABLE is retried with backoff until the deadline
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE and "policy failed" in e.value.details()
        assert time.monotonic() - t < 1.0
    slow = loop_thread.start(policy=AsyncScalarPolicy(delay=1.0))
    with client(slow) as c:
        c.open_session(task="t", deadline_s=0.2)
        with pytest.raises(grpc.RpcError) as e:
            c.step(observation(0), timeout=3)
        assert e.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED and "policy" in e.value.details()


def test_health_serving_then_not_serving_while_draining(loop_thread):
    srv = loop_thread.start(policy=AsyncScalarPolicy(delay=0.6))
    ch = grpc.insecure_channel(f"127.0.0.1:{srv.port}")
    health = health_pb2_grpc.HealthStub(ch)

    def status(service=""):
        return health.Check(health_pb2.HealthCheckRequest(service=service), timeout=2).status

    assert status() == status("robocritic.v1.SteeringService") == health_pb2.HealthCheckResponse.SERVING
    with client(srv) as c, client(srv) as late, concurrent.futures.ThreadPoolExecutor(1) as pool:
        c.open_session(task="t")
        late.open_session(task="t")
        inflight = pool.submit(c.step, observation(0), 5)
        time.sleep(0.2)
        draining = loop_thread.submit(srv.drain(5.0))
        time.sleep(0.1)
        assert status() == health_pb2.HealthCheckResponse.NOT_SERVING
        with pytest.raises(grpc.RpcError) as e:
            late.step(observation(0), timeout=0.2)
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE and "draining" in e.value.details()
        assert inflight.result(timeout=5).seq == 0  # the in-flight step finished
        draining.result(timeout=10)
    ch.close()


class _SnapshotWorldModel:
    """Declares what the simulator world model reads: the snapshot in extras, no camera."""

    def metadata(self):
        from services.common.capabilities import ModelMetadata
        from services.common.obs_fields import ObservationFields

        return ModelMetadata(
            cameras=("corner",),
            image_size=4,
            observation_fields=ObservationFields(images=False, extras=("sim_state",)),
        )

    def predict(self, obs, cands):
        return np.zeros((len(cands), 4, 4, 3), np.uint8)


def test_open_session_refuses_a_robot_that_will_not_send_what_the_models_read(loop_thread):
    srv = loop_thread.start(worldmodel=_SnapshotWorldModel())
    with client(srv) as c:
        t0 = time.perf_counter()
        with pytest.raises(grpc.RpcError) as e:
            c.open_session(task="push-v3", sends={"cameras": ["corner"], "extras": []}, timeout=5)
        assert e.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        assert "sends.extras" in e.value.details() and "sim_state" in e.value.details()
        assert time.perf_counter() - t0 < 2.0  # refused at once, not retried like UNAVAILABLE
        info = c.open_session(task="push-v3", sends={"cameras": [], "extras": ["sim_state"]}, timeout=5)
        assert list(info.inputs.extras) == ["sim_state"] and info.inputs.control_hz > 0
        assert "png" in info.inputs.image_encodings
        c.end_session()
        info = c.open_session(task="push-v3", timeout=5)  # an undeclared robot is not checked
        assert info.session_id
