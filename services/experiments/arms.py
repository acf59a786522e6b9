"""The arms of ``robocritic eval steering``: a critic and the world model it steers with, as given on the
command line (``NAME=CRITIC@BACKEND[:PATH]``), and the steering options each arm runs with."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from services.worldmodel.factory import steering_defaults


@dataclass(frozen=True)
class Arm:
    """One steered arm: a critic and the world model it steers with. A learned world model's robots send
    pixels only; the simulator's must send its snapshot."""

    critic: str
    worldmodel: str = "sim"
    worldmodel_path: str = ""

    @property
    def robot(self) -> str:
        return "full" if self.worldmodel == "sim" else "pixels"


def parse_worldmodel(spec: str) -> tuple[str, str]:
    backend, _, path = spec.partition(":")
    if not backend:
        raise ValueError(f"bad world model {spec!r}: expected BACKEND or BACKEND:PATH")
    return backend, path


def parse_arm(item: str) -> tuple[str, Arm]:
    name, sep, rest = item.partition("=")
    critic, at, wm = rest.partition("@")
    if not sep or not name or not critic or not at:
        raise ValueError(f"bad --arm {item!r}: expected NAME=CRITIC@BACKEND[:PATH]")
    backend, path = parse_worldmodel(wm)
    return name, Arm(critic, backend, path)


def with_model_defaults(
    arms: dict[str, Arm], arm_options: dict[str, dict[str, Any]], given: Any
) -> dict[str, dict[str, Any]]:
    """Each arm's options with its world model's own steering defaults (``steering_defaults``) beneath
    its ``--arm-set`` ones; steering options in ``given`` (set explicitly) keep the settings' value."""
    return {
        name: {
            **steering_defaults(arm.worldmodel, arm.worldmodel_path, given),
            **arm_options.get(name, {}),
        }
        for name, arm in arms.items()
    }
