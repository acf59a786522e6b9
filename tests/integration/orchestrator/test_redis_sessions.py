"""Sessions in a real Redis: atomic counters and limits across replicas, expiry, and an orchestrator
restart in the middle of a session (a new server object on a new port, and the same port: the client
reconnects with backoff)."""

from __future__ import annotations

import asyncio
import secrets
import signal
import threading
import time

import pytest

from services.episodes.store import EpisodeStore
from services.orchestrator.client import RobotClient
from services.orchestrator.sessions import (
    RedisSessionStore,
    SessionLimitReached,
    SessionOptions,
    SessionRecord,
    StaleStep,
)
from tests.integration.orchestrator.processes import free_port, spawn_fake
from tests.unit.orchestrator.fakes import observation, settings

pytestmark = pytest.mark.integration


def rec(sid):
    return SessionRecord(
        session_id=sid, options=SessionOptions(task="t", seed=4), client_name="c", created=time.time()
    )


def test_store_semantics_across_two_replicas(redis_url):
    async def main():
        prefix = "test-" + secrets.token_hex(4)
        a = RedisSessionStore(redis_url, idle_timeout_s=30, prefix=prefix)
        b = RedisSessionStore(redis_url, idle_timeout_s=30, prefix=prefix)
        await asyncio.gather(*[(a if i % 2 else b).create(rec(f"s{i}"), max_sessions=3) for i in range(3)])
        with pytest.raises(SessionLimitReached):
            await b.create(rec("s9"), max_sessions=3)
        assert await a.count() == 3
        # 40 concurrent step updates (retries of one seq) from two replicas: none lost.
        await asyncio.gather(
            *[
                (a if i % 2 else b).record_step("s0", seq=39, fallback=i < 10, dropped=2, flagged=i % 4 == 0)
                for i in range(40)
            ]
        )
        got = await b.get("s0")
        assert (got.steps, got.fallbacks, got.dropped, got.last_seq, got.flagged) == (40, 10, 80, 39, 10)
        with pytest.raises(StaleStep):  # an older seq is refused atomically, counting nothing
            await a.record_step("s0", seq=38, fallback=True, dropped=1)
        assert (await b.get("s0")).steps == 40
        assert got.options == SessionOptions(task="t", seed=4) and got.client_name == "c"
        ended = await a.end("s0")
        assert ended.steps == 40 and await b.get("s0") is None and await b.end("s0") is None
        assert await a.record_step("s0", seq=41, fallback=False, dropped=0) is None
        assert await a.count() == 2
        for s in (a, b):
            await s.close()

    asyncio.run(main())


def test_idle_sessions_expire(redis_url):
    async def main():
        store = RedisSessionStore(redis_url, idle_timeout_s=0.3, prefix="test-" + secrets.token_hex(4))
        await store.create(rec("x"), max_sessions=1)
        await asyncio.sleep(0.2)
        assert await store.record_step("x", seq=0, fallback=False, dropped=0) is not None  # refreshes
        await asyncio.sleep(0.2)
        assert await store.get("x") is not None
        await asyncio.sleep(0.35)
        assert await store.get("x") is None
        await store.create(rec("y"), max_sessions=1)  # the expired one no longer counts
        await store.close()

    asyncio.run(main())


def test_orchestrator_restart_mid_session_continues_it(loop_thread, redis_url, tmp_path):
    s = settings(session_store="redis", redis_url=redis_url, record_dir=str(tmp_path))
    first = loop_thread.start(s)
    with RobotClient(f"127.0.0.1:{first.port}") as c:
        sid = c.open_session(task="push-v3", num_candidates=3).session_id
        for seq in range(2):
            c.step(observation(seq), timeout=5)
    loop_thread.stop(first, grace=1.0)

    # (a) a new server object (a new replica) on another port continues the session.
    second = loop_thread.start(s)
    with RobotClient(f"127.0.0.1:{second.port}") as c:
        c.resume(sid, next_seq=2)
        ch = c.step(observation(2), timeout=5)
        assert ch.seq == 2 and len(ch.candidate_indices) == 3  # the session's own options survived
        port = second.port
        loop_thread.stop(second, grace=1.0)
        # (b) the same port comes back while the client is retrying: UNAVAILABLE -> backoff -> success.
        third = None

        def restart():
            nonlocal third
            time.sleep(0.3)
            orch = s.orchestrator.model_copy(update={"grpc_port": port})
            third = loop_thread.start(s.model_copy(update={"orchestrator": orch}))

        t = threading.Thread(target=restart)
        t.start()
        t0 = time.monotonic()
        ch = c.step(observation(3), timeout=10)
        t.join()
        assert ch.seq == 3 and time.monotonic() - t0 < 5
        totals = c.end_session("failure")
    assert totals["steps"] == 4
    assert third.service.recorder.drain(10)
    ep = EpisodeStore(tmp_path / "episodes").load(0)  # one episode from the buffers of three servers
    assert ep.meta["outcome"] == "failure" and list(ep.extras["seq"]) == [0, 1, 2, 3] and not ep.success


def _spawn(port, redis_url, record_dir):
    return spawn_fake("--redis-url", redis_url, "--record-dir", str(record_dir), port=port)[0]


def test_sigterm_drains_and_a_new_process_continues_the_session(redis_url, tmp_path):
    port = free_port()
    proc = _spawn(port, redis_url, tmp_path)
    try:
        with RobotClient(f"127.0.0.1:{port}") as c:
            sid = c.open_session(task="push-v3").session_id
            c.step(observation(0), timeout=5)
            proc.send_signal(signal.SIGTERM)
            out, _ = proc.communicate(timeout=15)
            assert proc.returncode == 0, out
            assert "draining" in out and "drained" in out and "Traceback" not in out
            proc = _spawn(port, redis_url, tmp_path)
            c.resume(sid, next_seq=1)
            assert c.step(observation(1), timeout=5).seq == 1
            assert c.end_session("success")["steps"] == 2
        proc.send_signal(signal.SIGTERM)  # the drain flushes the recorder: the episode is on disk after exit
        proc.communicate(timeout=15)
        assert proc.returncode == 0
        ep = EpisodeStore(tmp_path / "episodes").load(0)
        assert ep.success and ep.meta["session_id"] == sid and list(ep.extras["seq"]) == [0, 1]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
