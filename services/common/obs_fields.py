"""What of an :class:`~services.common.types.Observation` a model backend reads.

A backend may declare ``observation_fields = ObservationFields(...)``; one that does not reads everything.
The orchestrator's Serve adapters ask each deployment once and send only those fields: the trained
Diffusion Policy is state-conditioned and the simulator world model branches from ``extras["sim_state"]``,
so neither hop needs to carry the robot's camera frames (bench/overhead.py: bytes per hop are part of a
hop's cost). A video world model reads the images and says nothing, so it gets them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from services.common.types import Observation


@dataclass(frozen=True)
class ObservationFields:
    """``images``: whether the camera frames are read; ``extras``: the extras keys read (None: all).
    ``task``, ``state``, ``session_id``, ``seq`` and ``timestamp`` always go."""

    images: bool = True
    extras: tuple[str, ...] | None = None

    @property
    def everything(self) -> bool:
        return self.images and self.extras is None

    def keep(self, obs: Observation) -> Observation:
        """``obs`` without the fields this backend does not read (``obs`` itself when it reads them all)."""
        if self.everything:
            return obs
        extras = dict(obs.extras or {}) if self.extras is None else {
            k: v for k, v in (obs.extras or {}).items() if k in self.extras}
        return dataclasses.replace(obs, images=dict(obs.images or {}) if self.images else {}, extras=extras)


ALL = ObservationFields()


def fields_of(model: Any) -> ObservationFields:
    """A backend's declaration; anything else (no attribute, a wrong type) reads everything."""
    f = getattr(model, "observation_fields", None)
    return f if isinstance(f, ObservationFields) else ALL
