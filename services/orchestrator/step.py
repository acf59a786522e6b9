"""What one steering step takes and gives: ``StepOptions`` (defaults from the steering settings),
``StepResult`` (the chunk, which candidate, fallback code, diagnostics) and ``StepFailed``.

numpy only: no ray, grpc, fastapi or torch (tests/unit/orchestrator/test_purity.py enforces it).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from services.common.capabilities import FrameRef
from services.common.settings import SteeringSettings
from services.common.types import Observation
from services.orchestrator.selection import TournamentResult
from services.orchestrator.trigger import TriggerModel


class StepFailed(RuntimeError):
    """The base policy could not produce a sample within the deadline; ``kind`` is "deadline", "error" or
    "draining" (the step was interrupted before the policy answered)."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


_STEERING = SteeringSettings()  # the defaults are the steering section's


@dataclass(frozen=True)
class StepOptions:
    steering: bool = True
    num_samples: int = _STEERING.num_samples
    num_candidates: int = _STEERING.num_candidates
    execute_steps: int = _STEERING.execute_steps
    deadline_s: float = _STEERING.deadline_s
    deadline_margin_s: float = _STEERING.deadline_margin_s
    debias: bool = _STEERING.debias
    gripper_dims: tuple[int, ...] = _STEERING.gripper_dims
    gripper_weight: float = _STEERING.gripper_weight
    # The policy's sampling seed for this step (a session's seed and the step's seq make it): passed to
    # policies whose ``sample`` takes ``seed=``; None: the policy draws its own noise.
    seed: int | None = None
    # Pass the step's time left to world models that take ``deadline_s=`` (they may refuse early).
    shed: bool = _STEERING.shed
    # Hold a steered answer that came faster than the recent steps to their mean (services/orchestrator/
    # pacing.py); ``pace_window`` steps make the mean, and is read once, when the Steerer is built.
    pace: bool = _STEERING.pace
    pace_window: int = _STEERING.pace_window
    # Issue 19 (services/common/settings.py says what each does): 0 / False / "off" is today's behaviour.
    skip_spread: float = _STEERING.skip_spread
    skip_score: float = _STEERING.skip_score
    trigger: TriggerModel | None = None  # from steering.skip_model, loaded once by from_settings
    skip_carry: bool = _STEERING.skip_carry
    trigger_k: int = _STEERING.trigger_k
    skip_budget: int = _STEERING.skip_budget
    # The session's steps a trigger flagged so far (its record's ``flagged``): with skip_budget > 0, a
    # step after skip_budget of them is never flagged.
    flagged_so_far: int = 0
    switch_delta: float = _STEERING.switch_delta
    anytime: bool = _STEERING.anytime
    seam: str = _STEERING.seam
    seam_weight: float = _STEERING.seam_weight

    @classmethod
    def from_settings(cls, s: SteeringSettings) -> StepOptions:
        """Every field the steering section also has, from it (horizon is the policy's, not a step's)."""
        return cls(
            **{f.name: getattr(s, f.name) for f in fields(cls) if f.name in SteeringSettings.model_fields},
            trigger=TriggerModel.load(s.skip_model) if s.skip_model else None,
        )

    def with_(self, **changes: Any) -> StepOptions:
        return replace(self, **changes)

    def flags(
        self,
        obs: Observation,
        distances: np.ndarray,
        candidates: np.ndarray,
        weights: np.ndarray,
        spread: float,
    ) -> bool:
        """Whether either trigger flags the step: the FPS ``spread`` under ``skip_spread``, or the learned
        trigger (``distances``: the N draws' ``chunk_distances``). Never once the session spent its skip
        budget: a robot that keeps re-planning (stuck) looks undecisive late in an episode."""
        if 0 < self.skip_budget <= self.flagged_so_far:
            return False
        if spread < self.skip_spread:
            return True
        return self.trigger is not None and self.trigger.undecisive(
            obs,
            distances,
            candidates,
            weights,
            self.execute_steps,
            self.gripper_dims,
            spread,
            self.skip_score,
        )


@dataclass(frozen=True)
class StepResult:
    actions: np.ndarray  # [H, D] the chunk to execute (its first execute_steps)
    execute_steps: int
    chosen_index: int  # index among the K candidates (0 = the base draw)
    fallback: bool
    fallback_reason: str  # snake_case code: "<stage>_deadline", "<stage>_error", "<stage>_shed", "no_models", "draining", "speculation_deadline"; "" otherwise
    timings_ms: dict[str, float]
    candidate_indices: np.ndarray | None = None  # [K] indices into the N samples
    candidates: np.ndarray | None = None  # [K, H, D]
    frames: np.ndarray | FrameRef | None = None  # [K, h, w, 3] predicted terminal frames
    result: TournamentResult | None = None
    fallback_detail: str = ""  # human-readable cause (exception text), never a traceback
    selection: str = ""  # a steered answer not from the full tournament: "skipped", "partial", "reduced"
    fps_spread: float = 0.0  # the K candidates' largest pairwise distance in FPS's metric
    arrived: tuple[int, ...] = ()  # partial: positions (of K) voted on; result is NaN for the others
    switch_margin: float = 0.0  # P(tournament winner beats candidate 0) - 0.5 (0 when candidate 0 won)
    kept_base: bool = False  # the conservative switch kept candidate 0
    seam_distances: np.ndarray | None = None  # [K] RMS distance to the previous chunk's unexecuted tail

    @property
    def flagged(self) -> bool:
        """A trigger flagged the step (what the session's skip budget counts)."""
        return self.selection in ("skipped", "reduced")
