"""R simulated robots over gRPC, closed loop: send an observation, wait for the chunk, execute it for
``think_s`` (model seconds), re-plan. Each robot is a thread with its own ``RobotClient`` (its own channel)
and one session; starts are spread over one cycle, and only steps that *start* inside the measurement
window count. A robot refused with an error (RESOURCE_EXHAUSTED, DEADLINE_EXCEEDED, ...) records it as a
failed request, waits one execution period and tries again.

The robot needs no simulator: the latency models ignore the observation's content, so a robot sends a
small state history and a 32x32 raw camera frame, and only the timing of its loop matters. Its state
moves as the latency world model predicts (``advance_state``), except for the ``miss_rate`` share of
observations, so a speculating session's hits and misses come out of the real pipelining code.
"""

from __future__ import annotations

import json
import random
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc
import numpy as np

from services.common.types import Observation
from services.loadtest.latency import advance_state, batches_file
from services.orchestrator.client import Chunk, RobotClient

STATE_DIM, IMAGE = 39, 32


@dataclass
class StepSample:
    start: float  # time.monotonic() when the robot sent the observation
    latency_s: float  # real seconds
    fallback: bool = False
    reason: str = ""
    error: str = ""  # status code name of a failed request
    robot: int = -1
    selection: str = ""  # a steered step not from the full tournament: "skipped" or "partial" (issue 19)
    speculation: str = ""  # a speculating session's step: "hit", "miss" or "none" (pipelined steering)


@dataclass
class PointResult:
    robots: int
    window_s: float  # real seconds
    samples: list[StepSample] = field(default_factory=list)
    util: float | None = None
    setup_errors: list[str] = field(default_factory=list)
    # model -> batch size -> batches the latency policy / critic ran inside the window (None: not read)
    batches: dict[str, dict[str, int]] | None = None

    def summary(self, time_scale: float, budget_s: float, max_fallback: float) -> dict[str, Any]:
        ok = [s for s in self.samples if not s.error]
        failed = [s for s in self.samples if s.error]
        lat = np.array([s.latency_s for s in ok]) / time_scale
        fallbacks = sum(s.fallback for s in ok)

        def q(p: float) -> float | None:
            return round(float(np.percentile(lat, p)), 3) if lat.size else None

        refused = np.array([s.latency_s for s in failed]) / time_scale
        out = {
            "robots": self.robots,
            "p50_s": q(50),
            "p95_s": q(95),
            "p99_s": q(99),
            "max_s": round(float(lat.max()), 3) if lat.size else None,
            "fallback_rate": round(fallbacks / len(ok), 4) if ok else None,
            "utilisation": None if self.util is None else round(self.util, 4),
            "steps": len(ok),
            "failed": len(failed) + len(self.setup_errors),
            "errors": dict(Counter(s.error for s in failed))
            | ({"setup": len(self.setup_errors)} if self.setup_errors else {}),
            "failed_p99_s": round(float(np.percentile(refused, 99)), 3) if refused.size else None,
            "fallback_reasons": dict(Counter(s.reason for s in ok if s.fallback)),
            "selections": dict(Counter(s.selection for s in ok if s.selection and not s.fallback)),
            "speculation": dict(Counter(s.speculation for s in ok if s.speculation)),
            "speculation_latency_s": {
                o: _spread([s.latency_s / time_scale for s in ok if s.speculation == o])
                for o in sorted({s.speculation for s in ok if s.speculation})
            },
            "throughput_steps_per_s": round(len(ok) / (self.window_s / time_scale), 4)
            if self.window_s
            else 0.0,
            # Goodput: steps the critic chose (not fallbacks) per model second.
            "steered_steps_per_s": round((len(ok) - fallbacks) / (self.window_s / time_scale), 4)
            if self.window_s
            else 0.0,
        }
        if self.batches is not None:
            out["batch_sizes"] = self.batches
            for model, sizes in self.batches.items():
                n = sum(sizes.values())
                out[f"mean_{model}_batch"] = (
                    round(sum(int(k) * v for k, v in sizes.items()) / n, 3) if n else None
                )
        # Every measured step, in start order: [robot, start (model s after the first), latency (model s),
        # outcome: "" steered, else a fallback reason or a status code]. Limit cycles show up here.
        t_first = self.samples[0].start if self.samples else 0.0
        out["timeline"] = [
            [
                x.robot,
                round((x.start - t_first) / time_scale, 2),
                round(x.latency_s / time_scale, 3),
                x.error or ((x.reason or "fallback") if x.fallback else ""),
            ]
            for x in self.samples
        ]
        out["passed"] = bool(
            ok
            and out["p99_s"] is not None
            and out["p99_s"] <= budget_s
            and out["failed"] == 0
            and out["fallback_rate"] is not None
            and out["fallback_rate"] <= max_fallback
        )
        return out


def _spread(xs: list[float]) -> dict[str, float]:
    v = np.asarray(xs)
    return {
        "min": round(float(v.min()), 3),
        "p50": round(float(np.median(v)), 3),
        "max": round(float(v.max()), 3),
    }


def observation(rng: np.random.Generator, task: str) -> Observation:
    state = rng.normal(0, 0.1, (2, STATE_DIM)).astype(np.float32)
    image = rng.integers(0, 255, (IMAGE, IMAGE, 3), dtype=np.uint8)
    return Observation(task=task, state=state, images={"corner": image})


