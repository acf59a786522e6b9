"""Scripted-expert demonstrations: Meta-World's hand-written policies plus Gaussian action noise.

The experts read the goal from the observation, which is why the env comes from MT1 (fully observed),
not ML1. Noise makes the demos cover small deviations the learned policy will meet; sd 0.1 keeps the
experts' success near 1.0 on the default tasks (door-open is the weakest: the expert can push past
the handle).
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Iterator

import numpy as np

from services.episodes.episode import Episode
from services.episodes.store import EpisodeWriter
from services.sim.env import SimEnv
from services.sim.rollout import EpisodeRecorder
from services.sim.tasks import DEFAULT_TASKS, DEMO_ICS, FRAME_STRIDE, sim_task

NOISE_SD = 0.1
MAX_DEMO_STEPS = 200
POST_SUCCESS_STEPS = 10  # two frame strides past the first success, so demos end on a settled goal


def expert_policy(task: str):
    """A fresh scripted policy for ``task`` (``.get_action(state) -> action [4]``)."""
    from metaworld.policies import ENV_POLICY_MAP

    try:
        return ENV_POLICY_MAP[task]()
    except KeyError:
        raise KeyError(f"no scripted expert for {task!r}") from None


def demo_seed(ic: int, base_seed: int = 0) -> int:
    """Noise seed of the demo at ``ic``: deterministic, distinct per ic, recorded in the index."""
    return base_seed * 1_000_003 + int(ic)


def run_expert(
    env: SimEnv,
    *,
    noise_sd: float = NOISE_SD,
    seed: int = 0,
    max_steps: int = MAX_DEMO_STEPS,
    post_success_steps: int = POST_SUCCESS_STEPS,
    frame_stride: int = FRAME_STRIDE,
    record_frames: bool = True,
    kind: str = "demo",
) -> Episode:
    """One noisy expert episode from ``env``'s initial condition."""
    policy = expert_policy(env.task)
    rng = np.random.default_rng(seed)
    rec = EpisodeRecorder(env, frame_stride=frame_stride, record_frames=record_frames)
    state = rec.reset()
    with warnings.catch_warnings():
        # The scripted policies warn when a gain saturates; the env clips, so the warning is noise.
        warnings.simplefilter("ignore", UserWarning)
        while rec.steps < max_steps:
            action = np.asarray(policy.get_action(state), dtype=np.float64)
            if noise_sd > 0:
                action = action + rng.normal(0.0, noise_sd, size=action.shape)
            state, _, _ = rec.step(np.clip(action, -1.0, 1.0))
            if rec.first_success is not None and rec.steps >= rec.first_success + post_success_steps:
                break
    return rec.finish(seed=seed, kind=kind, meta={"noise_sd": float(noise_sd)})


def iter_demos(
    task: str,
    ics: Iterable[int] = DEMO_ICS,
    *,
    camera: str = "corner",
    size: int = 128,
    base_seed: int = 0,
    **kwargs,
) -> Iterator[Episode]:
    env: SimEnv | None = None
    try:
        for ic in ics:
            if env is None:
                env = SimEnv(task, ic, camera=camera, size=size)
            else:
                env.set_initial_condition(ic)
            yield run_expert(env, seed=demo_seed(ic, base_seed), **kwargs)
    finally:
        if env is not None:
            env.close()


def collect_demos(
    out_dir: str,
    tasks: Iterable[str] = DEFAULT_TASKS,
    ics: Iterable[int] = DEMO_ICS,
    **kwargs,
) -> dict[str, float]:
    """Writes the demos of every task to ``out_dir``; returns the success rate per task."""
    writer = EpisodeWriter(out_dir)
    ics = list(ics)
    rates = {}
    for task in tasks:
        wins = 0
        for ep in iter_demos(task, ics, **kwargs):
            writer.append(ep)
            wins += ep.success
        rates[task] = wins / max(1, len(ics))
    return rates


def main(argv: list[str] | None = None) -> None:
    import argparse

    p = argparse.ArgumentParser(description="Write noisy scripted-expert demos (docs/dataset.md format).")
    p.add_argument("out_dir")
    p.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS), type=sim_task)
    p.add_argument(
        "--ics", type=int, nargs=2, default=(DEMO_ICS.start, DEMO_ICS.stop), metavar=("START", "STOP")
    )
    p.add_argument("--noise-sd", type=float, default=NOISE_SD)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--camera", default="corner")
    a = p.parse_args(argv)
    rates = collect_demos(
        a.out_dir, a.tasks, range(*a.ics), noise_sd=a.noise_sd, size=a.size, camera=a.camera
    )
    for task, rate in rates.items():
        print(f"{task}: success {rate:.2f}")


if __name__ == "__main__":
    main()
