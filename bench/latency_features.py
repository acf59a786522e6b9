"""Issue 19's latency features side by side on the same held-out episodes, through the serving stack.

    python bench/latency_features.py --ics 4 --seeds 1 --obs-noise 0.002

One embedded ``robocritic serve`` (the committed default: Diffusion Policy N=100, K=5, the simulator world
model, the compact critic ensemble); simulated robots (the remote selector) drive it over gRPC, each arm
with its own session options, every arm on the same tasks x ICs x seeds with the same policy seeds and
the same observation noise draws. The robots execute each chunk in real time (``--control-hz``, default
the policy's control rate) before they send the next observation, so the idle time per re-plan is what a
robot would wait, and pipelining has the execution to hide the next plan behind.

Arms: ``base`` (steering off), ``steered`` (the default), one per feature (``speculate``, ``skip``:
``skip_spread``, ``switch``: ``switch_delta``, ``seam``: seam-aware tie-break) and ``all`` (the four
together). The anytime tournament needs a world model that returns candidates one by one (the Serve
handles, the load test's latency model), which the embedded simulator world model does not: it is
measured by ``bench/results/anytime_loadtest.json``, not here.

Trigger sweeps: ``skip@X`` arms (the trigger at ``skip_spread`` X), ``skip@tasks`` (each task at its
own threshold from ``--skip-tasks``, a ``bench/skip_spread_tasks.py`` report chosen on another block) and
``skip@model`` (the learned trigger of ``--skip-model`` at its fitted ``skip_score``). ``+carry`` after a skip arm
adds ``skip_carry`` (a skipped step takes the candidate continuing the previous chunk); ``+kM`` adds
``trigger_k`` M (what the trigger flags runs a tournament among FPS's first M candidates instead); ``+bB``
adds ``skip_budget`` B (at most B steps of an episode flagged; later ones run the full tournament);
``+sP`` after ``skip@model`` sets its ``skip_score`` to P instead of the file's (another share skipped).

Writes ``bench/results/latency_features.json`` (``{"arms": {NAME: {"success", "se",
"idle_s_per_replan", "episode_wall_s", "wm_calls_per_episode", "spec_hit_rate", "seam_jerk", ...,
"tasks": {TASK: ...}, "per_episode": [...]}}, "options", "protocol", "command"}``) and
``latency_features.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_NUM_THREADS", "1")

# Each feature arm's options (the thresholds are fixed beforehand, not tuned on these episodes):
# skip_spread at the 25th percentile of the FPS spreads of bench/results/fps_spread.json (it skipped
# 25% of those re-plans and none of the informative ones); switch_delta 0.1 as in
# steering_eval_learned_switch.json.
FEATURES: dict[str, dict[str, Any]] = {
    "speculate": {"speculate": True},
    "skip": {"skip_spread": 2.41},
    "switch": {"switch_delta": 0.1},
    "seam": {"seam": "tiebreak"},
}
# Named points of the trigger sweep (`skip@X` arms, not in "all"): the median FPS spread of
# fps_spread.json (it skipped 50% of those re-plans, 6% of them informative), the threshold the -30% calls
# target needs; skip_mid a point between the two, run after both were measured (not a held-out choice).
SKIP_ALIASES: dict[str, str] = {"skip_p50": "skip@4.2", "skip_mid": "skip@3.2"}
DEFAULT_SKIP_MODEL = str(REPO / "services" / "assets" / "trigger.json")


def arms(
    names: list[str], skip_tasks: str = "", skip_model: str = DEFAULT_SKIP_MODEL
) -> dict[str, tuple[bool, dict[str, Any]]]:
    """The arms' (steering, session options); ``skip@tasks``: each task at its own threshold from
    ``skip_tasks`` (a bench/skip_spread_tasks.py report; tasks it lacks never skip); ``skip@model``: the
    learned trigger (``skip_model``, loaded by the server) at its fitted ``skip_score``."""
    table: dict[str, tuple[bool, dict[str, Any]]] = {"base": (False, {}), "steered": (True, {})}
    table.update({name: (True, opts) for name, opts in FEATURES.items()})
    table["all"] = (True, {k: v for opts in FEATURES.values() for k, v in opts.items()})
    for full in names:  # skip@X: the trigger at skip_spread X (a threshold sweep); +carry: skip_carry
        name, *extras = full.split("+")
        head, at, value = SKIP_ALIASES.get(name, name).partition("@")
        if name == "skip@model":
            from services.orchestrator.trigger import TriggerModel

            try:
                table[name] = (True, {"skip_score": TriggerModel.load(skip_model).skip_score})
            except ValueError as exc:
                raise SystemExit(f"latency_features: --skip-model: {exc}") from None
        elif name == "skip@tasks":
            if not skip_tasks:
                raise SystemExit("latency_features: --arms skip@tasks needs --skip-tasks FILE")
            try:
                thresholds = json.loads(Path(skip_tasks).read_text())["thresholds"]
            except (OSError, ValueError, KeyError, TypeError) as exc:
                raise SystemExit(
                    f"latency_features: --skip-tasks {skip_tasks}: not a skip_spread_tasks.py report "
                    f"with `thresholds` ({type(exc).__name__})"
                ) from None
            table[name] = (True, {"skip_spread_tasks": {str(t): float(x) for t, x in thresholds.items()}})
        elif head == "skip" and at:
            try:
                table[name] = (True, {"skip_spread": float(value)})
            except ValueError:
                raise SystemExit(f"latency_features: --arms {name!r}: skip@SPREAD, a number") from None
        if extras and name in table and head == "skip":
            steering, opts = table[name]
            more: dict[str, Any] = {}
            for e in extras:  # +carry: skip_carry; +kM: what the trigger flags runs a tournament among M
                if e == "carry":
                    more["skip_carry"] = True
                elif e[:1] in ("k", "b") and e[1:].isdigit():
                    more["trigger_k" if e[0] == "k" else "skip_budget"] = int(e[1:])
                elif e[:1] == "s" and name == "skip@model" and _unit(e[1:]) is not None:
                    more["skip_score"] = _unit(e[1:])
                else:
                    raise SystemExit(
                        f"latency_features: --arms {full!r}: +carry, +kM, +bB (or +sP after skip@model)"
                        " after a skip arm"
                    )
            table[full] = (steering, {**opts, **more})
    unknown = [n for n in names if n not in table]
    if unknown:
        known = [
            *sorted(table),
            *SKIP_ALIASES,
            "skip@SPREAD",
            "skip@tasks",
            "skip@model",
            "SKIP+carry",
            "SKIP+kM",
            "SKIP+bB",
            "skip@model+sP",
        ]
        raise SystemExit(f"latency_features: --arms: unknown {unknown}; known: {known}")
    return {n: table[n] for n in names}


def uses_model(chosen: dict[str, tuple[bool, dict[str, Any]]]) -> bool:
    """Whether an arm's sessions ask for the learned trigger (the server then loads ``--skip-model``)."""
    return any(opts.get("skip_score", 0) > 0 for _, opts in chosen.values())


