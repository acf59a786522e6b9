"""Which re-plans decide an episode, and what the adaptive trigger can see of them beforehand (issue 19, item 3).

    python bench/replan_value.py --ics 120 130 --out bench/results/replan_value.json

``bench/fps_spread.py`` calls a re-plan informative when some but not all of its K candidates succeed
*within the chunk*: only the last re-plans of an episode can be. A grasp decided three chunks before the
success is invisible to it, which is why a trigger chosen on it lost episodes in the loop. Here each
re-plan's value is the episode's: along a base-policy episode (candidate 0 executed at every re-plan, the
policy seeded as the steering evaluation seeds it), for every re-plan ``r`` and candidate ``j`` of its K,
the episode is run again with ``j`` executed at ``r`` and the base policy everywhere else. Simulator and
seeds are deterministic, so the prefix before ``r`` is the base episode's; a re-plan is *decisive* when its
K forced episodes do not all end alike (a perfect critic could change the outcome there, given a base
policy afterwards: an upper bound on what steering at one re-plan can change).

``--prefix steered``: the prefix before ``r`` is steered instead (the embedded critic over the simulator
world model choosing at every earlier re-plan, as the loop would), so the re-plans judged are the ones a
steered episode visits, not a base episode's; then all K candidates are forced at ``r`` (candidate 0's
episode is no longer the reference one) and the reference episode, steered throughout, is recorded as
``steered_success`` with each re-plan's ``steered_choice``. The continuation after ``r`` is the base
policy in both modes (a steered one would cost a tournament per later re-plan of every forced episode).

Beside each re-plan's outcomes it records what a trigger knows before any world-model call: the FPS
spread over the whole chunk (what ``steering.skip_spread`` compares) and over the executed part, the
spread of the gripper command over the executed part, the re-plan index and the proprio state.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # this checkout's services, whichever is installed

_W: dict[str, Any] = {}
NOTES = {
    "base": "base-policy episodes; per re-plan the K forced episodes' outcomes (candidate j executed "
    "there, the base policy elsewhere; outcomes[0] is the base episode) and the trigger's features",
    "steered": "steered episodes; per re-plan the K forced episodes' outcomes (the prefix steered, "
    "candidate j executed there, the base policy after it) and the trigger's features",
}


def _load(policy_path: str, prefix: str) -> None:
    """Once per worker, on its first episode (a Pool initializer that raises is restarted forever)."""
    if _W:
        return
    import torch

    from services.experiments.protocol import max_steps_per_task
    from services.policy.factory import make_policy

    torch.set_num_threads(1)
    _W["policy"] = make_policy("diffusion", policy_path)
    _W["max_steps"] = max_steps_per_task(policy_path)
    if prefix == "steered":
        from services.common.settings import Settings
        from services.critic.factory import make_critic
        from services.worldmodel.sim import SimWorldModel

        wm = Settings().worldmodel
        _W["worldmodel"] = SimWorldModel(camera=wm.camera, size=wm.image_size, workers=0)
        _W["critic"] = make_critic("compact", str(REPO / "services/assets/critic"))


class _Drawn:
    """The policy the prefix's steerer sees: the N draws this re-plan already made (seeded as the
    base episode's), so steering chooses among the very K candidates the forced runs execute."""

    def __init__(self) -> None:
        self.samples: np.ndarray | None = None

    def sample(self, obs: Any, n: int) -> np.ndarray:
        assert self.samples is not None and len(self.samples) == n
        return self.samples


def _steered_choice(obs: Any, samples: np.ndarray, cands: np.ndarray, tail: np.ndarray | None) -> int:
    """The embedded steering core's pick among this re-plan's K candidates ``cands``."""
    import asyncio

    from services.orchestrator.steerer import Steerer, StepOptions

    if "steerer" not in _W:
        # A generous deadline: the labels must not depend on how busy the machine is.
        opts = StepOptions(num_samples=len(samples), num_candidates=len(cands), deadline_s=600.0)
        _W["drawn"] = _Drawn()
        _W["steerer"] = Steerer(_W["drawn"], _W["worldmodel"], _W["critic"], opts)
        _W["loop"] = asyncio.new_event_loop()
    _W["drawn"].samples = samples
    res = _W["loop"].run_until_complete(_W["steerer"].step(obs, previous=tail))
    if res.fallback:
        raise RuntimeError(f"the prefix's steering step fell back: {res.reason}")
    if res.candidates is None or not np.array_equal(res.candidates, cands):
        raise RuntimeError("the steering core's FPS kept other candidates than the forced runs'")
    return int(res.chosen_index)


