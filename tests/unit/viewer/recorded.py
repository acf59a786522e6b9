"""A record_dir written by the real ``SessionRecorder`` (background thread, step buffers, then one episode
per session) from real step records: observations with frames, the steering core's ``StepResult`` with a
tournament over a given win-probability matrix, and fallbacks shaped the way the steering core returns
them (candidates kept, frames / matrix missing)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from services.common.types import Observation
from services.orchestrator.recording import SessionRecorder
from services.orchestrator.selection import tournament
from services.orchestrator.service import StepReply
from services.orchestrator.sessions import SessionOptions, SessionRecord
from services.orchestrator.steerer import StepResult

N, K, H, D, E = 8, 3, 8, 4, 4
TASK = "push-v3"

# Step 0: candidate 2 beats both. Step 1: a 3-cycle (one vote each); candidate 1 has the best margin.
MATRICES = [
    np.array([[0.5, 0.6, 0.1], [0.4, 0.5, 0.2], [0.9, 0.8, 0.5]]),
    np.array([[0.5, 0.7, 0.45], [0.3, 0.5, 0.95], [0.55, 0.05, 0.5]]),
]


def frame(value: int, size: int = 32) -> np.ndarray:
    rng = np.random.default_rng(value)
    f = np.full((size, size, 3), value, np.uint8)
    f[: size // 2] = rng.integers(0, 255, (size // 2, size, 3), dtype=np.uint8)
    return f


def _result(i: int, kind: str) -> StepResult:
    rng = np.random.default_rng(i)
    cands = rng.uniform(-1, 1, (K, H, D)).astype(np.float32)
    idx = np.array([0, 3 + i % 3, 6], np.int64)
    timings = {"policy": 120.0 + i, "fps": 0.3, "world_model": 200.0, "critic": 25.0}
    if kind == "steered":
        res = tournament(MATRICES[i % len(MATRICES)])
        frames = np.stack([frame(40 * (c + 1) + i) for c in range(K)])
        timings["total"] = sum(timings.values())
        return StepResult(
            actions=cands[res.winner],
            execute_steps=E,
            chosen_index=res.winner,
            fallback=False,
            fallback_reason="",
            timings_ms=timings,
            candidate_indices=idx,
            candidates=cands,
            frames=frames,
            result=res,
        )
    if kind == "critic_deadline":  # the world model answered, the critic was late
        frames = np.stack([frame(40 * (c + 1) + i) for c in range(K)])
        del timings["critic"]
        timings["total"] = 900.0
        return StepResult(
            actions=cands[0],
            execute_steps=E,
            chosen_index=0,
            fallback=True,
            fallback_reason="critic_deadline",
            timings_ms=timings,
            candidate_indices=idx,
            candidates=cands,
            frames=frames,
            fallback_detail="critic did not answer within the step deadline",
        )
    if kind == "world_model_error":
        del timings["critic"], timings["world_model"]
        timings["total"] = 130.0
        return StepResult(
            actions=cands[0],
            execute_steps=E,
            chosen_index=0,
            fallback=True,
            fallback_reason="world_model_error",
            timings_ms=timings,
            candidate_indices=idx,
            candidates=cands,
            fallback_detail="RuntimeError: simulator crashed",
        )
    assert kind == "base"
    return StepResult(
        actions=cands[0],
        execute_steps=E,
        chosen_index=0,
        fallback=False,
        fallback_reason="",
        timings_ms={"policy": 15.0, "total": 15.5},
    )


def record_session(
    recorder: SessionRecorder, kinds: list[str], outcome: str, *, steering: bool = True, sid: str = ""
) -> SessionRecord:
    opts = SessionOptions(
        task=TASK, steering=steering, num_samples=N, num_candidates=K, execute_steps=E, seed=7
    )
    rec = SessionRecord(
        session_id=sid or f"sess-{len(kinds)}-{outcome}",
        options=opts,
        client_name="unit",
        created=time.time(),
        last_seen=time.time(),
    )
    recorder.open(rec)
    for i, kind in enumerate(kinds):
        obs = Observation(
            task=TASK,
            state=np.full(5, i, np.float32),
            images={"corner": frame(200 + i)},
            seq=i,
            timestamp=0.1 * i,
        )
        r = _result(i, kind)
        reply = StepReply(
            session_id=rec.session_id,
            seq=i,
            result=r,
            steering=steering,
            num_samples=N if steering else 1,
            dropped=i % 2,
            queue_ms=0.5,
            total_ms=r.timings_ms["total"] + 1.0,
            record=rec,
        )
        recorder.record_step(rec, obs, reply)
    recorder.finish(rec, outcome)
    return rec


STEERED = ["steered", "steered", "critic_deadline", "world_model_error"]


def make_record_dir(root: Path) -> Path:
    """Episode 0: 4 steered re-plans (2 chosen by the critic, 2 fallbacks), success. Episode 1: 2 base
    re-plans (steering off), failure."""
    recorder = SessionRecorder(root)
    record_session(recorder, STEERED, "success", sid="steered-session")
    record_session(recorder, ["base", "base"], "failure", steering=False, sid="base-session")
    assert recorder.drain(30) and recorder.errors == 0
    recorder.close()
    return root
