"""What a re-plan records of how it was steered (issue 19's options), the same keys whether the steering
core ran in process (``selectors.SteeredSelector``) or behind the orchestrator (``remote.RemoteSelector``):
``run_episode`` stacks them into the episode's extras, ``runner._summarise`` counts them.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def steering_record(
    selection: str, fps_spread: float, switch_margin: float, kept_base: bool, k: int, arrived: int
) -> dict[str, Any]:
    """``skipped`` / ``partial`` / ``reduced`` (the reply's selection), how many candidates the world
    model was asked for (of ``k``; a reduced step's ``arrived``, none when skipped), the candidates' FPS
    spread, the switch margin and whether the conservative switch kept candidate 0."""
    predicted = 0 if selection == "skipped" else (arrived if selection == "reduced" else k)
    return {
        "skipped": np.bool_(selection == "skipped"),
        "partial": np.bool_(selection == "partial"),
        "reduced": np.bool_(selection == "reduced"),
        "predicted": np.int32(predicted),
        "fps_spread": np.float32(fps_spread),
        "switch_margin": np.float32(switch_margin),
        "kept_base": np.bool_(kept_base),
    }
