import asyncio
import time

import pytest

from services.orchestrator.anytime import arrivals


def run(coro):
    return asyncio.run(coro)


async def _after(s, value=None, fail=False, log=None):
    try:
        await asyncio.sleep(s)
    except asyncio.CancelledError:
        if log is not None:
            log.append(value)
        raise
    if fail:
        raise RuntimeError(f"part {value} failed")
    return value


def test_what_arrives_by_the_cut_off_is_kept_and_the_rest_cancelled():
    cancelled = []

    async def main():
        parts = [_after(0.0, 0), _after(5.0, 1, log=cancelled), _after(0.01, 2), _after(0.0, 3, fail=True)]
        t = time.monotonic()
        got, errors = await arrivals(parts, 0.2)
        return got, errors, time.monotonic() - t

    got, errors, took = run(main())
    assert got == {0: 0, 2: 2} and list(errors) == [3] and cancelled == [1] and 0.15 < took < 1.0


def test_all_in_ends_the_wait_at_once_and_so_do_failures_that_leave_too_few_to_vote():
    async def main():
        t = time.monotonic()
        got, _ = await arrivals([_after(0.0, 0), _after(0.01, 1)], 5.0)
        fast = time.monotonic() - t
        t = time.monotonic()
        got2, errors = await arrivals([_after(0.0, 0, fail=True), _after(5.0, 1)], 5.0, need=2)
        return got, fast, got2, errors, time.monotonic() - t

    got, fast, got2, errors, failed_after = run(main())
    assert got == {0: 0, 1: 1} and fast < 1.0
    assert got2 == {} and isinstance(errors[0], RuntimeError) and failed_after < 1.0


def test_a_cancelled_step_cancels_its_parts():
    cancelled = []

    async def main():
        task = asyncio.ensure_future(arrivals([_after(5.0, i, log=cancelled) for i in range(3)], 10.0))
        await asyncio.sleep(0.05)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    run(main())
    assert sorted(cancelled) == [0, 1, 2]
