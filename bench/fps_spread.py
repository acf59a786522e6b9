"""How far apart the K candidates are, re-plan by re-plan, along base-policy episodes (issue 19, item 3):
the scale on which the adaptive trigger's ``steering.skip_spread`` must be chosen, and what a threshold
would skip that steering could have used.

    python bench/fps_spread.py                              # 8 tasks x 2 ICs; writes bench/results/fps_spread.json
    python bench/fps_spread.py --tasks push-v3 --ics 100 105

At each re-plan: the trained Diffusion Policy draws N chunks (seeded as the steering evaluation seeds
them), FPS keeps K, their spread is recorded (``services/orchestrator/choice.fps_spread``: the largest
pairwise distance in FPS's weighted metric), and the simulator rolls each of the K out from the exact
snapshot to count how many succeed. The robot executes candidate 0, the base draw: these are the
unsteered episodes. A re-plan is *informative* when some but not all of the K succeed (the only ones where
a perfect critic could change the outcome). For each threshold the report gives the share of re-plans it
would skip and the share of the informative ones among those skipped.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # this checkout's services, whichever is installed


def main(argv: list[str] | None = None) -> int:
    from services.sim.tasks import DEFAULT_TASKS, sim_task

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="*", default=list(DEFAULT_TASKS), type=sim_task)
    p.add_argument("--ics", nargs=2, type=int, default=[100, 102], metavar=("START", "STOP"))
    p.add_argument("--num-samples", type=int, default=100)
    p.add_argument("--num-candidates", type=int, default=5)
    p.add_argument("--policy", default="services/assets/policy")
    p.add_argument("--out", default="bench/results/fps_spread.json")
    args = p.parse_args(argv)

    import torch

    from services.experiments.protocol import max_steps_per_task
    from services.experiments.selectors import replan_seed
    from services.orchestrator.choice import fps_spread
    from services.orchestrator.selection import dimension_weights, farthest_point_sample
    from services.policy.factory import make_policy
    from services.sim.env import SimEnv
    from services.sim.rollout import EXECUTE_STEPS, run_episode
    from services.worldmodel.sim import SimWorldModel

    torch.set_num_threads(1)
    policy = make_policy("diffusion", args.policy)
    truth = SimWorldModel(camera="corner", size=32, workers=0)
    max_steps = max_steps_per_task(args.policy)
    n, k = args.num_samples, args.num_candidates
    rows: dict[str, list[dict[str, Any]]] = {}
    t0 = time.monotonic()
    for task in args.tasks:
        env = SimEnv(task, args.ics[0], camera="corner", size=64)
        rows[task] = []
        for ic in range(*args.ics):
            env.set_initial_condition(ic)

            def choose(obs: Any, task: str = task, ic: int = ic) -> tuple[np.ndarray, dict[str, np.ndarray]]:
                samples = policy.sample(obs, n, seed=replan_seed(0, ic, task, obs.seq))
                w = dimension_weights(samples.shape[2])
                cands = samples[farthest_point_sample(samples, k, w)]
                out = truth.predict_outcomes(obs, cands)
                return cands[0], {
                    "spread": np.float64(fps_spread(cands, w)),
                    "successes": np.int32(np.sum(out.success)),
                }

            ep = run_episode(
                env,
                choose,
                execute_steps=EXECUTE_STEPS,
                max_steps=max_steps.get(task, 150),
                frame_stride=EXECUTE_STEPS,
                seed=0,
            )
            for s, c in zip(ep.extras["spread"], ep.extras["successes"], strict=True):
                rows[task].append(
                    {"ic": ic, "spread": float(s), "successes": int(c), "episode_success": bool(ep.success)}
                )
            print(
                f"{task} ic {ic}: {len(ep.extras['spread'])} re-plans, success {bool(ep.success)}",
                file=sys.stderr,
            )
        env.close()
    truth.close()

    every = [r for rs in rows.values() for r in rs]
    spreads = np.asarray([r["spread"] for r in every])

    def q(xs: list[float]) -> dict[str, float]:
        a = np.percentile(np.asarray(xs), [10, 25, 50, 75, 90])
        return {f"p{p}": round(float(v), 4) for p, v in zip((10, 25, 50, 75, 90), a, strict=True)}

    def informative(r: dict[str, Any]) -> bool:
        return 0 < r["successes"] < k

    thresholds = sorted({round(float(np.percentile(spreads, p)), 3) for p in (5, 10, 25, 50)})
    report = {
        "command": "python " + " ".join(shlex.quote(a) for a in sys.argv),
        "note": "base-policy episodes (candidate 0 executed); spread in FPS's weighted metric (gripper weight "
        "0.5), with the chunk's horizon 32; informative: some but not all of the K candidates succeed",
        "num_samples": n,
        "num_candidates": k,
        "ics": args.ics,
        "wall_s": round(time.monotonic() - t0, 1),
        "all": {
            "replans": len(every),
            "spread": q(list(spreads)),
            "informative_share": round(sum(map(informative, every)) / len(every), 4),
        },
        "tasks": {
            t: {
                "replans": len(rs),
                "spread": q([r["spread"] for r in rs]),
                "informative_share": round(sum(map(informative, rs)) / len(rs), 4),
                "spread_informative_p50": round(
                    float(np.median([r["spread"] for r in rs if informative(r)])), 4
                )
                if any(map(informative, rs))
                else None,
            }
            for t, rs in rows.items()
        },
        "thresholds": {
            str(t): {
                "skipped_share": round(float(np.mean(spreads < t)), 4),
                "informative_among_skipped": round(
                    sum(informative(r) for r in every if r["spread"] < t) / max(1, int(np.sum(spreads < t))),
                    4,
                ),
            }
            for t in thresholds
        },
        "replans": rows,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps({k2: report[k2] for k2 in ("all", "thresholds")}, indent=1))
    for t, v in report["tasks"].items():
        print(
            t,
            v["replans"],
            v["spread"]["p10"],
            v["spread"]["p50"],
            v["spread"]["p90"],
            v["informative_share"],
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
