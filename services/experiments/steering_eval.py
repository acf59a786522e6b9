"""``robocritic eval steering``: the steering loop in process (policy -> FPS -> world model -> critic) on
held-out initial conditions, against the base policy and the best-of-K oracle, with the same initial
conditions and seeds for every selector (the policy's noise is a function of episode seed, initial
condition and re-plan index, so all selectors face the same samples at their first re-plan).

Each steered arm is a critic and a world model: the simulator (its robots send their snapshot) or a
learned one such as ``framepred`` (its robots send only frames and the observation vector, as a real
robot does). With a learned world model, the harness still simulates each step's K candidates from its
own snapshot to know their true outcomes, for the diagnostics only (``--no-diagnostics`` skips it).

Reports success per task (± standard error over seeds), critic efficiency ``(steered - base) / (oracle -
base)``, and selection diagnostics per critic: when exactly one of the K candidates succeeds, how often
the critic picks it (chance is 1/K); when some but not all succeed, how often it picks a successful one;
and top-1 agreement with the oracle's order; step latency p50/p95 and fallbacks per arm. Writes
``NAME.json`` and a bar chart.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

from services.common.outputs import output_folder
from services.critic.named import is_critic_folder, parse_named
from services.experiments.arms import Arm, parse_arm, parse_worldmodel, with_model_defaults
from services.experiments.option_report import ARM_OPTIONS, parse_arm_set
from services.sim.tasks import DEFAULT_TASKS, EVAL_ICS, sim_task


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--tasks", nargs="*", default=list(DEFAULT_TASKS), type=sim_task)
    p.add_argument(
        "--ics",
        nargs=2,
        type=int,
        default=[EVAL_ICS.start, EVAL_ICS.start + 10],
        metavar=("START", "STOP"),
        help="initial conditions [START, STOP) (default: the first 10 of the evaluation block)",
    )
    p.add_argument("--seeds", type=int, default=2, help="policy seeds per initial condition")
    p.add_argument(
        "--critic",
        action="append",
        default=[],
        metavar="NAME=PATH",
        help="a compact critic to steer with (with --worldmodel's world model); repeatable (default: "
        "full=settings critic.path, plus success_only=data/critic_success_only and "
        "branch=data/critic_branch where they exist, unless --arm is given)",
    )
    p.add_argument(
        "--worldmodel",
        default="sim",
        metavar="BACKEND[:PATH]",
        help="the world model --critic arms steer with: sim (the simulator, from the robot's snapshot) "
        "or a learned one, e.g. framepred or framepred:PATH (pixels-only robots)",
    )
    p.add_argument(
        "--arm",
        action="append",
        default=[],
        metavar="NAME=CRITIC@BACKEND[:PATH]",
        help="a steered arm with its own critic and world model, e.g. "
        "learned=services/assets/critic@framepred; repeatable",
    )
    p.add_argument(
        "--arm-set",
        action="append",
        default=[],
        metavar="NAME.KEY=VALUE",
        help=f"a steering option for one arm only ({', '.join(ARM_OPTIONS)}), e.g. trigger.skip_spread=0.5; "
        "repeatable. The other arms keep the settings' (--set steering.KEY=VALUE); skip_score needs "
        "--set steering.skip_model=PATH",
    )
    p.add_argument("--no-oracle", action="store_true", help="skip the best-of-K oracle")
    p.add_argument(
        "--no-diagnostics",
        action="store_true",
        help="learned world models: skip simulating each step's candidates for the selection "
        "diagnostics (saves the simulator's time)",
    )
    p.add_argument("--workers", type=int, default=2, help="episode worker processes")
    p.add_argument("--out", default="bench/results", help="folder for the report")
    p.add_argument("--name", default="steering_eval", help="report file name (NAME.json, NAME.png)")


def _arms(args: argparse.Namespace, settings: Any) -> dict[str, Arm]:
    backend, path = parse_worldmodel(args.worldmodel)
    arms = dict(parse_arm(a) for a in args.arm)
    if args.critic or not arms:
        items = list(args.critic) or [f"full={settings.critic.path}"] + [
            f"{name}={p}"
            for name, p in (("success_only", "data/critic_success_only"), ("branch", "data/critic_branch"))
            if is_critic_folder(p)
        ]
        for name, critic in parse_named(items).items():
            if name in arms:
                raise ValueError(f"arm {name!r} is given twice")
            arms[name] = Arm(critic, backend, path)
    from services.worldmodel.factory import available_backends

    known = available_backends()
    for name, arm in arms.items():
        if not is_critic_folder(arm.critic):
            raise ValueError(f"arm {name!r}: no critic at {arm.critic}")
        if arm.worldmodel not in known:
            raise ValueError(f"arm {name!r}: unknown world model backend {arm.worldmodel!r}; known: {known}")
        if arm.worldmodel_path and not Path(arm.worldmodel_path).exists():
            raise ValueError(f"arm {name!r}: no world model at {arm.worldmodel_path}")
    return arms


def diagnostics(results: list[Any], k: int) -> dict[str, Any]:
    one = [s for r in results for c, s in zip(r.cand_successes, r.chosen_success, strict=True) if c == 1]
    mixed = [s for r in results for c, s in zip(r.cand_successes, r.chosen_success, strict=True) if 0 < c < k]
    top1 = [rank == 0 for r in results for c, rank in zip(r.cand_successes, r.chosen_rank, strict=True)]
    return {
        "exactly_one_success_steps": len(one),
        "picks_the_one_success": (sum(one) / len(one)) if one else None,
        "chance": 1.0 / k,
        "mixed_steps": len(mixed),
        "picks_a_success_when_mixed": (sum(mixed) / len(mixed)) if mixed else None,
        "top1_agreement_with_oracle": (sum(top1) / len(top1)) if top1 else None,
        "replans": len(top1),
    }


def evaluate(
    settings: Any,
    tasks: list[str],
    ics: range,
    seeds: int,
    arms: dict[str, Arm],
    oracle: bool,
    workers: int,
    diagnose: bool = True,
    arm_options: dict[str, dict[str, Any]] | None = None,
) -> dict[str, Any]:
    import numpy as np

    from services.experiments.option_report import option_summary
    from services.experiments.protocol import DEFAULT_MAX_STEPS, max_steps_per_task
    from services.experiments.runner import RunSpec, jobs_for, run_jobs
    from services.experiments.success import finite_or_none, success_table
    from services.sim.rollout import ROBOT_SENDS

    st = settings.steering
    options = {
        "num_samples": st.num_samples,
        "num_candidates": st.num_candidates,
        "execute_steps": st.execute_steps,
        "gripper_dims": tuple(st.gripper_dims),
        "gripper_weight": st.gripper_weight,
        "debias": st.debias,
        "skip_spread": st.skip_spread,
        "skip_score": st.skip_score,
        "skip_carry": st.skip_carry,
        "trigger_k": st.trigger_k,
        "skip_budget": st.skip_budget,
        "switch_delta": st.switch_delta,
        "anytime": st.anytime,
        "seam": st.seam,
        "seam_weight": st.seam_weight,
    }
    arm_options = arm_options or {}
    common = dict(
        policy_path=settings.policy.path,
        options=options,
        max_steps=max_steps_per_task(settings.policy.path),
        default_max_steps=DEFAULT_MAX_STEPS,
        camera=settings.worldmodel.camera,
        size=settings.worldmodel.image_size,
    )
    jobs = jobs_for(tasks, ics, range(seeds))
    runs: dict[str, list[Any]] = {}
    wall: dict[str, float] = {}
    plan: list[tuple[str, RunSpec]] = [("base", RunSpec(selector="base", **common))]
    if oracle:
        plan.append(("oracle", RunSpec(selector="oracle", **common)))
    for name, arm in arms.items():
        own = {**common, "options": {**options, **arm_options.get(name, {})}}
        if own["options"]["skip_score"] > 0:
            own["skip_model"] = st.skip_model
        plan.append(
            (
                name,
                RunSpec(
                    selector="critic",
                    critic_backend=settings.critic.backend,
                    critic_path=arm.critic,
                    worldmodel_backend=arm.worldmodel,
                    worldmodel_path=arm.worldmodel_path,
                    robot=arm.robot,
                    diagnose=diagnose,
                    **own,
                ),
            )
        )
    for name, spec in plan:
        t0 = time.monotonic()
        runs[name] = run_jobs(spec, jobs, workers, desc=name)
        wall[name] = round(time.monotonic() - t0, 1)
    tables = {name: success_table(res) for name, res in runs.items()}
    out: dict[str, Any] = {"tasks": {}, "mean": {}, "se": {}}
    for t in tasks:
        row: dict[str, Any] = {name: tables[name][t]["success"] for name in runs}
        row.update({f"{name}_se": finite_or_none(tables[name][t]["se"]) for name in runs})
        row["episodes"] = tables["base"][t]["episodes"]
        out["tasks"][t] = row
    out["mean"] = {name: sum(tables[name][t]["success"] for t in tasks) / len(tasks) for name in runs}
    out["se"] = {name: finite_or_none(mean_se(res, tasks)) for name, res in runs.items()}
    out["episodes"] = len(jobs)
    m = out["mean"]
    if "oracle" in m:
        gap = m["oracle"] - m["base"]
        out["critic_efficiency"] = {name: ((m[name] - m["base"]) / gap if gap > 0 else None) for name in arms}
    k = st.num_candidates
    out["diagnostics"] = {
        name: diagnostics(runs[name], k)
        for name in runs
        if name != "base" and any(r.cand_successes for r in runs[name])
    }
    out["latency_ms"] = {}
    for name in arms:
        steps = np.asarray([v for r in runs[name] for v in r.step_ms], dtype=np.float64)
        fallbacks = sum(r.fallbacks for r in runs[name])
        out["latency_ms"][name] = {
            "p50": float(np.percentile(steps, 50)) if len(steps) else None,
            "p95": float(np.percentile(steps, 95)) if len(steps) else None,
            "steps": int(len(steps)),
            "fallbacks": int(fallbacks),
        }
    out["arms"] = {
        name: {
            "critic": a.critic,
            "worldmodel": a.worldmodel,
            "worldmodel_path": a.worldmodel_path,
            "robot": a.robot,
            "robot_sends": list(ROBOT_SENDS[a.robot]),
        }
        for name, a in arms.items()
    }
    out["critics"] = {name: a.critic for name, a in arms.items()}
    out["steering_options"] = {
        name: {
            **option_summary(res),
            "options": {**options, **arm_options.get(name, {})} if name in arms else {},
        }
        for name, res in runs.items()
    }
    out["protocol"] = {
        "ics": [ics.start, ics.stop],
        "seeds": seeds,
        "num_samples": st.num_samples,
        "num_candidates": k,
        "execute_steps": st.execute_steps,
        "debias": st.debias,
    }
    out["wall_s"] = wall
    return out


def mean_se(results: list[Any], tasks: list[str]) -> float:
    """Standard error over seeds of the mean over tasks (each seed's task-mean success is one sample)."""
    import numpy as np

    seeds = sorted({r.seed for r in results})
    per_seed = [
        np.mean([np.mean([r.success for r in results if r.seed == s and r.task == t]) for t in tasks])
        for s in seeds
    ]
    return float(np.std(per_seed, ddof=1) / np.sqrt(len(per_seed))) if len(per_seed) > 1 else float("nan")


def plot(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    tasks = list(result["tasks"])
    names = list(result["mean"])
    x = np.arange(len(tasks) + 1)
    w = 0.8 / len(names)
    fig, ax = plt.subplots(figsize=(10, 4))
    for i, name in enumerate(names):
        vals = [result["tasks"][t][name] for t in tasks] + [result["mean"][name]]
        err = [result["tasks"][t][f"{name}_se"] or 0.0 for t in tasks] + [result["se"].get(name) or 0.0]
        ax.bar(x - 0.4 + w * (i + 0.5), vals, w, yerr=err, capsize=2, label=name)
    per_task = {result["tasks"][t].get("episodes") for t in tasks}
    n_task = per_task.pop() if len(per_task) == 1 else "varying"
    ax.set_xticks(x, [t.replace("-v3", "") for t in tasks] + ["mean"], rotation=20)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate")
    ax.set_title(
        "steering on held-out initial conditions (same ICs and seeds per selector)\n"
        f"n = {n_task} episodes per task bar, {result.get('episodes', '?')} per mean; "
        "error bars: SE over policy seeds",
        fontsize=10,
    )
    ax.legend(fontsize=8, ncol=len(names), loc="upper center", bbox_to_anchor=(0.5, -0.26), frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def print_table(result: dict[str, Any]) -> None:
    names = list(result["mean"])
    print(f"{'task':24s} " + " ".join(f"{n:>12s}" for n in names))
    for t, row in result["tasks"].items():
        print(f"{t:24s} " + " ".join(f"{row[n]:12.3f}" for n in names))
    print(f"{'mean':24s} " + " ".join(f"{result['mean'][n]:12.3f}" for n in names))
    print(f"{'  se':24s} " + " ".join(f"{result['se'][n] or 0.0:12.3f}" for n in names))
    for name, eff in (result.get("critic_efficiency") or {}).items():
        d = result["diagnostics"].get(name)
        lat = result["latency_ms"][name]
        line = f"{name}: efficiency {eff if eff is None else round(eff, 3)}; step p50 {lat['p50']} ms"
        if d:
            line += (
                f"; picks the one success {d['picks_the_one_success']} of {d['exactly_one_success_steps']} "
                f"(chance {d['chance']:.2f}); top-1 agreement {d['top1_agreement_with_oracle']}"
            )
        print(line)
    for name, o in (result.get("steering_options") or {}).items():
        print(
            f"{name}: seam jerk {o['seam_jerk']}; world-model calls per episode {o['wm_calls_per_episode']}; "
            f"skipped {o['skipped_rate']}; partial {o['partial']}; kept candidate 0 {o['kept_base']}"
        )


def run(args: argparse.Namespace, settings: Any) -> int:
    err = "robocritic eval steering"
    if not (Path(settings.policy.path) / "config.json").is_file():
        print(f"{err}: no policy at {settings.policy.path} (policy.path)", file=sys.stderr)
        return 2
    try:
        arms = _arms(args, settings)
        arm_options = with_model_defaults(
            arms, parse_arm_set(args.arm_set, list(arms)), settings.steering.model_fields_set
        )
        needs_model = [
            n for n, o in arm_options.items() if o.get("skip_score", settings.steering.skip_score) > 0
        ]
        if needs_model and not settings.steering.skip_model:
            raise ValueError(
                f"--arm-set {needs_model[0]}.skip_score: needs a trigger model (--set steering.skip_model=PATH)"
            )
    except ValueError as exc:
        print(f"{err}: {exc}", file=sys.stderr)
        return 2
    ics = range(*args.ics)
    if len(ics) < 1 or args.seeds < 1:
        print(f"{err}: --ics must be a non-empty range and --seeds >= 1", file=sys.stderr)
        return 2
    if problem := output_folder(args.out, "--out"):
        print(f"{err}: {problem}", file=sys.stderr)
        return 2
    result = evaluate(
        settings,
        list(args.tasks),
        ics,
        args.seeds,
        arms,
        not args.no_oracle,
        args.workers,
        diagnose=not args.no_diagnostics,
        arm_options=arm_options,
    )
    pixels = [a for a in result["arms"].values() if a["robot"] == "pixels"]
    if pixels:  # the learned arms' robots: what a real robot sends
        result["robot_sends"] = pixels[0]["robot_sends"]
    result["command"] = "robocritic " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{args.name}.json").write_text(json.dumps(result, indent=1) + "\n")
    plot(result, out / f"{args.name}.png")
    print_table(result)
    print(f"wrote {out / args.name}.json and .png", file=sys.stderr)
    return 0
