"""The default Meta-World task list and the initial-condition (``ic``) numbering.

The five tasks mirror the paper's RoboCasa atomic task types (push an object, pull a lever, use a tool,
pick and place, fit a part) and were chosen where the embedded Diffusion Policy's base success lies in
the 20-80% band that leaves steering headroom both ways: drawer-open, door-open and button-press were
first picks but the policy solves them 90-100% of the time (docs/testbed.md). Change ``DEFAULT_TASKS``
to change the whole suite.

Initial conditions
------------------
An ``ic`` is one global, non-negative integer per task::

    block = ic // 50    ->  metaworld.MT1(task, seed=block)
    index = ic % 50     ->  .train_tasks[index]

``MT1(task, seed)`` draws 50 fixed goals/object placements from a seeded RNG, so every ``ic`` names one
reproducible start, and different blocks give fresh starts beyond the 50 of one benchmark. The splits
below keep the policy's demonstrations, the critic's training rollouts and the steering evaluation on
disjoint initial conditions.
"""

from __future__ import annotations

import argparse
import functools
from dataclasses import dataclass

DEFAULT_TASKS: tuple[str, ...] = (
    "push-v3",
    "lever-pull-v3",
    "hammer-v3",
    "pick-place-wall-v3",
    "assembly-v3",
)

# Natural-language instructions for critic prompts; the critic sees these, not the Meta-World names.
TASK_DESCRIPTIONS: dict[str, str] = {
    "drawer-open-v3": "open the drawer",
    "door-open-v3": "open the door",
    "button-press-topdown-v3": "press the button down from above",
    "push-v3": "push the puck to the goal",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "shelf-place-v3": "pick up the block and place it on the shelf",
    "coffee-push-v3": "push the mug under the coffee machine",
    "lever-pull-v3": "pull the lever up",
    "assembly-v3": "pick up the nut and fit it over the peg",
    "hammer-v3": "hammer the nail into the wall",
    "pick-place-wall-v3": "pick up the puck and place it at the goal behind the wall",
}

ICS_PER_BLOCK = 50  # MT1 always makes 50 train tasks per (task, seed)

DEMO_ICS = range(0, 50)  # policy demonstrations
ROLLOUT_ICS = range(50, 100)  # rollouts for critic training, unseen by the policy
EVAL_ICS = range(100, 150)  # steering evaluation, unseen by both

# Meta-World controls at 80 Hz (timestep 0.0025 s x frame_skip 5). A frame every 5 steps is 16 Hz, so
# 4 strides = 0.25 s and 16 strides = 1 s, the time scale of the critic's frame offsets.
CONTROL_HZ = 80
FRAME_STRIDE = 5


@dataclass(frozen=True)
class InitialCondition:
    task: str
    ic: int

    @property
    def block(self) -> int:
        return self.ic // ICS_PER_BLOCK

    @property
    def index(self) -> int:
        return self.ic % ICS_PER_BLOCK


def describe(task: str) -> str:
    """The instruction for ``task``; unknown tasks fall back to their name without the version suffix."""
    if task in TASK_DESCRIPTIONS:
        return TASK_DESCRIPTIONS[task]
    return task.rsplit("-v", 1)[0].replace("-", " ")


def sim_task(name: str) -> str:
    """``--tasks``' argparse type where the task is simulated: a Meta-World v3 environment, refused on the
    command line before any episode starts (a worker would fail on it minutes in)."""
    import metaworld

    if name not in metaworld.ALL_V3_ENVIRONMENTS:
        raise argparse.ArgumentTypeError(f"unknown task {name!r}: not a Meta-World v3 environment")
    return name


def split_ic(ic: int) -> tuple[int, int]:
    """``(block, index)`` of a global initial-condition id."""
    if ic < 0:
        raise ValueError(f"ic must be >= 0, got {ic}")
    return divmod(int(ic), ICS_PER_BLOCK)


@functools.lru_cache(maxsize=32)
def benchmark(task: str, block: int):
    """The ``metaworld.MT1`` for one block (~0.5-0.7 s to build: it resets a fresh env 50 times)."""
    import metaworld

    return metaworld.MT1(task, seed=block)


def metaworld_task(task: str, ic: int):
    """The ``metaworld.Task`` to pass to ``env.set_task`` for this initial condition."""
    block, index = split_ic(ic)
    return benchmark(task, block).train_tasks[index]
