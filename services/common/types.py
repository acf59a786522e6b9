"""Plain value types shared by every service. Dependency-light: numpy only."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Observation:
    """What a robot sends at one re-planning step.

    ``state`` is the proprioceptive/low-dimensional state, shape ``[S]`` or ``[T_obs, S]`` (a short
    history, newest last). ``images`` maps a camera name to an ``[H, W, 3]`` uint8 frame. ``extras`` holds
    backend-specific tensors; the simulator world model reads its exact snapshot from ``extras["sim_state"]``.
    """

    task: str
    state: np.ndarray
    images: Mapping[str, np.ndarray] = field(default_factory=dict)
    session_id: str = ""
    seq: int = 0
    timestamp: float = 0.0
    extras: Mapping[str, np.ndarray] = field(default_factory=dict)
