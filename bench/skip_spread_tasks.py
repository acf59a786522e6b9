"""Per-task thresholds for the adaptive trigger (``steering.skip_spread_tasks``), chosen from a
``bench/latency_features.py`` run on a selection block that has a ``steered`` arm and ``skip@X`` arms:

    python bench/latency_features.py --ics 10 --first-ic 120 --arms steered skip@3.2 skip@4.2 skip@5.5 \\
        --out bench/results/latency_features_skip_tasks_select.json
    python bench/skip_spread_tasks.py bench/results/latency_features_skip_tasks_select.json [MORE.json]

The FPS spread's scale differs by task (a lever pull's candidates lie farther apart than an assembly's),
so one threshold skips most re-plans of some tasks and none of others. Per task each arm gives the
world-model calls it saved and the episodes it lost against ``steered`` (a chance gain counts as no loss,
never as credit against another task's loss, and losses are monotone in the threshold: see
:func:`options`); tasks' episodes are independent, so the combination of one
threshold per task that saves the most calls while losing at most ``--max-lost`` episodes in all is an
exhaustive search. Chosen on the selection block only: judge it on another block.

Writes ``bench/results/skip_spread_tasks.json``: ``{"thresholds": {TASK: X}, "selected_on": {...},
"settings": "--set steering.skip_spread_tasks=...", "command"}``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import shlex
import sys
from pathlib import Path
from typing import Any


def options(reports: list[dict[str, Any]]) -> dict[str, list[tuple[float, float, int]]]:
    """Per task ``[(threshold, calls saved, episodes lost)]`` over the reports' ``skip@X`` arms (one of them
    has the ``steered`` arm; all ran the same protocol), ``(0, 0, 0)`` (never skip) first. Losses are
    made monotone in the threshold: a higher threshold skips every re-plan a lower one does and more, so
    a task that lost episodes at a lower threshold is charged at least that much at each higher one
    (what a lucky higher point would otherwise buy with noise)."""
    ref_arms = [r["arms"]["steered"] for r in reports if "steered" in r["arms"]]
    if not ref_arms:
        raise SystemExit("skip_spread_tasks: no report has a `steered` arm to compare against")
    if any(r["protocol"] != reports[0]["protocol"] for r in reports):
        raise SystemExit("skip_spread_tasks: the reports ran different protocols (tasks, ICs, seeds, noise)")
    skip = [
        (float(o["skip_spread"]), r["arms"][n])
        for r in reports
        for n, o in r["options"].items()
        if "skip_spread" in o
    ]
    if not skip:
        raise SystemExit("skip_spread_tasks: the reports have no skip@X arm")
    out: dict[str, list[tuple[float, float, int]]] = {}
    for task, ref in ref_arms[0]["tasks"].items():
        rows, worst = [(0.0, 0.0, 0)], 0
        for threshold, arm in sorted(skip, key=lambda x: x[0]):
            got = arm["tasks"].get(task)
            if got is None or got["episodes"] != ref["episodes"]:
                raise SystemExit(
                    f"skip_spread_tasks: the skip@{threshold:g} arm has not run {task}'s episodes"
                )
            saved = (ref["wm_calls_per_episode"] - got["wm_calls_per_episode"]) * ref["episodes"]
            worst = max(worst, round((ref["success"] - got["success"]) * ref["episodes"]))
            rows.append((threshold, saved, worst))
        out[task] = rows
    return out


def choose(
    table: dict[str, list[tuple[float, float, int]]], max_lost: int
) -> dict[str, tuple[float, float, int]]:
    """The per-task choice saving the most calls with at most ``max_lost`` episodes lost (ties: fewer
    lost, then lower thresholds)."""
    tasks = sorted(table)
    best: tuple[float, int, float] | None = None
    pick: tuple[tuple[float, float, int], ...] = ()
    for combo in itertools.product(*(table[t] for t in tasks)):
        lost = sum(c[2] for c in combo)
        if lost > max_lost:
            continue
        key = (sum(c[1] for c in combo), -lost, -sum(c[0] for c in combo))
        if best is None or key > best:
            best, pick = key, combo
    return dict(zip(tasks, pick, strict=True))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "reports", nargs="+", help="latency_features reports of one protocol: a steered arm, skip@X arms"
    )
    p.add_argument("--max-lost", type=int, default=1, help="episodes the choice may lose in all")
    p.add_argument("--out", default="bench/results/skip_spread_tasks.json")
    args = p.parse_args(argv)
    try:
        reports = [json.loads(Path(f).read_text()) for f in args.reports]
        table = options(reports)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        print(
            f"skip_spread_tasks: {' '.join(args.reports)}: not latency_features reports with per-task "
            f"figures ({type(exc).__name__}: {exc})",
            file=sys.stderr,
        )
        return 2
    picked = choose(table, args.max_lost)
    report = next(r for r in reports if "steered" in r["arms"])
    steered = report["arms"]["steered"]
    n = steered["episodes"]
    calls = steered["wm_calls_per_episode"] * n
    saved = sum(v[1] for v in picked.values())
    lost = sum(v[2] for v in picked.values())
    thresholds = {t: v[0] for t, v in picked.items()}
    out = {
        "thresholds": thresholds,
        "settings": "--set 'steering.skip_spread_tasks=" + json.dumps(thresholds) + "'",
        "selected_on": {
            "reports": args.reports,
            "protocol": report["protocol"],
            "steered": {
                "success": steered["success"],
                "wm_calls_per_episode": steered["wm_calls_per_episode"],
            },
            "expected_calls_change": round(-saved / calls, 4) if calls else None,
            "expected_episodes_lost": lost,
            "max_lost": args.max_lost,
            "per_task": {
                t: [{"threshold": x, "calls_saved": round(s, 2), "episodes_lost": lo} for x, s, lo in rows]
                for t, rows in table.items()
            },
        },
        "command": "python bench/skip_spread_tasks.py "
        + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:])),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(
        f"thresholds {thresholds}: calls {out['selected_on']['expected_calls_change']:+.1%}, lost {lost} of {n}"
    )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
