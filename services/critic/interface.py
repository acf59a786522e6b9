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


@runtime_checkable
class IndexedCritic(Critic, Protocol):
    """Optional extension: ``compare_set(task, frames [K,h,w,3], a_idx [P], b_idx [P]) -> [P]`` with
    ``P(frames[b_idx[p]] better than frames[a_idx[p]])``. The steering core prefers it: each of the K frames
    travels and is encoded once instead of once per pair it appears in (2 * C(K,2) / K = K - 1 times)."""

    def compare_set(self, task: str, frames: np.ndarray, a_idx: np.ndarray, b_idx: np.ndarray) -> np.ndarray: ...