def _keeps_tail() -> bool:
    from services.orchestrator.choice import wants_tail

    opt = _W["steerer"].options
    return wants_tail(opt.seam, opt.skip_carry)


def features(
    cands: np.ndarray,
    weights: np.ndarray,
    execute: int,
    samples: np.ndarray | None = None,
    gripper_dim: int = 3,
) -> dict[str, float]:
    """What a trigger can compute from the K candidates ``[K, H, D]`` (and the N ``samples`` they were
    kept from) before calling any model."""
    from services.orchestrator.selection import chunk_distances
    from services.orchestrator.trigger import draw_features, trigger_features

    # The learned trigger's own features (services/orchestrator/trigger.py), so a model fitted on these
    # reports sees in the server what it saw here.
    core = trigger_features(cands, weights, execute, 0, (gripper_dim,))
    spread = core["spread"]
    # How far the candidates move, in the spread's metric: a slow, fine motion's candidates can disagree
    # in proportion while their spread is small.
    motion = float(np.sqrt(np.sum((cands.mean(axis=0) * weights) ** 2)))
    k_d = chunk_distances(cands, weights)[np.triu_indices(len(cands), 1)]
    extra = {}
    if samples is not None:  # robust dispersion of the whole draw: the diameter FPS finds is its extremes
        dist = chunk_distances(samples, weights)
        n_p90 = np.percentile(dist[np.triu_indices(len(samples), 1)], 90)
        # n_p50 the server's own, for a model naming it
        extra = {"n_p50": round(draw_features(dist)["n_p50"], 4), "n_p90": round(float(n_p90), 4)}
    return {
        "spread_mean": round(float(k_d.mean()), 4),
        **extra,
        "spread": round(spread, 4),
        "spread_exec": round(core["spread_exec"], 4),
        "grip_spread": round(core["grip_spread"], 4),
        "motion": round(motion, 4),
        "spread_rel": round(spread / max(motion, 1e-6), 4),
    }