def _unit(text: str) -> float | None:
    """``text`` as a number in (0, 1], else None."""
    try:
        v = float(text)
    except ValueError:
        return None
    return v if 0.0 < v <= 1.0 else None


def report_text(report: dict[str, Any]) -> str:
    """The report as indented JSON, each arm's episode records one to a line (indented, their spread
    lists would take a line a number)."""
    rows: list[str] = []
    arms = {}
    for name, arm in report.get("arms", {}).items():
        if isinstance(arm, dict) and isinstance(arm.get("per_episode"), list):
            marks = [f"\0{len(rows) + i}" for i in range(len(arm["per_episode"]))]
            rows.extend(json.dumps(ep) for ep in arm["per_episode"])
            arm = {**arm, "per_episode": marks}
        arms[name] = arm
    text = json.dumps({**report, "arms": arms} if arms else report, indent=1)
    return re.sub(r'"\\u0000(\d+)"', lambda m: rows[int(m.group(1))], text) + "\n"


def capacities(items: list[str]) -> dict[str, Any]:
    """``PRESET=OFF.json,ON.json`` -> per preset the load test's capacity (robots within the step budget)
    with the features off and on, the passing and failing points' figures, and the reports' commands."""
    out: dict[str, Any] = {}
    for item in items:
        name, sep, paths = item.partition("=")
        files = paths.split(",")
        if not sep or len(files) != 2:
            raise SystemExit(f"latency_features: --capacity {item!r}: PRESET=OFF.json,ON.json")
        row: dict[str, Any] = {}
        for arm, path in zip(("off", "on"), files, strict=True):
            r = json.loads(Path(path).read_text())
            row[arm] = r["capacity_robots"]
            row[f"{arm}_points"] = {
                str(pt["robots"]): {
                    "passed": pt["passed"],
                    "p99_s": pt["p99_s"],
                    "fallback_rate": pt["fallback_rate"],
                    "steps_per_s": pt["throughput_steps_per_s"],
                    "skipped": pt["selections"].get("skipped", 0),
                    "speculation": pt.get("speculation", {}),
                    "steps": pt["steps"],
                }
                for pt in r["points"]
            }
            row[f"{arm}_from"] = f"{path}: {r['command']}"
        row["throughput"] = throughput_at_capacity(row)
        out[name] = row
    if not out:
        out["reason"] = "no load-test reports given (--capacity PRESET=OFF.json,ON.json)"
    return out


