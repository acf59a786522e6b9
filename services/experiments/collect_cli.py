"""``robocritic collect``: labelled policy rollouts for critic training (the paper's protocol: 50 initial
conditions x 5 seeds per task, execute 16 of 32, max steps 1.5x the mean demonstration length), recorded
in the dataset format with frames every ``--frame-stride`` control steps. ``--demos`` writes the scripted
demonstrations instead."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from services.common.outputs import output_folder
from services.sim.tasks import DEFAULT_TASKS, DEMO_ICS, FRAME_STRIDE, ROLLOUT_ICS, sim_task


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="data/rollouts", help="output folder (appended to if it exists)")
    p.add_argument("--tasks", nargs="*", default=list(DEFAULT_TASKS), type=sim_task)
    p.add_argument(
        "--ics",
        nargs=2,
        type=int,
        default=None,
        metavar=("START", "STOP"),
        help="initial conditions [START, STOP) (default: the rollout block, or the demo block with --demos)",
    )
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--first-seed", type=int, default=0, help="seeds are FIRST_SEED .. FIRST_SEED + SEEDS - 1")
    p.add_argument(
        "--frame-stride", type=int, default=FRAME_STRIDE, help="control steps between recorded frames"
    )
    p.add_argument("--workers", type=int, default=2)
    p.add_argument(
        "--demos", action="store_true", help="scripted-expert demonstrations instead of policy rollouts"
    )
    p.add_argument(
        "--branch",
        action="store_true",
        help="branch episodes: the K candidates of every re-plan rolled out from its snapshot "
        "(critic training data from the loop's own distribution; services/experiments/branches.py)",
    )
    p.add_argument(
        "--branch-follow",
        choices=("base", "best"),
        default="base",
        help="with --branch: the robot executes candidate 0 (base-policy states) or the candidate "
        "that did best (a perfect steerer's states)",
    )
    p.add_argument("--noise-sd", type=float, default=0.1, help="expert action noise (with --demos)")


def run(args: argparse.Namespace, settings: Any) -> int:
    from services.episodes.store import EpisodeStore

    out = Path(args.out)
    if problem := output_folder(out, "--out"):
        print(f"robocritic collect: {problem}", file=sys.stderr)
        return 2
    t0 = time.monotonic()
    if args.demos:
        from services.sim.experts import collect_demos

        ics = range(*args.ics) if args.ics else DEMO_ICS
        collect_demos(out, tasks=args.tasks, ics=ics, noise_sd=args.noise_sd)
    else:
        if not (Path(settings.policy.path) / "config.json").is_file():
            print(
                f"robocritic collect: no policy checkpoint at {settings.policy.path} (policy.path)",
                file=sys.stderr,
            )
            return 2
        from services.experiments.protocol import DEFAULT_MAX_STEPS, max_steps_per_task
        from services.experiments.runner import RunSpec, jobs_for, run_jobs

        ics = range(*args.ics) if args.ics else ROLLOUT_ICS
        st = settings.steering
        options: dict[str, Any] = {"execute_steps": st.execute_steps}
        if args.branch:
            options.update(
                num_samples=st.num_samples,
                num_candidates=st.num_candidates,
                gripper_dims=tuple(st.gripper_dims),
                gripper_weight=st.gripper_weight,
            )
        spec = RunSpec(
            policy_path=settings.policy.path,
            selector="branch" if args.branch else "base",
            options=options,
            max_steps=max_steps_per_task(settings.policy.path),
            default_max_steps=DEFAULT_MAX_STEPS,
            camera=settings.worldmodel.camera,
            size=settings.worldmodel.image_size,
            frame_stride=args.frame_stride,
            record_dir=str(out),
            kind="branch" if args.branch else "rollout",
            branch_follow=args.branch_follow,
        )
        run_jobs(
            spec,
            jobs_for(args.tasks, ics, range(args.first_seed, args.first_seed + args.seeds)),
            args.workers,
            desc="collect",
        )
    wall = time.monotonic() - t0
    store = EpisodeStore(out)
    counts: dict[str, dict[str, int]] = {}
    for m in store:
        c = counts.setdefault(m.task, {"success": 0, "failure": 0})
        c["success" if m.success else "failure"] += 1
    print(json.dumps({"out": str(out), "wall_s": round(wall, 1), "episodes": counts}, indent=1))
    return 0
