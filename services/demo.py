"""``robocritic demo``: the main job on the embedded default.

Until the serving stack lands this runs in process: the trained Diffusion Policy on the default Meta-World
tasks, base policy against best-of-K selection through the steering core with the simulator world model.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true", help="a small configuration that finishes in minutes")
    p.add_argument("--out", default="reports/demo", help="report folder")


def run(args: argparse.Namespace, settings: Any) -> int:
    policy_dir = Path(settings.policy.path)
    if not (policy_dir / "config.json").is_file():
        print(f"robocritic demo: no trained policy at {policy_dir} (settings policy.path); the embedded default "
              "policy has not been committed yet at this revision.", file=sys.stderr)
        return 2
    from services.policy.cli_eval import evaluate_and_report

    return evaluate_and_report(settings, quick=args.quick, out=args.out)