def throughput_at_capacity(row: dict[str, Any]) -> dict[str, Any]:
    """Answered steps per second (model time) at the largest robot count that passes in both reports:
    what the node delivers at equal robots and budget. Robots re-plan in a closed loop, so a skipped step
    brings its robot back 1.6 s later instead of a whole step later: the trigger buys throughput (re-plans,
    hence episodes, per node-hour) more than robots (docs/steering.md, "Capacity")."""
    passed = [
        int(n)
        for n in row["off_points"]
        if row["off_points"][n]["passed"] and row["on_points"].get(n, {}).get("passed")
    ]
    if not passed:
        return {"robots": None, "reason": "no robot count passes with the features both off and on"}
    n = str(max(passed))
    off, on = row["off_points"][n]["steps_per_s"], row["on_points"][n]["steps_per_s"]
    return {
        "robots": int(n),
        "off_steps_per_s": off,
        "on_steps_per_s": on,
        "gain": round(on / off - 1.0, 3) if off else None,
    }


def plot(report: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(report["arms"])
    rows = [report["arms"][n] for n in names]
    fig, ax = plt.subplots(1, 3, figsize=(14, 4.2))
    succ = [r["success"] or 0 for r in rows]
    ax[0].bar(names, succ, yerr=[r["se"] or 0 for r in rows], capsize=3, color="tab:blue")
    ax[0].set_ylabel("success rate")
    ax[0].set_ylim(0, 1.05)
    ax[0].set_title(f"success (error bars: binomial SE, n = {rows[0]['episodes']} episodes per arm)")
    idle = [r["idle_s_per_replan"] or 0 for r in rows]
    ax[1].bar(names, idle, color="tab:orange")
    ax[1].set_ylabel("s")
    ax[1].set_title("robot idle time per re-plan (mean)")
    calls = [r["wm_calls_per_episode"] or 0 for r in rows]
    ax[2].bar(names, calls, color="tab:green")
    ax[2].set_ylabel("calls")
    ax[2].set_title("world-model calls per episode (mean)")
    for a in ax:
        a.tick_params(axis="x", rotation=30)
    p = report["protocol"]
    fig.suptitle(
        f"Latency features through the embedded stack: {len(p['tasks'])} tasks x ICs {p['ics']} x "
        f"{p['seeds']} seed(s), robots executing at {p['control_hz']:g} Hz, state noise sigma {p['obs_noise']}"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    from services.sim.tasks import DEFAULT_TASKS, EVAL_ICS, sim_task

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="*", default=list(DEFAULT_TASKS), type=sim_task)
    p.add_argument("--ics", type=int, default=4, help="held-out ICs per task (from the evaluation block)")
    p.add_argument(
        "--first-ic", type=int, default=EVAL_ICS.start, help="the first of them (a selection block)"
    )
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--first-seed", type=int, default=0, help="the first of the seeds (another draw)")
    p.add_argument("--robots", type=int, default=1, help="robots stepping at once (1: no queueing)")
    p.add_argument("--control-hz", type=float, default=0.0, help="default: policy.control_hz")
    p.add_argument(
        "--obs-noise", type=float, default=0.002, help="Gaussian sigma on the state the robot sends"
    )
    p.add_argument("--arms", nargs="*", default=["base", "steered", *FEATURES, "all"])
    p.add_argument("--out", default="bench/results/latency_features.json")
    p.add_argument("--skip-tasks", default="", help="per-task thresholds for the skip@tasks arm")
    p.add_argument(
        "--skip-model", default=DEFAULT_SKIP_MODEL, help="the learned trigger of the skip@model arm"
    )
    p.add_argument(
        "--capacity",
        action="append",
        default=[],
        metavar="PRESET=OFF.json,ON.json",
        help="two `robocritic loadtest` reports of one preset, the features off and on: their capacities go "
        "into the report's `capacity` (repeatable)",
    )
    p.add_argument(
        "--capacity-only",
        action="store_true",
        help="only (re)write `capacity` of the existing --out from --capacity, keeping its arms",
    )
    args = p.parse_args(argv)
    command = "python bench/latency_features.py " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
    capacity = capacities(args.capacity)
    if args.capacity_only:
        out = Path(args.out)
        report = json.loads(out.read_text())
        report["capacity"] = capacity
        report["capacity_command"] = command
        out.write_text(report_text(report))
        print(f"wrote capacity into {out}: {json.dumps(capacity)[:300]}")
        return 0
    if args.ics < 1 or args.seeds < 1 or args.robots < 1 or args.obs_noise < 0 or args.first_seed < 0:
        print(
            "latency_features: --ics, --seeds, --robots >= 1 and --obs-noise, --first-seed >= 0",
            file=sys.stderr,
        )
        return 2
    if not (EVAL_ICS.start <= args.first_ic and args.first_ic + args.ics <= EVAL_ICS.stop):
        print(
            f"latency_features: --first-ic/--ics: ICs must lie in the evaluation block "
            f"[{EVAL_ICS.start}, {EVAL_ICS.stop})",
            file=sys.stderr,
        )
        return 2
    chosen = arms(args.arms, args.skip_tasks, args.skip_model)

    from services.common.settings import load_settings
    from services.demo import ServerProcess, remote_robots
    from services.experiments.latency_report import arm_summary
    from services.experiments.runner import RunSpec, jobs_for, run_jobs

    # The learned trigger is the server's (steering.skip_model); only a skip@model arm's sessions use it.
    settings = load_settings(
        overrides=[f"steering.skip_model={Path(args.skip_model).resolve()}"] if uses_model(chosen) else None
    )
    st = settings.steering
    hz = args.control_hz or settings.policy.control_hz
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    log_path = Path(tempfile.gettempdir()) / "latency_features.server.log"
    server = ServerProcess(settings, "embedded", log_path)
    results: dict[str, Any] = {}
    try:
        if not server.wait_ready(600):
            print(f"latency_features: the stack did not come up (see {log_path})", file=sys.stderr)
            return 1
        common = remote_robots(settings, server.address, "full", hz, args.obs_noise)
        jobs = jobs_for(
            args.tasks,
            range(args.first_ic, args.first_ic + args.ics),
            range(args.first_seed, args.first_seed + args.seeds),
        )
        for name, (steering, opts) in chosen.items():
            opts = dict(opts)
            per_task = opts.pop("skip_spread_tasks", None)
            if per_task is None:
                spec = RunSpec(
                    steering=steering, options={"execute_steps": st.execute_steps, **opts}, **common
                )
                results[name] = run_jobs(spec, jobs, args.robots, desc=name)
                continue
            # Each task's sessions ask for its threshold, as steering.skip_spread_tasks would give them.
            results[name] = []
            for task in args.tasks:
                threshold = {"skip_spread": float(per_task.get(task, 0.0))}  # with the arm's +extras
                spec = RunSpec(
                    steering=steering,
                    options={"execute_steps": st.execute_steps, **opts, **threshold},
                    **common,
                )
                results[name] += run_jobs(spec, [j for j in jobs if j.task == task], args.robots, desc=name)
    finally:
        rc = server.stop()
    report = {
        "arms": {name: arm_summary(rs) for name, rs in results.items()},
        "options": {name: opts for name, (_, opts) in chosen.items()},
        "capacity": capacity,
        "protocol": {
            "tasks": list(args.tasks),
            "ics": [args.first_ic, args.first_ic + args.ics],
            "seeds": args.seeds,
            "first_seed": args.first_seed,
            "robots": args.robots,
            "control_hz": hz,
            "execute_steps": st.execute_steps,
            "obs_noise": args.obs_noise,
            "num_samples": st.num_samples,
            "num_candidates": st.num_candidates,
            "speculate_state_tolerance": st.speculate_state_tolerance,
            "se": "binomial over the arm's episodes",
        },
        "server_exit_code": rc,
        "wall_s": round(time.monotonic() - t0, 1),
        "command": "python bench/latency_features.py "
        + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:])),
    }
    out.write_text(report_text(report))
    plot(report, out.with_suffix(".png"))
    for name, r in report["arms"].items():
        print(
            f"{name:>10}: success {r['success']:.3f} ± {r['se'] or 0:.3f}, idle/re-plan "
            f"{r['idle_s_per_replan'] or 0:.2f} s, wall {r['episode_wall_s'] or 0:.1f} s, wm calls "
            f"{r['wm_calls_per_episode'] or 0:.1f} ({r['wm_candidates_per_episode'] or 0:.1f} candidates), hit rate {r['spec_hit_rate']}, seam jerk {r['seam_jerk']}"
        )
    print(f"wrote {out} and {out.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
