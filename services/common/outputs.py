"""Where a command writes: made (or refused) before the work, so a long run never ends unable to save."""

from __future__ import annotations

import os
from pathlib import Path


def output_folder(path: str | Path, flag: str) -> str | None:
    """Make ``path`` (parents too) and check it is writable; ``None`` when it is, else one line naming
    ``flag`` for the command to print."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return f"{flag}: cannot make {p} ({exc.strerror or exc})"
    if not os.access(p, os.W_OK | os.X_OK):
        return f"{flag}: {p} is not writable"
    return None
