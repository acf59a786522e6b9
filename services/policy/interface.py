"""The policy service's one verb."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from services.common.types import Observation


@runtime_checkable
class Policy(Protocol):
    """A stochastic policy: ``sample(obs, n)`` returns ``n`` i.i.d. action chunks, float32 ``[n, H, D]``.

    Implementations may define ``sample`` as ``async def``; the steering core awaits either kind. One
    optional extension: a ``seed=`` keyword, which the steering core passes when the step has a seed
    (the session's seed and the step's seq make it), so a session is reproducible.
    """

    def sample(self, obs: Observation, n: int) -> np.ndarray: ...
