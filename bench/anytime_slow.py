"""The anytime tournament with a slow world-model replica, on the real task (issue 19: "no full fallback
when at least two candidates arrived; measured with a world model made slow for some candidates").

    python bench/anytime_slow.py                              # bench/results/anytime_slow.json + .png
    python bench/anytime_slow.py --ics 2 --out /tmp/a.json     # a quick look

In process: the embedded default's policy, simulator world model and critic, steered by the steering
core as the orchestrator runs it (``SteeredSelector``), on the default tasks x held-out ICs. The world
model sits behind ``--replicas`` replicas of which ``--slow`` answer ``--delay`` seconds late
(``services/experiments/slow_replicas.py``): each candidate's request goes to a replica drawn at random,
as Serve's router spreads the per-candidate requests; one batched request (``anytime`` off) waits for
its slowest candidate. The step deadline is ``--deadline`` (not the 25-s budget, so the run is short: a
fast candidate's frame takes a small fraction of it here, and a slow one never arrives). Arms:

  base           the policy alone
  steered        no slow replica (the reference)
  steered_slow   a slow replica, anytime off
  anytime_slow   a slow replica, anytime on: a vote among the candidates that arrived

Per arm: success +- SE (binomial over episodes), per re-plan the shares that fell back (with reasons),
were partial, were partial without candidate 0, had a request on a slow replica, and fell back although
two or more requests went to fast replicas (the target: none), and the mean wall time per re-plan.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # this checkout's services, whichever is installed

ARMS = {  # name: (slow replica, anytime)
    "base": (False, False),
    "steered": (False, False),
    "steered_slow": (True, False),
    "anytime_slow": (True, True),
}


def summarise(results: list[Any]) -> dict[str, Any]:
    n = len(results)
    ok = sum(r.success for r in results)
    replans = max(sum(r.replans for r in results), 1)
    reasons: dict[str, int] = {}
    for r in results:
        for k, v in r.fallback_reasons.items():
            reasons[k] = reasons.get(k, 0) + v
    p = ok / n
    return {
        "episodes": n,
        "success": round(p, 4),
        "se": round(math.sqrt(p * (1 - p) / n), 4),
        "replans": replans,
        "fallback_rate": round(sum(r.fallbacks for r in results) / replans, 4),
        "fallback_reasons": reasons,
        "partial_rate": round(sum(r.partial for r in results) / replans, 4),
        "partial_without_base_rate": round(sum(r.without_base for r in results) / replans, 4),
        "slow_step_rate": round(sum(r.slow_steps for r in results) / replans, 4),
        "fell_back_with_two_fast": sum(r.fell_back_with_two_fast for r in results),
        "wall_s_per_replan": round(sum(r.wall_s for r in results) / replans, 3),
    }


def plot(report: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    arms = report["arms"]
    names = list(arms)
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    a.bar(names, [arms[n]["success"] for n in names], yerr=[arms[n]["se"] for n in names], capsize=4)
    a.set_ylabel("success rate")
    a.set_ylim(0, 1)
    a.set_title(f"success (error bars: binomial SE, n = {arms[names[0]]['episodes']} episodes per arm)")
    x = range(len(names))
    fb = [arms[n]["fallback_rate"] for n in names]
    part = [arms[n]["partial_rate"] - arms[n]["partial_without_base_rate"] for n in names]
    nob = [arms[n]["partial_without_base_rate"] for n in names]
    b.bar(x, fb, label="fell back (base sample)", color="tab:red")
    b.bar(x, part, bottom=fb, label="partial vote, candidate 0 in", color="tab:orange")
    b.bar(
        x,
        nob,
        bottom=[f + q for f, q in zip(fb, part, strict=True)],
        label="partial vote without candidate 0",
    )
    b.set_xticks(list(x), names)
    b.set_ylabel("share of re-plans")
    b.set_ylim(0, 1)
    b.set_title("what the re-plans became")
    b.legend(fontsize=8)
    s = report["setup"]
    title = f"anytime tournament, {s['slow']} of {s['replicas']} world-model replicas slow ({s['delay_s']} s late)"
    fig.suptitle(f"{title}, step deadline {s['deadline_s']} s")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    from services.common.settings import load_settings
    from services.experiments.protocol import DEFAULT_MAX_STEPS, max_steps_per_task
    from services.experiments.runner import RunSpec, jobs_for, run_jobs, to_dicts
    from services.experiments.slow_replicas import SlowReplicas
    from services.sim.tasks import DEFAULT_TASKS, EVAL_ICS, sim_task

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--first-ic", type=int, default=EVAL_ICS.start)
    p.add_argument("--ics", type=int, default=10, help="held-out ICs per task, from --first-ic")
    p.add_argument("--tasks", nargs="*", default=list(DEFAULT_TASKS), type=sim_task)
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--replicas", type=int, default=5)
    p.add_argument("--slow", type=int, default=1, help="how many of the replicas are slow")
    p.add_argument("--delay", type=float, default=30.0, help="seconds a slow replica answers late")
    p.add_argument("--deadline", type=float, default=2.0, help="the step deadline, seconds")
    p.add_argument("--arms", nargs="*", default=list(ARMS), choices=list(ARMS))
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default="bench/results/anytime_slow.json")
    args = p.parse_args(argv)
    if args.ics < 1 or args.seeds < 1 or args.first_seed < 0 or args.deadline <= 0:
        print(
            "anytime_slow: --ics and --seeds must be >= 1, --first-seed >= 0, --deadline > 0", file=sys.stderr
        )
        return 2
    try:
        replicas = SlowReplicas(args.replicas, args.slow, args.delay)
    except ValueError as exc:
        print(f"anytime_slow: {exc}", file=sys.stderr)
        return 2
    command = "python bench/anytime_slow.py " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
    settings = load_settings()
    st = settings.steering
    options = {
        "num_samples": st.num_samples,
        "num_candidates": st.num_candidates,
        "execute_steps": st.execute_steps,
        "deadline_s": args.deadline,
    }
    common = dict(
        policy_path=settings.policy.path,
        max_steps=max_steps_per_task(settings.policy.path),
        default_max_steps=DEFAULT_MAX_STEPS,
        camera=settings.worldmodel.camera,
        size=settings.worldmodel.image_size,
    )
    jobs = jobs_for(
        args.tasks,
        range(args.first_ic, args.first_ic + args.ics),
        range(args.first_seed, args.first_seed + args.seeds),
    )
    report: dict[str, Any] = {
        "setup": {
            "replicas": args.replicas,
            "slow": args.slow,
            "delay_s": args.delay,
            "deadline_s": args.deadline,
            "tasks": args.tasks,
            "ics": [args.first_ic, args.first_ic + args.ics],
            "seeds": [args.first_seed, args.first_seed + args.seeds],
            "num_samples": st.num_samples,
            "num_candidates": st.num_candidates,
        },
        "arms": {},
        "per_episode": {},
        "command": command,
    }
    for name in args.arms:
        slow, anytime = ARMS[name]
        spec = RunSpec(
            selector="base" if name == "base" else "critic",
            critic_backend=settings.critic.backend,
            critic_path=settings.critic.path,
            options={**options, "anytime": anytime},
            diagnose=False,
            slow_replicas=replicas if slow else None,
            **common,
        )
        results = run_jobs(spec, jobs, args.workers, desc=name)
        report["arms"][name] = summarise(results)
        report["per_episode"][name] = [
            {
                k: d[k]
                for k in ("task", "ic", "seed", "success", "replans", "fallbacks", "partial", "without_base")
            }
            for d in to_dicts(results)
        ]
        print(f"{name}: {json.dumps(report['arms'][name])}", file=sys.stderr)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1) + "\n")
    plot(report, out.with_suffix(".png"))
    print(f"wrote {out} and {out.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
