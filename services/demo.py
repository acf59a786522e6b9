"""``robocritic demo``: the main job on the embedded default.

Until the serving stack and the trained critic land, this runs the largest real end-to-end path there is,
in process: the trained Diffusion Policy on the default Meta-World tasks, the base policy against
best-of-K selection (N samples -> FPS to K -> the simulator as world model -> the candidate with the best
true outcome), on initial conditions the policy never saw.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from services.sim.tasks import DEFAULT_TASKS, EVAL_ICS


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true", help="1 initial condition x 1 seed per task (a few minutes)")
    p.add_argument("--out", default="reports/demo", help="report folder (JSON + plot)")
    p.add_argument("--workers", type=int, default=2, help="episode worker processes")


def run(args: argparse.Namespace, settings: Any) -> int:
    policy_dir = Path(settings.policy.path)
    if not (policy_dir / "config.json").is_file():
        print(f"robocritic demo: no trained policy at {policy_dir} (settings policy.path)", file=sys.stderr)
        return 2
    from services.policy.cli_eval import evaluate_and_report

    n_ics, seeds = (1, 1) if args.quick else (4, 2)
    eval_args = argparse.Namespace(tasks=list(DEFAULT_TASKS), ics=[EVAL_ICS.start, EVAL_ICS.start + n_ics],
                                   seeds=seeds, oracle_ics=None, oracle_seeds=None, workers=args.workers,
                                   quick=False)
    return evaluate_and_report(settings, eval_args, args.out, name="demo")
