"""What a session steps with: its options, every field set (after the server's defaults and clamping).

The option names live here, in one list (:data:`SESSION_OPTIONS`): OpenSession's ``SessionOptions``
message mirrors them, the session store keeps them as JSON, and each is also a ``steering`` setting of
the same name where the server's default comes from.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

from services.common.settings import SteeringSettings
from services.orchestrator.choice import wants_tail

_STEERING = SteeringSettings()  # the option defaults are the steering section's


@dataclass(frozen=True)
class SessionOptions:
    """What a session steps with, after defaults and the server's clamping (every field set)."""

    task: str = ""
    steering: bool = True
    num_samples: int = _STEERING.num_samples
    num_candidates: int = _STEERING.num_candidates
    deadline_s: float = _STEERING.deadline_s
    execute_steps: int = _STEERING.execute_steps
    debias: bool = _STEERING.debias
    seed: int = 0
    skip_spread: float = _STEERING.skip_spread
    switch_delta: float = _STEERING.switch_delta
    anytime: bool = _STEERING.anytime
    seam: str = _STEERING.seam
    seam_weight: float = _STEERING.seam_weight
    speculate: bool = _STEERING.speculate
    skip_score: float = _STEERING.skip_score
    skip_carry: bool = _STEERING.skip_carry
    trigger_k: int = _STEERING.trigger_k
    skip_budget: int = _STEERING.skip_budget

    @property
    def uses_tail(self) -> bool:
        """Its steps need the previous chunk's unexecuted tail (seam term, carried skips)."""
        return wants_tail(self.seam, self.skip_carry)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SessionOptions:
        """Tolerant of unknown keys (a newer replica may have written them during a rolling upgrade)."""
        known = {f.name for f in fields(cls)}
        kwargs: dict[str, Any] = {}
        for name, value in d.items():
            if name not in known:
                continue
            default = getattr(cls, name)
            kwargs[name] = type(default)(value)
        return cls(**kwargs)


# The option names, in the wire order (proto/robocritic/v1/steering.proto SessionOptions mirrors them).
SESSION_OPTIONS: tuple[str, ...] = tuple(f.name for f in fields(SessionOptions))
