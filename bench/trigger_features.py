"""What each adaptive-trigger signal would skip, and at what cost, on ``bench/replan_value.py`` reports.

    python bench/trigger_features.py bench/results/replan_value.json --out bench/results/trigger_features.json

A re-plan the trigger skips executes candidate 0, an i.i.d. policy draw; steering with a perfect critic
would execute a candidate that succeeds if any does. So a skipped re-plan costs, in expectation,
``any(outcomes) - mean(outcomes)`` episodes (the K forced outcomes stand in for candidate 0's chance, less
noisy than candidate 0's own). For each signal and each share of re-plans skipped (the threshold at that
quantile of the signal, skipping the lowest), the report gives the expected episodes lost per 100 and
the share of decisive re-plans skipped; the *oracle* row skips the re-plans that cost least, the floor
no signal can beat, and *random* the cost of skipping blind.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path
from typing import Any

import numpy as np

# Each signal: lower = more skippable. The spreads are what the candidates show; "early" is the re-plan's
# index (skipping the first re-plans), "gripper_open" the proprio gripper opening (Meta-World state[3]).
SIGNALS: dict[str, Any] = {
    "spread": lambda r: r["spread"],
    "spread_exec": lambda r: r["spread_exec"],
    "grip_spread": lambda r: r["grip_spread"],
    "spread_rel": lambda r: r["spread_rel"],  # the spread over how far the candidates move
    "motion": lambda r: r["motion"],
    "early": lambda r: r["replan"],
    "gripper_open": lambda r: -r["state"][3],
}
SHARES = (0.1, 0.2, 0.3, 0.4, 0.5)


def rows(reports: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for rep in reports:
        for ep in rep["episodes"]:
            for r in ep["replans"]:
                o = np.asarray(r["outcomes"], dtype=np.float64)
                out.append({**r, "task": ep["task"], "cost": float(o.max() - o.mean())})
    return out


def skip_table(rs: list[dict[str, Any]], order: np.ndarray, episodes: int) -> dict[str, dict[str, float]]:
    """Skipping the first ``share`` of re-plans in ``order`` (lowest signal first)."""
    cost = np.asarray([r["cost"] for r in rs])
    decisive = cost > 0
    table = {}
    for share in SHARES:
        m = int(round(share * len(rs)))
        skipped = order[:m]
        table[f"{share:.1f}"] = {
            "lost_per_100_episodes": round(100.0 * float(cost[skipped].sum()) / episodes, 2),
            "decisive_skipped": round(float(decisive[skipped].mean()) if m else 0.0, 3),
        }
    return table


def analyse(rs: list[dict[str, Any]], episodes: int, seed: int = 0) -> dict[str, Any]:
    cost = np.asarray([r["cost"] for r in rs])
    out: dict[str, Any] = {
        "replans": len(rs),
        "episodes": episodes,
        "decisive_share": round(float((cost > 0).mean()), 3),
        "lost_if_all_skipped_per_100": round(100.0 * float(cost.sum()) / episodes, 2),
    }
    for name in SIGNALS:
        try:
            v = np.asarray([SIGNALS[name](r) for r in rs], dtype=np.float64)
        except KeyError:  # a report from before the feature was recorded
            continue
        out[name] = skip_table(rs, np.argsort(v, kind="stable"), episodes)
    out["oracle"] = skip_table(rs, np.argsort(cost, kind="stable"), episodes)
    out["random"] = skip_table(rs, np.random.default_rng(seed).permutation(len(rs)), episodes)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("reports", nargs="+")
    p.add_argument("--out", default="bench/results/trigger_features.json")
    args = p.parse_args(argv)
    try:
        reports = [json.loads(Path(f).read_text()) for f in args.reports]
        rs = rows(reports)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        print(f"trigger_features: cannot read the reports: {exc}", file=sys.stderr)
        return 2
    if not rs:
        print("trigger_features: the reports hold no re-plans", file=sys.stderr)
        return 2
    n_eps = sum(len(rep["episodes"]) for rep in reports)
    tasks = sorted({r["task"] for r in rs})
    report = {
        "command": "python " + " ".join(shlex.quote(a) for a in sys.argv),
        "sources": args.reports,
        "all": analyse(rs, n_eps),
        "tasks": {
            t: analyse(
                [r for r in rs if r["task"] == t],
                sum(1 for rep in reports for e in rep["episodes"] if e["task"] == t),
            )
            for t in tasks
        },
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    a = report["all"]
    print(f"{a['replans']} re-plans, {a['episodes']} episodes, decisive {a['decisive_share']}")
    names = [s for s in (*SIGNALS, "oracle", "random") if s in a]
    print("share  " + "  ".join(f"{s:>12}" for s in names))
    for share in SHARES:
        k = f"{share:.1f}"
        print(f"{k:>5}  " + "  ".join(f"{a[s][k]['lost_per_100_episodes']:>12}" for s in names))
    return 0


if __name__ == "__main__":
    sys.exit(main())
