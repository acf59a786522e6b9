"""The asyncio robot client against the real orchestrator: a session over unary steps and a stream, and
an UNAVAILABLE retried until the call's deadline, then reported (as the blocking client does)."""

from __future__ import annotations

import asyncio
import time

import grpc
import pytest

from services.orchestrator.aio_client import AsyncRobotClient
from tests.unit.orchestrator.fakes import observation

pytestmark = pytest.mark.integration


def test_session_over_steps_and_a_stream(loop_thread):
    srv = loop_thread.start()

    async def robot():
        async with AsyncRobotClient(f"127.0.0.1:{srv.port}") as c:
            info = await c.open_session(task="push-v3", num_samples=12, num_candidates=3)
            chunks = [await c.step(observation(i), timeout=5) for i in range(2)]
            async with c.stream() as s:
                await s.send(observation(2))
                streamed = await s.recv(timeout=5)
            return info, chunks, streamed, await c.end_session("success")

    info, chunks, streamed, totals = asyncio.run(robot())
    assert (info.action_horizon, info.action_dim) == (8, 4)
    assert [ch.seq for ch in chunks] == [0, 1] and all(ch.actions.shape == (8, 4) for ch in chunks)
    assert streamed is not None and streamed.seq == 2 and not streamed.fallback
    assert totals == {"steps": 3, "fallbacks": 0, "dropped_observations": 0, "flagged": 0}


def test_unavailable_is_retried_until_the_deadline_then_reported():
    async def robot():
        async with AsyncRobotClient("127.0.0.1:1") as c:  # nothing listens there
            t0 = time.monotonic()
            with pytest.raises(grpc.aio.AioRpcError) as err:
                await c.open_session(task="push-v3", timeout=0.8)
            return err.value.code(), time.monotonic() - t0

    code, took = asyncio.run(robot())
    assert code == grpc.StatusCode.UNAVAILABLE and 0.6 < took < 2.0  # retried to the last useful attempt
