"""Meta-World (MuJoCo) simulation: tasks, env wrapper with exact snapshots, experts, episodes on disk.

MuJoCo picks its GL backend when it is first imported, and importing ``metaworld`` imports it, so the
default is set here: every ``services.sim.*`` import runs this file before any submodule touches mujoco.
``egl`` works headless with Mesa; ``MUJOCO_GL=osmesa`` (apt ``libosmesa6``) is the fallback and renders
identical frames, only slower. A value already in the environment wins.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
