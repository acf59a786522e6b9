"""The viewer shows issue 19's steps for what they are: skipped (the adaptive trigger), partial (the
anytime tournament) and kept (the conservative switch), from sessions the real steering core planned and
the real SessionRecorder wrote."""

from __future__ import annotations

import asyncio
import re

import pytest
from fastapi.testclient import TestClient

from services.orchestrator.recording import SessionRecorder
from services.orchestrator.service import SteeringService
from services.orchestrator.sessions import MemorySessionStore
from services.orchestrator.steerer import Steerer
from services.viewer.cli import build_app
from tests.unit.orchestrator.fakes import (
    FixedPolicy,
    SigmoidCritic,
    SlowForSomeWorldModel,
    observation,
    settings,
)


class _Rotating(FixedPolicy):
    """Each call's values are the last one's rotated by one (so candidate 0 changes between steps)."""

    def sample(self, obs, n):
        out = super().sample(obs, n)
        self.values = self.values[1:] + self.values[:1]
        return out


def _session(rec, values, delays, opts, steps=1, policy=FixedPolicy):
    svc = SteeringService(
        Steerer(policy(values), SlowForSomeWorldModel(delays), SigmoidCritic()),
        MemorySessionStore(60),
        settings(),
        rec,
    )

    async def main():
        sid = (
            await svc.open_session(
                {
                    "task": "push-v3",
                    "num_samples": len(values),
                    "num_candidates": len(values),
                    "deadline_s": 0.6,
                    **opts,
                },
                "bot",
            )
        ).session_id
        for seq in range(steps):
            await svc.step(sid, observation(seq))
        await svc.end_session(sid, "success")

    asyncio.run(main())


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    root = tmp_path_factory.mktemp("rec19")
    rec = SessionRecorder(root)
    _session(rec, [0.0, 0.001, 0.002], [0.0] * 3, {"skip_spread": 1.0})  # episode 0: skipped
    _session(rec, [0.0, 0.9, 0.5], [0.0, 30.0, 0.0], {"anytime": True})  # 1: position 1 never arrives
    _session(rec, [0.0, 0.02, -0.9], [0.0] * 3, {"switch_delta": 0.2})  # 2: the winner is not clear enough
    # 3: step 0 skipped (no tail yet: candidate 0, 0.0); at step 1 candidate 0 is 0.9, the carried one 0.0
    _session(rec, [0.0, 0.9, 0.5], [0.0] * 3, {"skip_spread": 99.0, "skip_carry": True}, 2, _Rotating)
    _session(rec, [0.0, 0.9, 0.5], [0.0] * 3, {"skip_spread": 99.0, "trigger_k": 2})  # 4: reduced
    assert rec.drain(10)
    with TestClient(build_app(root)) as c:
        yield c


def _status(text):
    return re.search(r"Result: <b>([^<]*)</b>", text).group(1)


def test_skipped_partial_and_kept_steps_say_so(client):
    by_selection = {}
    for ep in range(3):
        t = client.get(f"/viewer/episodes/{ep}").text
        by_selection[ep] = re.search(r'data-selection="([^"]*)"', t).group(1)
    skipped, partial, kept = (client.get(f"/viewer/episodes/{ep}/steps/0").text for ep in range(3))
    assert [by_selection[e] for e in range(3)] == ["skipped", "partial", ""]
    assert (
        _status(skipped).startswith("skipped")
        and "adaptive trigger skipped" in skipped
        and "Not a fallback" in skipped
    )
    assert _status(partial) == "chose 2 of the 2 that arrived (partial)" and "only 2 of the 3" in partial
    assert _status(kept) == "kept candidate 0 (conservative switch)" and "conservative switch kept" in kept
    assert "Warning" not in partial + kept + skipped
    carried = client.get("/viewer/episodes/3/steps/1").text
    assert _status(carried) == "skipped: carried candidate 1 on (the candidates agreed)"
    assert "continuing the previous chunk, was carried on" in carried
    assert "Not a fallback" in carried
    reduced = client.get("/viewer/episodes/4/steps/0").text
    assert _status(reduced).startswith("chose") and "(reduced" in _status(reduced)
    assert "Reduced tournament" in reduced and "first 2 of the 3" in reduced
