"""The world model service's one verb."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from services.common.types import Observation


@runtime_checkable
class WorldModel(Protocol):
    """Predicts, for each of ``K`` candidate chunks ``[K, H, D]``, the terminal frame ``[K, h, w, 3]`` uint8
    seen after executing it from ``obs``. May be ``async def``."""

    def predict(self, obs: Observation, candidates: np.ndarray) -> np.ndarray: ...
