"""How an episode picks its chunk at each re-plan: the base policy, the best-of-K oracle, or the steering
core with a critic. Each selector is a ``choose(obs) -> (chunk, record)`` callable for ``run_episode``.

Seeding: the policy's sampling seed at a re-plan is a function of (episode seed, ic, re-plan index), so a
selector run twice gives the same episode, and every selector faces the same noise stream per episode.
"""

from __future__ import annotations

import asyncio
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from services.common.types import Observation
from services.experiments.records import steering_record
from services.orchestrator.choice import wants_tail
from services.orchestrator.selection import dimension_weights, farthest_point_sample
from services.orchestrator.steerer import Steerer, StepOptions
from services.sim.rollout import ROBOT_SENDS, pixels_only


def replan_seed(seed: int, ic: int, task: str, seq: int) -> int:
    return zlib.crc32(f"{task}|{ic}|{seed}|{seq}".encode()) & 0x7FFFFFFF


@dataclass
class BaseSelector:
    """The base policy alone: one sample per re-plan (what the robot does without steering)."""

    policy: Any
    seed: int = 0
    ic: int = 0

    def __call__(self, obs: Observation) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        chunk = self.policy.sample(obs, 1, seed=replan_seed(self.seed, self.ic, obs.task, obs.seq))[0]
        return chunk, {}


@dataclass
class OracleSelector:
    """Best-of-K by the true task signal: N samples -> FPS to K -> simulate each -> the candidate that
    succeeds (else makes most progress). The ceiling a perfect critic could reach with this policy."""

    policy: Any
    worldmodel: Any  # SimWorldModel (needs predict_outcomes)
    options: StepOptions
    seed: int = 0
    ic: int = 0

    def __call__(self, obs: Observation) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        opt = self.options
        samples = self.policy.sample(
            obs, opt.num_samples, seed=replan_seed(self.seed, self.ic, obs.task, obs.seq)
        )
        idx = farthest_point_sample(
            samples,
            opt.num_candidates,
            dimension_weights(samples.shape[2], opt.gripper_dims, opt.gripper_weight),
        )
        out = self.worldmodel.predict_outcomes(obs, samples[idx])
        best = int(out.oracle_order()[0])
        record = {
            "chosen": np.int32(best),
            "cand_success": np.asarray(out.success, dtype=np.bool_),
            "cand_progress": np.asarray(out.progress, dtype=np.float32),
        }
        return samples[idx][best], record


class SteeredSelector:
    """The steering core (policy -> FPS -> world model -> critic tournament), run in process.

    ``truth``: a simulator world model that measures each candidate's true outcome for the selection
    diagnostics, from the harness's own observation (with the snapshot). When it is the steering world
    model itself, the outcomes come with its frames at no extra cost; otherwise (a learned world model)
    the K candidates the step considered are simulated once more after the step. ``robot="pixels"``:
    the steering core gets the observation without the simulator snapshot, as from a real robot."""

    def __init__(
        self,
        policy: Any,
        worldmodel: Any,
        critic: Any,
        options: StepOptions,
        seed: int = 0,
        ic: int = 0,
        truth: Any = None,
        robot: str = "full",
    ) -> None:
        if robot not in ROBOT_SENDS:
            raise ValueError(f"robot must be one of {sorted(ROBOT_SENDS)}, got {robot!r}")
        self._seeded = _SeededPolicy(policy)
        self._wm = _OutcomeRecorder(worldmodel) if truth is not None and truth is worldmodel else worldmodel
        self._truth = truth if truth is not None and truth is not worldmodel else None
        self.steerer = Steerer(self._seeded, self._wm, critic, options)
        self.seed, self.ic, self.robot = seed, ic, robot
        self._loop = asyncio.new_event_loop()
        self._tail: np.ndarray | None = None  # what the robot did not execute of the last chunk (seam)
        self._flagged = 0  # the episode's steps a trigger flagged (the skip budget's count, as a session's)
        self.fallback_reasons: dict[str, int] = {}

    def __call__(self, obs: Observation) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        self._seeded.next_seed = replan_seed(self.seed, self.ic, obs.task, obs.seq)
        sent = pixels_only(obs) if self.robot == "pixels" else obs
        opt = self.steerer.options.with_(flagged_so_far=self._flagged)
        res = self._loop.run_until_complete(self.steerer.step(sent, opt, previous=self._tail))
        self._flagged += int(res.flagged)
        if res.fallback:
            self.fallback_reasons[res.fallback_reason] = self.fallback_reasons.get(res.fallback_reason, 0) + 1
        self._tail = res.actions[res.execute_steps :] if wants_tail(opt.seam, opt.skip_carry) else None
        k = opt.num_candidates
        record: dict[str, np.ndarray] = {
            "chosen": np.int32(res.chosen_index),
            "fallback": np.bool_(res.fallback),
            "votes": (res.result.votes if res.result is not None else np.zeros(k)).astype(np.float32),
            "step_ms": np.float32(res.timings_ms.get("total", 0.0)),
            "model_ms": np.float32(
                sum(res.timings_ms.get(s, 0.0) for s in ("policy", "fps", "world_model", "critic"))
            ),
            **steering_record(
                res.selection,
                res.fps_spread,
                res.switch_margin,
                res.kept_base,
                0 if res.candidates is None else len(res.candidates),
                len(res.arrived),
            ),
            # a partial vote candidate 0 (the base draw) was not in: its request was late or failed
            "without_base": np.bool_(res.selection == "partial" and 0 not in res.arrived),
        }
        last = None
        if isinstance(self._wm, _OutcomeRecorder):
            last = self._wm.last
        elif self._truth is not None and res.candidates is not None:
            last = self._truth.predict_outcomes(obs, res.candidates)
        if isinstance(self._wm, _OutcomeRecorder) or self._truth is not None:
            record["cand_success"] = np.asarray(last.success if last else np.zeros(k), dtype=np.bool_)
            record["cand_progress"] = np.asarray(last.progress if last else np.zeros(k), dtype=np.float32)
        return res.actions, record

    def close(self) -> None:
        self.steerer.close()
        self._loop.close()


class _SeededPolicy:
    """Passes the selector's per-re-plan seed to a policy whose ``sample`` takes ``seed=``."""

    def __init__(self, policy: Any) -> None:
        self.policy, self.next_seed = policy, None

    def sample(self, obs: Observation, n: int) -> np.ndarray:
        return self.policy.sample(obs, n, seed=self.next_seed)


class _OutcomeRecorder:
    """A WorldModel wrapper that keeps the simulator's true outcomes of the last prediction."""

    def __init__(self, worldmodel: Any) -> None:
        self.worldmodel, self.last = worldmodel, None

    def predict(self, obs: Observation, candidates: np.ndarray) -> np.ndarray:
        self.last = None
        out = self.worldmodel.predict_outcomes(obs, candidates)
        self.last = out
        return out.frames
