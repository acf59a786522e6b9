"""Each session's previous chunk, as far as the robot has not executed it: what seam-aware selection
measures the next step's candidates against.

Kept on this replica, in memory, for the most recent sessions only: the tail is a hint, never state a
session needs. A step served by another replica (Redis sessions), after a dropped observation (the
robot's timeline is then unknown) or after eviction simply has no seam term.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np


class Tails:
    def __init__(self, max_sessions: int = 4096) -> None:
        self.max_sessions = int(max_sessions)
        self._items: OrderedDict[str, tuple[int, np.ndarray]] = OrderedDict()

    def put(self, session_id: str, seq: int, actions: np.ndarray, execute_steps: int) -> None:
        """The chunk answered to ``seq``: the robot runs its first ``execute_steps``, the rest is the tail."""
        self._items[session_id] = (int(seq), np.asarray(actions)[int(execute_steps) :].copy())
        self._items.move_to_end(session_id)
        while len(self._items) > self.max_sessions:
            self._items.popitem(last=False)

    def get(self, session_id: str, seq: int) -> np.ndarray | None:
        """The tail of the chunk answered to ``seq - 1`` (the observation right before this one), else None."""
        item = self._items.get(session_id)
        if item is None or item[0] != int(seq) - 1 or len(item[1]) == 0:
            return None
        return item[1]

    def drop(self, session_id: str) -> None:
        self._items.pop(session_id, None)
