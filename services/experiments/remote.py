"""A simulated robot that plans through the orchestrator: each re-plan is one gRPC ``Step``.

``RemoteSelector`` is a ``choose(obs) -> (chunk, record)`` callable for ``run_episode`` like the
in-process selectors, so the same rollout loop, initial conditions and seeds run through the real stack.
It opens one session per episode (steering on or off: base and steered runs share one server) and ends
it with the episode's outcome, which labels the server's recording. ``robot="pixels"`` sends what a
real robot has (no simulator snapshot). Imports grpc, numpy and the simulator it runs, no model.

``execute_s`` > 0 makes the robot execute in real time: each chunk takes that long (its actions at the
control rate) from the moment it arrives, and the next observation is sent only then, so the time the
robot waits for a chunk is its idle time per re-plan (what pipelined steering hides). ``obs_noise``:
Gaussian noise of that sigma (state units) on the state it sends (a noisy state estimate; its simulator
and snapshot are untouched), drawn per episode from (task, ic, seed), so every arm sees the same noise.
"""

from __future__ import annotations

import time
import zlib
from dataclasses import replace
from typing import Any

import numpy as np

from services.common.types import Observation
from services.experiments.records import steering_record
from services.orchestrator.client import RobotClient
from services.sim.rollout import pixels_only


class RemoteSelector:
    def __init__(
        self,
        client: RobotClient,
        task: str,
        *,
        steering: bool,
        seed: int,
        step_timeout_s: float,
        options: dict[str, Any] | None = None,
        robot: str = "full",
        sends: dict[str, Any] | None = None,
        execute_s: float = 0.0,
        obs_noise: float = 0.0,
        ic: int = 0,
    ) -> None:
        self.client, self.step_timeout_s, self.robot = client, step_timeout_s, robot
        self.fallback_reasons: dict[str, int] = {}
        self.execute_s, self.obs_noise = float(execute_s), float(obs_noise)
        self._rng = np.random.default_rng(zlib.crc32(f"{task}|{ic}|{seed}|noise".encode()))
        self._busy_until = 0.0  # real time: when the robot finishes executing the last chunk
        self.client.open_session(task=task, steering=steering, seed=int(seed), sends=sends, **(options or {}))

    def _wait_execution(self) -> None:
        left = self._busy_until - time.perf_counter()
        if left > 0:
            time.sleep(left)

    def __call__(self, obs: Observation) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        self._wait_execution()
        if self.obs_noise > 0:
            noise = self._rng.normal(0.0, self.obs_noise, np.shape(obs.state))
            obs = replace(obs, state=(np.asarray(obs.state) + noise).astype(np.float32))
        t0 = time.perf_counter()
        chunk = self.client.step(
            pixels_only(obs) if self.robot == "pixels" else obs, timeout=self.step_timeout_s
        )
        now = time.perf_counter()
        wall_ms = (now - t0) * 1e3
        if self.execute_s > 0:
            self._busy_until = now + self.execute_s
        record: dict[str, np.ndarray] = {
            "chosen": np.int32(chunk.chosen_index),
            "fallback": np.bool_(chunk.fallback),
            "step_ms": np.float32(wall_ms),
            "server_ms": np.float32(chunk.timings_ms["total"]),
            "model_ms": np.float32(
                sum(chunk.timings_ms[k] for k in ("policy", "fps", "world_model", "critic"))
            ),
            **steering_record(
                chunk.selection,
                chunk.fps_spread,
                chunk.switch_margin,
                chunk.kept_base,
                len(chunk.candidate_indices),
                len(chunk.arrived),
            ),
            "speculation": np.str_(chunk.speculation or "-"),
        }
        if chunk.fallback:
            self.fallback_reasons[chunk.fallback_reason] = (
                self.fallback_reasons.get(chunk.fallback_reason, 0) + 1
            )
        return chunk.actions, record

    def finish(self, success: bool) -> None:
        self._wait_execution()  # the episode ends when the robot has executed its last chunk
        self.client.end_session("success" if success else "failure", timeout=self.step_timeout_s)