def next_observation(
    obs: Observation, chunk: Chunk | None, rng: np.random.Generator, miss_rate: float
) -> Observation:
    """What the robot observes after executing ``chunk``: the state :func:`advance_state` predicts, and
    with probability ``miss_rate`` a state far off it (a miss for any sensible tolerance); the next seq.
    No chunk (the step failed): the same state again."""
    state = obs.state if chunk is None else advance_state(obs.state, chunk.actions, chunk.execute_steps)
    if miss_rate and rng.random() < miss_rate:
        state = state + np.float32(1.0)
    return Observation(task=obs.task, state=state, images=obs.images, seq=obs.seq + 1)


def _read_batches(stats_file: str) -> dict[str, dict[str, int]]:
    """The latency policy's and critic's batch-size histograms so far ({} for a model that wrote none)."""
    out: dict[str, dict[str, int]] = {}
    for model in ("policy", "critic"):
        try:
            out[model] = {
                str(k): int(v) for k, v in json.loads(batches_file(stats_file, model).read_text()).items()
            }
        except (OSError, ValueError):
            out[model] = {}
    return out


def _read_stats(path: str) -> dict[str, Any] | None:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def _robot(
    i: int,
    target: str,
    token: str,
    opts: dict[str, Any],
    scale: float,
    think_s: float,
    step_timeout_s: float,
    offset_s: float,
    window: tuple[float, float],
    out: list[StepSample],
    setup_errors: list[str],
    lock: threading.Lock,
    miss_rate: float = 0.0,
) -> None:
    rng = np.random.default_rng(i)
    t_open, t_end = window
    with RobotClient(
        target,
        token=token or None,
        image_encoding="raw",
        client_name=f"loadtest-robot-{i}",
        timeout=step_timeout_s,
    ) as client:
        try:
            client.open_session(**opts, seed=i)
        except grpc.RpcError as exc:
            with lock:
                setup_errors.append(f"robot {i}: OpenSession {exc.code().name}: {exc.details()}")
            return
        time.sleep(offset_s)
        obs = observation(rng, opts["task"])
        while time.monotonic() < t_end:
            t0 = time.monotonic()
            chunk = None
            try:
                chunk = client.step(obs, timeout=step_timeout_s)
                sample = StepSample(
                    t0,
                    time.monotonic() - t0,
                    chunk.fallback,
                    chunk.fallback_reason,
                    robot=i,
                    selection=chunk.selection,
                    speculation=chunk.speculation,
                )
            except grpc.RpcError as exc:
                sample = StepSample(t0, time.monotonic() - t0, error=exc.code().name, robot=i)
            if t_open <= t0 < t_end:
                with lock:
                    out.append(sample)
            time.sleep(think_s * scale)
            obs = next_observation(obs, chunk, rng, miss_rate)
        try:
            client.end_session("unknown", timeout=step_timeout_s)
        except grpc.RpcError as exc:
            with lock:
                setup_errors.append(f"robot {i}: EndSession {exc.code().name}: {exc.details()}")


def run_point(
    *,
    target: str,
    token: str,
    robots: int,
    budget_s: float,
    time_scale: float,
    think_s: float,
    cycle_s: float,
    warmup_s: float,
    duration_s: float,
    num_samples: int,
    num_candidates: int,
    stats_file: str = "",
    task: str = "loadtest",
    miss_rate: float = 0.0,
) -> PointResult:
    """One load point: ``robots`` robots for ``warmup_s + duration_s`` model seconds; starts spread over
    ``cycle_s``; steps starting in the last ``duration_s`` are measured."""
    s = time_scale
    opts = {
        "task": task,
        "steering": True,
        "num_samples": num_samples,
        "num_candidates": num_candidates,
        "deadline_s": budget_s * s,
    }
    step_timeout_s = budget_s * s * 2 + 5.0  # the server answers by the deadline; this only catches a hang
    t0 = time.monotonic() + 0.2
    window = (t0 + warmup_s * s, t0 + (warmup_s + duration_s) * s)
    samples: list[StepSample] = []
    setup_errors: list[str] = []
    lock = threading.Lock()
    rnd = random.Random(robots)
    threads = [
        threading.Thread(
            target=_robot,
            name=f"robot-{i}",
            daemon=True,
            args=(
                i,
                target,
                token,
                opts,
                s,
                think_s,
                step_timeout_s,
                rnd.uniform(0, cycle_s * s),
                window,
                samples,
                setup_errors,
                lock,
                miss_rate,
            ),
        )
        for i in range(robots)
    ]
    for t in threads:
        t.start()
    util = None
    while time.monotonic() < window[0]:
        time.sleep(0.02)
    first = _read_stats(stats_file) if stats_file else None
    first_batches = _read_batches(stats_file) if stats_file else None
    while time.monotonic() < window[1]:
        time.sleep(0.02)
    last = _read_stats(stats_file) if stats_file else None
    last_batches = _read_batches(stats_file) if stats_file else None
    if first and last and last["t"] > first["t"]:
        util = (last["busy_slot_s"] - first["busy_slot_s"]) / (last["slots"] * (last["t"] - first["t"]))
    for t in threads:
        t.join(timeout=step_timeout_s + 10)
    hung = [t.name for t in threads if t.is_alive()]
    if hung:
        setup_errors.append(f"robots still running after the point: {hung}")
    batches = None
    if first_batches is not None and last_batches is not None:
        batches = {
            model: {
                k: n - first_batches[model].get(k, 0)
                for k, n in sorted(last_batches[model].items(), key=lambda kv: int(kv[0]))
                if n - first_batches[model].get(k, 0) > 0
            }
            for model in last_batches
        }
    return PointResult(
        robots, window[1] - window[0], sorted(samples, key=lambda x: x.start), util, setup_errors, batches
    )
