"""``robocritic loadtest``: R simulated robots against the stack, over gRPC on loopback, with the
latency-model backends; a sweep over R gives the capacity curve (robots vs p99 step latency) and the
capacity within the step budget, next to the cost model's ideal.

    robocritic loadtest                                   # preset paper-a100, time scale 0.02
    robocritic loadtest --preset distilled-a100 --robots 1-8 --load 6
    robocritic loadtest --cost video_gpu_s=10 --cost gpus=4
    robocritic loadtest --target 127.0.0.1:50051 --token-file tok --stats-file /tmp/wm_stats.json

By default it starts its own stack (``python -m services.loadtest.server``, embedded mode, loopback, a
fresh token) and stops it afterwards. Every modelled cost, the step deadline and the robots' execution
time are multiplied by ``--time-scale``; every reported time is divided by it (model seconds).

Writes ``--out`` (JSON: budget_s, points[{robots, p50_s, p95_s, p99_s, fallback_rate, utilisation, ...}],
capacity_robots, ideal_robots, command, ...) and the curve next to it (PNG). A point passes when p99 <=
budget, no request failed and fallback <= ``--max-fallback``; the capacity is the largest R whose point and
all smaller points pass. Exit status: 0 when the requested ``--load`` passes, 1 when it does not (p99 over
the budget, failed requests or fallback over the limit), 2 on bad input.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import secrets
import shlex
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

from services.common.settings import Settings
from services.loadtest.costmodel import PRESETS, CostModel, preset
from services.loadtest.own_stack import OwnStack, stack_settings, wait_idle
from services.loadtest.plot import plot
from services.loadtest.robots import run_point

LOOPBACK = ("127.0.0.1", "localhost", "::1", "[::1]")
MAX_ROBOTS = 64


class UsageError(ValueError):
    """Bad input; the message names the option."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="paper-a100", help=f"cost model preset: {', '.join(sorted(PRESETS))}")
    p.add_argument("--cost-model", help="cost model JSON file (fields of CostModel); overrides --preset")
    p.add_argument(
        "--cost",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override one cost model field (model seconds), e.g. --cost video_gpu_s=10",
    )
    p.add_argument(
        "--time-scale",
        type=float,
        default=0.02,
        help="multiply every modelled cost, the deadline and the execution time by this (0 < s <= 1)",
    )
    p.add_argument(
        "--budget",
        type=float,
        default=None,
        help="step budget in model seconds (default: settings steering.deadline_s)",
    )
    p.add_argument("--robots", default="auto", help="load points: '1,2,4', '1-8' or 'auto' (1 .. ideal + 2)")
    p.add_argument(
        "--load",
        type=int,
        default=None,
        help="the load the exit status is about (default: the ideal, at least 1); added to the sweep",
    )
    p.add_argument("--duration", type=float, default=300.0, help="measured window per point, model seconds")
    p.add_argument(
        "--warmup",
        type=float,
        default=None,
        help="unmeasured start per point, model seconds (default: two cycles of budget + execution)",
    )
    p.add_argument("--max-fallback", type=float, default=0.01, help="fallback rate a passing point may have")
    p.add_argument("--max-wall-s", type=float, default=600.0, help="refuse a sweep estimated to run longer")
    p.add_argument(
        "--target", help="drive a running stack at HOST:PORT (loopback only) instead of starting one"
    )
    p.add_argument("--token-file", help="with --target: file holding the orchestrator's bearer token")
    p.add_argument("--stats-file", help="with --target: the world model's stats file (for utilisation)")
    p.add_argument(
        "--stack-mode",
        choices=("embedded", "ray"),
        default="embedded",
        help="own stack: the models in the orchestrator's process (default) or as Ray Serve deployments",
    )
    p.add_argument(
        "--max-concurrent-steps", type=int, default=None, help="own stack: orchestrator admission limit"
    )
    p.add_argument("--max-queued-steps", type=int, default=None, help="own stack: orchestrator queue limit")
    p.add_argument(
        "--out", default="bench/results/loadtest.json", help="JSON report (the PNG goes beside it)"
    )
    p.add_argument(
        "--server-log",
        default=None,
        help="own stack: where its stderr goes (default: a temporary "
        "file, whose tail is printed if the stack fails)",
    )


