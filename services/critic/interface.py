"""The critic service's one verb."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Critic(Protocol):
    """Batched pairwise progress judge.

    ``compare(task, frames_a, frames_b)`` takes two ``[B, h, w, 3]`` uint8 stacks and returns float ``[B]``:
    the probability that ``frames_b[i]`` shows more task progress than ``frames_a[i]``. May be ``async def``.
    """

    def compare(self, task: str, frames_a: np.ndarray, frames_b: np.ndarray) -> np.ndarray: ...
