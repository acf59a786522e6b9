import asyncio

import pytest

from services.orchestrator.sessions import (
    MemorySessionStore,
    SessionLimitReached,
    SessionOptions,
    SessionRecord,
    make_session_store,
)
from tests.unit.orchestrator.fakes import settings


class Clock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


def rec(sid, **kw):
    return SessionRecord(session_id=sid, options=SessionOptions(task="push", num_samples=8, seed=3), **kw)


def test_record_round_trips_through_flat_string_fields():
    r = rec("abc", client_name="franka", created=1.5, steps=3, fallbacks=1, dropped=2, last_seq=7, flagged=2)
    fields = r.to_fields()
    assert all(isinstance(v, str) for v in fields.values())
    assert SessionRecord.from_fields("abc", fields) == r
    # A newer replica's extra option is ignored, not fatal.
    assert SessionOptions.from_dict({**r.options.to_dict(), "future_knob": 1}) == r.options


def test_memory_store_counts_limits_and_ends_atomically():
    async def main():
        store = MemorySessionStore(idle_timeout_s=10)
        await store.create(rec("a"), max_sessions=2)
        await store.create(rec("b"), max_sessions=2)
        with pytest.raises(SessionLimitReached):
            await store.create(rec("c"), max_sessions=2)
        await asyncio.gather(
            *[
                store.record_step("a", seq=i, fallback=i % 2 == 0, dropped=1, flagged=i % 5 == 0)
                for i in range(10)
            ]
        )
        got = await store.get("a")
        assert (got.steps, got.fallbacks, got.dropped, got.last_seq, got.flagged) == (10, 5, 10, 9, 2)
        ended = await store.end("a")
        assert ended.steps == 10 and await store.get("a") is None and await store.end("a") is None
        assert await store.record_step("a", seq=11, fallback=False, dropped=0) is None  # never resurrected
        assert await store.count() == 1

    asyncio.run(main())


def test_memory_store_expires_idle_sessions():
    async def main():
        clock = Clock()
        store = MemorySessionStore(idle_timeout_s=5, clock=clock)
        await store.create(rec("a"), max_sessions=1)
        clock.t += 4
        assert (
            await store.record_step("a", seq=0, fallback=False, dropped=0)
        ).steps == 1  # refreshes the timer
        clock.t += 4
        assert await store.get("a") is not None
        clock.t += 6
        assert await store.get("a") is None
        await store.create(rec("b"), max_sessions=1)  # the expired one no longer counts

    asyncio.run(main())


def test_factory_picks_the_configured_store():
    store = make_session_store(settings(session_idle_timeout_s=5).orchestrator)
    assert isinstance(store, MemorySessionStore) and store.idle_timeout_s == 5
    with pytest.raises(ValueError, match="orchestrator.session_store"):
        make_session_store(settings(session_store="etcd").orchestrator)