# ------------------------------------------------------------------------------------------- inputs
def parse_robots(text: str, ideal: int) -> list[int]:
    if text == "auto":
        top = max(ideal, 1) + 2
        return (
            list(range(1, top + 1))
            if top <= 12
            else sorted({1, 2, *range(4, top + 1, max(1, top // 8)), top})
        )
    out: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-", 1))
                out.update(range(lo, hi + 1))
            else:
                out.add(int(part))
        except ValueError:
            raise UsageError(f"--robots: cannot read {part!r} (use '1,2,4', '1-8' or 'auto')") from None
    if not out or min(out) < 1 or max(out) > MAX_ROBOTS:
        raise UsageError(f"--robots: every load must be in [1, {MAX_ROBOTS}], got {sorted(out)}")
    return sorted(out)


def build_cost_model(args: argparse.Namespace) -> CostModel:
    try:
        cm = CostModel.load(args.cost_model) if args.cost_model else preset(args.preset)
        changes: dict[str, Any] = {}
        for item in args.cost:
            key, sep, raw = item.partition("=")
            if not sep:
                raise UsageError(f"--cost: {item!r} must look like FIELD=VALUE")
            changes[key.strip()] = yaml.safe_load(raw)
        return cm.with_(**changes) if changes else cm
    except (ValueError, TypeError, FileNotFoundError) as exc:
        raise UsageError(str(exc) if str(exc).startswith("--") else f"--cost/--cost-model: {exc}") from None


def _check_args(args: argparse.Namespace, budget: float) -> None:
    if not 0 < args.time_scale <= 1 or not math.isfinite(args.time_scale):
        raise UsageError(f"--time-scale: must be in (0, 1], got {args.time_scale}")
    if not budget > 0 or not math.isfinite(budget):
        raise UsageError(f"--budget: must be a positive number of seconds, got {budget}")
    if not args.duration > 0:
        raise UsageError(f"--duration: must be > 0 model seconds, got {args.duration}")
    if args.warmup is not None and args.warmup < 0:
        raise UsageError(f"--warmup: must be >= 0, got {args.warmup}")
    if not 0 <= args.max_fallback <= 1:
        raise UsageError(f"--max-fallback: must be in [0, 1], got {args.max_fallback}")
    if args.load is not None and not 1 <= args.load <= MAX_ROBOTS:
        raise UsageError(f"--load: must be in [1, {MAX_ROBOTS}], got {args.load}")
    if args.target:
        host = args.target.rsplit(":", 1)[0]
        if host not in LOOPBACK or ":" not in args.target:
            raise UsageError(f"--target: only a loopback HOST:PORT may be load-tested, got {args.target!r}")
    elif args.token_file or args.stats_file:
        raise UsageError("--token-file/--stats-file: only with --target (an own stack makes its own)")


# ------------------------------------------------------------------------------------------- report
def capacity(points: list[dict[str, Any]]) -> int:
    cap = 0
    for p in sorted(points, key=lambda p: p["robots"]):
        if not p["passed"]:
            break
        cap = p["robots"]
    return cap


def _command() -> str:
    prog = Path(sys.argv[0]).name
    head = ["python", "-m", "services.loadtest.cli"] if prog in ("cli.py", "__main__.py") else [prog]
    return shlex.join([*head, *sys.argv[1:]])


# ---------------------------------------------------------------------------------------------- run
def run(args: argparse.Namespace, settings: Settings) -> int:
    try:
        cost = build_cost_model(args)
        budget = float(args.budget if args.budget is not None else settings.steering.deadline_s)
        _check_args(args, budget)
        n, k = int(settings.steering.num_samples), int(settings.steering.num_candidates)
        ideal = cost.ideal(budget, k, margin_s=float(settings.steering.deadline_margin_s))
        loads = parse_robots(args.robots, ideal["robots"])
        load = args.load if args.load is not None else max(ideal["robots"], 1)
        loads = sorted(set(loads) | {load})
        warmup = 2 * (budget + cost.think_s) if args.warmup is None else args.warmup
        wall = len(loads) * (warmup + args.duration + 2 * budget) * args.time_scale + 15
        if wall > args.max_wall_s:
            raise UsageError(
                f"--max-wall-s: this sweep would take about {wall:.0f} s (> {args.max_wall_s:g}); "
                f"lower --duration, --time-scale or the number of --robots points"
            )
    except UsageError as exc:
        print(f"robocritic loadtest: {exc}", file=sys.stderr)
        return 2

    scale = args.time_scale
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    stack: OwnStack | None = None
    with tempfile.TemporaryDirectory(prefix="robocritic-loadtest-") as tmp:
        if args.target:
            target, stats_file = args.target, args.stats_file or ""
            token = Path(args.token_file).read_text().strip() if args.token_file else ""
        else:
            stats_file = str(Path(tmp) / "wm_stats.json")
            cost_file = cost.with_(time_scale=scale, stats_file=stats_file).write(
                Path(tmp) / "cost_model.json"
            )
            token = secrets.token_urlsafe(24)
            tree = stack_settings(settings, cost_file, budget, scale, max(loads), args)
            log = Path(args.server_log) if args.server_log else Path(tmp) / "server.log"
            try:
                stack = OwnStack(tree, Path(tmp), log, token, mode=args.stack_mode)
            except (RuntimeError, OSError) as exc:
                print(f"robocritic loadtest: {exc}", file=sys.stderr)
                with contextlib.suppress(OSError):
                    print("".join(log.read_text().splitlines(keepends=True)[-20:]), file=sys.stderr)
                return 1
            target = stack.target
        print(
            f"loadtest: {cost.name} on {target}, budget {budget:g} s, ideal {ideal['robots']} robots "
            f"({ideal['limited_by']}; lone step {ideal['lone_step_s']:.2f} s), time scale {scale:g}",
            flush=True,
        )
        points = []
        try:
            for r in loads:
                if stats_file:
                    wait_idle(stats_file, budget * scale * 2 + 5)
                res = run_point(
                    target=target,
                    token=token,
                    robots=r,
                    budget_s=budget,
                    time_scale=scale,
                    think_s=cost.think_s,
                    cycle_s=min(ideal["lone_step_s"], budget) + cost.think_s,
                    warmup_s=warmup,
                    duration_s=args.duration,
                    num_samples=n,
                    num_candidates=k,
                    stats_file=stats_file,
                    miss_rate=cost.spec_miss_rate,
                )
                pt = res.summary(scale, budget, args.max_fallback)
                points.append(pt)
                print(
                    f"  robots {r:3d}: p50 {pt['p50_s']} p95 {pt['p95_s']} p99 {pt['p99_s']} s, fallback "
                    f"{pt['fallback_rate']}, util {pt['utilisation']}, {pt['throughput_steps_per_s']} steps/s "
                    f"({pt['steered_steps_per_s']} steered), "
                    f"{pt['steps']} steps, failed {pt['failed']} {pt['errors'] or ''} "
                    f"mean batch policy {pt.get('mean_policy_batch')} critic {pt.get('mean_critic_batch')} "
                    f"{'PASS' if pt['passed'] else 'FAIL'}",
                    flush=True,
                )
                for e in res.setup_errors[:3]:
                    print(f"    {e}", file=sys.stderr)
        finally:
            server_rc = stack.stop() if stack is not None else None

    cap = capacity(points)
    at_load = next(p for p in points if p["robots"] == load)
    steps = sum(p["steps"] for p in points)
    skipped = sum(p["selections"].get("skipped", 0) for p in points)
    reduced = sum(p["selections"].get("reduced", 0) for p in points)
    if skipped or reduced:  # the trigger's measured shares: shorter cycles, fewer videos per step
        ideal["at_skip_share"] = cost.ideal(
            budget,
            k,
            margin_s=float(settings.steering.deadline_margin_s),
            skip_share=skipped / steps,
            reduced_share=reduced / steps,
            reduced_k=min(int(settings.steering.trigger_k), k) if reduced else 0,
        )
    report = {
        "budget_s": budget,
        "points": points,
        "capacity_robots": cap,
        "ideal_robots": ideal["robots"],
        "command": _command(),
        "requested_load": load,
        "passed_at_load": at_load["passed"],
        "capacity_vs_ideal": round(cap / ideal["robots"], 3) if ideal["robots"] else None,
        "ideal": ideal,
        "cost_model": cost.with_(time_scale=scale, stats_file="").to_dict(),
        "time_scale": scale,
        "steering": {
            "num_samples": n,
            "num_candidates": k,
            "shed": bool(settings.steering.shed),
            "pace": bool(settings.steering.pace),
            "skip_spread": float(settings.steering.skip_spread),
            "speculate": bool(settings.steering.speculate),
            "speculate_min_hit_rate": float(settings.steering.speculate_min_hit_rate),
        },
        "targets": {"max_fallback": args.max_fallback, "failed": 0, "p99_s_at_most": budget},
        "window": {"warmup_model_s": warmup, "duration_model_s": args.duration},
        "stack": "external " + target
        if args.target
        else f"own ({args.stack_mode}, loopback), server exit code {server_rc}",
        "machine": f"{platform.machine()} {os.cpu_count()} CPUs, Python {platform.python_version()}",
        "when": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    out.write_text(json.dumps(report, indent=1) + "\n")
    png = out.with_suffix(".png")
    plot(report, png)
    print(
        f"loadtest: capacity {cap} robots (ideal {ideal['robots']}); at {load} robots "
        f"{'PASS' if at_load['passed'] else 'FAIL'}; wrote {out} and {png}",
        flush=True,
    )
    return 0 if at_load["passed"] else 1


def main(argv: list[str] | None = None) -> int:
    """``python -m services.loadtest.cli`` until ``robocritic loadtest`` is registered."""
    from services.common.settings import load_settings, settings_error

    p = argparse.ArgumentParser(
        prog="robocritic loadtest", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--config")
    p.add_argument("--set", dest="overrides", action="append", default=[])
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        settings = load_settings(args.config, args.overrides)
    except (ValueError, FileNotFoundError) as exc:
        print(f"robocritic loadtest: bad settings: {settings_error(exc)}", file=sys.stderr)
        return 2
    return run(args, settings)


if __name__ == "__main__":
    sys.exit(main())