def episode(job: tuple[str, int, int, int, int, str, str]) -> dict[str, Any]:
    """One reference episode (base or steered) and its forced re-runs: per re-plan the features and the
    K episode outcomes."""
    from services.experiments.selectors import replan_seed
    from services.orchestrator.selection import dimension_weights, farthest_point_sample
    from services.sim.env import SimEnv
    from services.sim.rollout import EXECUTE_STEPS, run_episode

    task, ic, seed, n, k, policy_path, prefix = job
    _load(policy_path, prefix)
    policy, max_steps = _W["policy"], _W["max_steps"].get(task, 150)
    cache: dict[tuple[int, bytes], tuple[np.ndarray, dict[str, float]]] = {}
    drawn: dict[tuple[int, bytes], np.ndarray] = {}
    steered: dict[tuple[int, bytes], int] = {}  # the prefix's choice per re-plan, the same in every run
    seen: dict[int, dict[str, Any]] = {}

    def candidates(obs: Any) -> tuple[tuple[int, bytes], np.ndarray, dict[str, float]]:
        key = (int(obs.seq), np.asarray(obs.state, np.float64).tobytes())
        if key not in cache:  # the prefix before a forced re-plan is the reference's: sampled once
            samples = policy.sample(obs, n, seed=replan_seed(seed, ic, task, obs.seq))
            w = dimension_weights(samples.shape[2])
            cands = samples[farthest_point_sample(samples, k, w)]
            cache[key], drawn[key] = (cands, features(cands, w, EXECUTE_STEPS, samples)), samples
        return (key, *cache[key])

    def run(force: tuple[int, int] | None) -> bool:
        tail: list[np.ndarray | None] = [None]

        def choose(obs: Any) -> np.ndarray:
            key, cands, feats = candidates(obs)
            if force is not None and obs.seq >= force[0]:
                return cands[force[1]] if obs.seq == force[0] else cands[0]
            pick = 0
            if prefix == "steered":
                if key not in steered:
                    steered[key] = _steered_choice(obs, drawn[key], cands, tail[0])
                pick = steered[key]
                tail[0] = cands[pick][EXECUTE_STEPS:] if _keeps_tail() else None
            if force is None and obs.seq not in seen:
                state = np.asarray(obs.state, np.float64)
                seen[int(obs.seq)] = {
                    **feats,
                    "state": [round(float(x), 4) for x in (state[-1] if state.ndim == 2 else state)],
                    **({"steered_choice": pick} if prefix == "steered" else {}),
                }
            return cands[pick]

        env.set_initial_condition(ic)
        ep = run_episode(env, choose, execute_steps=EXECUTE_STEPS, max_steps=max_steps, seed=seed)
        return bool(ep.success)

    t0 = time.monotonic()
    env = SimEnv(task, ic, camera="corner", size=64)
    try:
        reference = run(None)
        replans = []
        for r in sorted(seen):
            # A base reference episode is candidate 0's forced one; a steered one is not.
            first = [reference] if prefix == "base" else [run((r, 0))]
            outcomes = first + [run((r, j)) for j in range(1, k)]
            replans.append({"replan": r, **seen[r], "outcomes": outcomes})
    finally:
        env.close()
    print(
        f"{task} ic {ic} seed {seed}: {len(replans)} re-plans, {prefix} {reference}, "
        f"decisive {sum(len(set(x['outcomes'])) > 1 for x in replans)}, {time.monotonic() - t0:.0f} s",
        file=sys.stderr,
        flush=True,
    )
    out = {"task": task, "ic": ic, "seed": seed, "replans": replans}
    if prefix == "base":
        return {**out, "success": reference}
    # "success" stays the base episode's meaning for the analysis tools: candidate 0 at every re-plan
    # is not run here, so the steered reference is recorded under its own name.
    return {**out, "steered_success": reference}


def main(argv: list[str] | None = None) -> int:
    from services.sim.tasks import DEFAULT_TASKS, sim_task

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="*", default=list(DEFAULT_TASKS), type=sim_task)
    p.add_argument("--ics", nargs=2, type=int, default=[120, 130], metavar=("START", "STOP"))
    p.add_argument("--seeds", nargs="*", type=int, default=[0])
    p.add_argument("--num-samples", type=int, default=100)
    p.add_argument("--num-candidates", type=int, default=5)
    p.add_argument("--policy", default="services/assets/policy")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument(
        "--prefix",
        choices=("base", "steered"),
        default="base",
        help="what chooses before the forced re-plan: candidate 0, or the embedded steering core",
    )
    p.add_argument("--out", default="bench/results/replan_value.json")
    args = p.parse_args(argv)
    if args.ics[0] >= args.ics[1] or args.num_candidates < 2 or args.workers < 1:
        p.error("--ics START STOP needs START < STOP; --num-candidates >= 2; --workers >= 1")

    jobs = [
        (t, ic, s, args.num_samples, args.num_candidates, args.policy, args.prefix)
        for t in args.tasks
        for ic in range(*args.ics)
        for s in args.seeds
    ]
    t0 = time.monotonic()
    with mp.get_context("spawn").Pool(args.workers) as pool:
        episodes = pool.map(episode, jobs, chunksize=1)
    report = {
        "command": "python " + " ".join(shlex.quote(a) for a in sys.argv),
        "note": NOTES[args.prefix],
        "prefix": args.prefix,
        "num_samples": args.num_samples,
        "num_candidates": args.num_candidates,
        "wall_s": round(time.monotonic() - t0, 1),
        "episodes": episodes,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report) + "\n")
    rows = [r for e in episodes for r in e["replans"]]
    decisive = [len(set(r["outcomes"])) > 1 for r in rows]
    print(f"{len(episodes)} episodes, {len(rows)} re-plans, {sum(decisive)} decisive", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
