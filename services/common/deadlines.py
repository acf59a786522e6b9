"""How a model says "I cannot make it in time" before it spends the time.

A world model that knows its queue (a GPU pool, a replica's backlog) takes ``deadline_s=`` — the seconds
the caller will wait — and raises :class:`WouldMissDeadline` at once when its projected answer comes later.
The step then falls back to the base policy's sample immediately (reason ``world_model_shed``) instead of
holding a GPU slot and the robot until the deadline: under overload the node keeps finishing the steps it
can, rather than every step arriving late (measured by ``robocritic loadtest``, docs/deploy.md).
"""

from __future__ import annotations


class WouldMissDeadline(RuntimeError):
    """Raised by a model before doing work it cannot finish within the caller's ``deadline_s``."""
