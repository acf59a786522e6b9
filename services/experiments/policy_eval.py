"""``robocritic policy eval``: base success per task (± standard error over seeds) and best-of-K oracle
success, on initial conditions the policy never saw. Writes ``policy_baseline.json`` and a bar chart."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

from services.common.outputs import output_folder
from services.sim.tasks import DEFAULT_TASKS, EVAL_ICS, sim_task


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--tasks", nargs="*", default=list(DEFAULT_TASKS), type=sim_task)
    p.add_argument(
        "--ics",
        nargs=2,
        type=int,
        default=[EVAL_ICS.start, EVAL_ICS.stop],
        metavar=("START", "STOP"),
        help="initial conditions [START, STOP) (default: the evaluation block, unseen by the policy)",
    )
    p.add_argument("--seeds", type=int, default=5, help="policy seeds per initial condition (the paper: 5)")
    p.add_argument(
        "--oracle-ics",
        type=int,
        default=None,
        help="run the oracle on only the first this-many ICs (it simulates K candidates per re-plan)",
    )
    p.add_argument("--oracle-seeds", type=int, default=None, help="seeds for the oracle (default: --seeds)")
    p.add_argument("--workers", type=int, default=2, help="episode worker processes")
    p.add_argument("--out", default="bench/results", help="folder for policy_baseline.json / .png")
    p.add_argument("--quick", action="store_true", help="2 ICs x 2 seeds per task")


def evaluate(
    settings: Any,
    tasks: list[str],
    ics: range,
    seeds: int,
    oracle_ics: range,
    oracle_seeds: int,
    workers: int,
) -> dict[str, Any]:
    from services.experiments.protocol import DEFAULT_MAX_STEPS, max_steps_per_task
    from services.experiments.runner import RunSpec, jobs_for, run_jobs
    from services.experiments.success import finite_or_none, success_table

    st = settings.steering
    options = {
        "num_samples": st.num_samples,
        "num_candidates": st.num_candidates,
        "execute_steps": st.execute_steps,
        "gripper_dims": tuple(st.gripper_dims),
        "gripper_weight": st.gripper_weight,
    }
    max_steps = max_steps_per_task(settings.policy.path)
    common = dict(
        policy_path=settings.policy.path,
        options=options,
        max_steps=max_steps,
        default_max_steps=DEFAULT_MAX_STEPS,
        camera=settings.worldmodel.camera,
        size=settings.worldmodel.image_size,
    )
    t0 = time.monotonic()
    base = run_jobs(
        RunSpec(selector="base", **common), jobs_for(tasks, ics, range(seeds)), workers, desc="base"
    )
    t_base = time.monotonic() - t0
    oracle = run_jobs(
        RunSpec(selector="oracle", **common),
        jobs_for(tasks, oracle_ics, range(oracle_seeds)),
        workers,
        desc="oracle",
    )
    t_oracle = time.monotonic() - t0 - t_base
    bt, ot = success_table(base), success_table(oracle)
    out: dict[str, Any] = {"tasks": {}, "mean": {}}
    for t in tasks:
        out["tasks"][t] = {
            "base_success": bt[t]["success"],
            "base_se": finite_or_none(bt[t]["se"]),
            "oracle_success": ot[t]["success"],
            "oracle_se": finite_or_none(ot[t]["se"]),
            "episodes": bt[t]["episodes"],
            "oracle_episodes": ot[t]["episodes"],
            "max_steps": max_steps.get(t, DEFAULT_MAX_STEPS),
        }
    n = len(tasks)
    out["mean"] = {
        "base_success": sum(bt[t]["success"] for t in tasks) / n,
        "oracle_success": sum(ot[t]["success"] for t in tasks) / n,
    }
    # The oracle's own base rate on its (smaller) IC subset, so the headroom compares like with like.
    sub = [r for r in base if r.ic in oracle_ics and r.seed < oracle_seeds]
    if sub:
        st_sub = success_table(sub)
        out["mean"]["base_success_on_oracle_subset"] = sum(st_sub[t]["success"] for t in tasks) / n
    out["protocol"] = {
        "ics": [ics.start, ics.stop],
        "seeds": seeds,
        "oracle_ics": [oracle_ics.start, oracle_ics.stop],
        "oracle_seeds": oracle_seeds,
        "num_samples": st.num_samples,
        "num_candidates": st.num_candidates,
        "horizon": st.horizon,
        "execute_steps": st.execute_steps,
    }
    out["wall_s"] = {"base": round(t_base, 1), "oracle": round(t_oracle, 1)}
    return out


def plot(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    tasks = list(result["tasks"])
    x = np.arange(len(tasks) + 1)
    base = [result["tasks"][t]["base_success"] for t in tasks] + [result["mean"]["base_success"]]
    se = [result["tasks"][t]["base_se"] or 0.0 for t in tasks] + [0.0]
    orc = [result["tasks"][t]["oracle_success"] for t in tasks] + [result["mean"]["oracle_success"]]
    fig, ax = plt.subplots(figsize=(9, 4))
    ax.bar(x - 0.2, base, 0.4, yerr=np.nan_to_num(se), capsize=3, label="base policy")
    ax.bar(x + 0.2, orc, 0.4, label="oracle best-of-K")
    ax.set_xticks(x, [t.replace("-v3", "") for t in tasks] + ["mean"], rotation=20)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate")
    ax.set_title("Diffusion Policy on Meta-World: base vs best-of-K oracle")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def print_table(result: dict[str, Any]) -> None:
    print(f"{'task':28s} {'base':>7s} {'± se':>6s} {'oracle':>7s} {'episodes':>9s}")
    for t, r in result["tasks"].items():
        se = f"{r['base_se']:6.3f}" if r["base_se"] is not None else f"{'-':>6s}"
        print(f"{t:28s} {r['base_success']:7.3f} {se} {r['oracle_success']:7.3f} {r['episodes']:9d}")
    m = result["mean"]
    print(f"{'mean':28s} {m['base_success']:7.3f} {'':6s} {m['oracle_success']:7.3f}")


def evaluate_and_report(
    settings: Any, args: argparse.Namespace, out: str, name: str = "policy_baseline"
) -> int:
    ics = range(*args.ics)
    seeds = args.seeds
    if args.quick:
        ics, seeds = range(ics.start, ics.start + 2), 2
    n_oracle = args.oracle_ics if args.oracle_ics else len(ics)
    oracle_ics = range(ics.start, ics.start + min(n_oracle, len(ics)))
    oracle_seeds = args.oracle_seeds if args.oracle_seeds else seeds
    result = evaluate(settings, list(args.tasks), ics, seeds, oracle_ics, oracle_seeds, args.workers)
    result["command"] = "robocritic " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / f"{name}.json").write_text(json.dumps(result, indent=1) + "\n")
    plot(result, out_dir / f"{name}.png")
    print_table(result)
    print(f"wrote {out_dir / (name + '.json')} and .png", file=sys.stderr)
    return 0


def run(args: argparse.Namespace, settings: Any) -> int:
    if not (Path(settings.policy.path) / "config.json").is_file():
        print(
            f"robocritic policy eval: no policy checkpoint at {settings.policy.path} (policy.path)",
            file=sys.stderr,
        )
        return 2
    if len(range(*args.ics)) < 1 or args.seeds < 1:
        print("robocritic policy eval: --ics must be a non-empty range and --seeds >= 1", file=sys.stderr)
        return 2
    if problem := output_folder(args.out, "--out"):
        print(f"robocritic policy eval: {problem}", file=sys.stderr)
        return 2
    return evaluate_and_report(settings, args, args.out)
