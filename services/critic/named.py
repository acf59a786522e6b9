"""``--critic [NAME=]CKPT`` arguments, shared by the commands that compare several critics side by side."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path


def is_critic_folder(path: str | Path) -> bool:
    """A compact checkpoint (config.json) or an ensemble of them (ensemble.json)."""
    return any((Path(path) / f).is_file() for f in ("config.json", "ensemble.json"))


def parse_named(items: Sequence[str], first: str = "full") -> dict[str, str]:
    """NAME=CKPT pairs in order; a bare CKPT is named ``first`` (first item) or ``criticN``. Raises
    ValueError naming the argument when a name is empty, repeated, or a checkpoint has no config.json
    (ensemble.json for an ensemble)."""
    out: dict[str, str] = {}
    for i, item in enumerate(items):
        name, sep, path = item.partition("=")
        if not sep:
            name, path = (first if i == 0 else f"critic{i + 1}"), item
        if not name or not path or name in out:
            raise ValueError(f"--critic: expected [NAME=]CKPT with distinct names, got {item!r}")
        out[name] = path
    for name, path in out.items():
        if not is_critic_folder(path):
            raise ValueError(f"--critic {name}: no checkpoint at {path}")
    return out
