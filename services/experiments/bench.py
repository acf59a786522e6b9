"""Cost figures of the simulation testbed: ``python -m services.experiments.bench [--demos N]``.

Prints render time, stepping rate, snapshot/restore cost, SimWorldModel latency (K=5, H=32) in-process
and pooled, and noisy-expert success per default task. Run with OMP_NUM_THREADS=1 on an idle machine;
other load on the cores shows up directly in these numbers.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from services.common.types import Observation
from services.sim.env import SimEnv
from services.sim.experts import iter_demos
from services.sim.tasks import DEFAULT_TASKS, sim_task
from services.worldmodel.sim import SimWorldModel


def _timeit(fn, n: int) -> float:
    fn()
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n


def env_costs(task: str, size: int) -> dict[str, float]:
    rng = np.random.default_rng(0)
    with SimEnv(task, 100, size=size) as env:
        env.reset()
        acts = rng.uniform(-1, 1, (500, 4))
        t = time.perf_counter()
        for a in acts:
            env.step(a)
        steps_per_s = len(acts) / (time.perf_counter() - t)
        snap = env.snapshot()
        return {
            "render_ms": 1e3 * _timeit(env.render, 50),
            "steps_per_s": steps_per_s,
            "snapshot_us": 1e6 * _timeit(env.snapshot, 2000),
            "restore_us": 1e6 * _timeit(lambda: env.restore(snap), 2000),
            "reset_ms": 1e3 * _timeit(env.reset, 20),
        }


def worldmodel_latency(task: str, size: int, workers: int, k: int = 5, h: int = 32, n: int = 20) -> dict:
    rng = np.random.default_rng(0)
    with SimEnv(task, 100, size=size) as env:
        env.reset()
        for _ in range(20):
            env.step(rng.uniform(-1, 1, 4))
        obs = Observation(task=task, state=np.zeros(39, np.float32), extras={"sim_state": env.snapshot()})
    cands = rng.uniform(-1, 1, (k, h, 4)).astype(np.float32)
    t = time.perf_counter()
    with SimWorldModel(size=size, workers=workers) as wm:
        wm.warmup(task, 100)
        start_s = time.perf_counter() - t
        ts = []
        for _ in range(n):
            t = time.perf_counter()
            wm.predict(obs, cands)
            ts.append(time.perf_counter() - t)
    return {"start_s": start_s, "p50_ms": 1e3 * float(np.median(ts)), "min_ms": 1e3 * min(ts)}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--demos", type=int, default=50, help="expert demos per task (ic 0..N-1)")
    p.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS), type=sim_task)
    a = p.parse_args(argv)
    print(f"cores {os.cpu_count()}, load average {os.getloadavg()[0]:.2f}, size {a.size}")
    for task in a.tasks:
        c = env_costs(task, a.size)
        print(f"{task:26s} " + "  ".join(f"{k} {v:.1f}" for k, v in c.items()))
    for workers in (0, 1, 2):
        r = worldmodel_latency("push-v3", a.size, workers)
        print(
            f"SimWorldModel push-v3 K=5 H=32 workers={workers}: "
            + "  ".join(f"{k} {v:.2f}" for k, v in r.items())
        )
    for task in a.tasks:
        eps = list(iter_demos(task, range(a.demos), size=a.size, record_frames=False))
        first = [e.first_success_step for e in eps if e.success]
        print(
            f"expert {task:26s} success {np.mean([e.success for e in eps]):.2f} over {len(eps)}"
            f"  first success median {np.median(first) if first else float('nan'):.0f} steps"
        )


if __name__ == "__main__":
    main()
