"""``robocritic loadtest`` end to end (as ``python -m services.loadtest.cli``): its own stack in a child
process with the latency backends, simulated robots over gRPC on loopback, the JSON report and the PNG;
overload is refused quickly with RESOURCE_EXHAUSTED or shed at once; the stack can run in Ray Serve; bad
input exits 2 naming the option. Time scale 0.01-0.1: a 25 s model step sleeps 0.25-2.5 s."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]


def _run(tmp_path, *args: str, timeout: float = 90) -> tuple[subprocess.CompletedProcess, dict | None]:
    out = tmp_path / "lt.json"
    env = {k: v for k, v in os.environ.items() if not k.startswith("ROBOCRITIC_")} | {"OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "services.loadtest.cli", "--out", str(out), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )
    return proc, (json.loads(out.read_text()) if out.is_file() else None)


def test_sweep_reports_latency_fallback_and_utilisation(tmp_path):
    proc, rep = _run(
        tmp_path,
        "--preset",
        "distilled-a100",
        "--time-scale",
        "0.01",
        "--robots",
        "1,2",
        "--load",
        "1",
        "--duration",
        "120",
        "--warmup",
        "20",
    )
    assert rep is not None, proc.stderr
    assert {"budget_s", "points", "capacity_robots", "ideal_robots", "command"} <= set(rep)
    assert rep["budget_s"] == 25.0 and rep["ideal_robots"] == 6 and rep["time_scale"] == 0.01
    assert rep["command"].startswith("python -m services.loadtest.cli") and "--robots 1,2" in rep["command"]
    pts = {p["robots"]: p for p in rep["points"]}
    assert set(pts) == {1, 2}
    for p in pts.values():
        assert {"robots", "p50_s", "p95_s", "p99_s", "fallback_rate", "utilisation"} <= set(p)
        assert p["steps"] > 0 and p["failed"] == 0, p
        assert p["p50_s"] <= p["p95_s"] <= p["p99_s"] <= rep["budget_s"] + 1.0
    one = pts[1]
    # a lone step is policy + one wave of videos + critic = 7.3 model s; ~13 cycles in the window
    assert 7.3 <= one["p50_s"] < 7.3 + 4.0, one
    assert one["fallback_rate"] == 0.0
    # 5 of 8 slots busy for 6.25 s of every ~9 s cycle
    assert 0.25 < one["utilisation"] < 0.55, one
    assert pts[2]["utilisation"] > one["utilisation"]
    assert pts[2]["throughput_steps_per_s"] > one["throughput_steps_per_s"]
    # the batches that formed in the stack under test: a lone robot's are all of one step
    assert one["mean_policy_batch"] == 1.0 and one["mean_critic_batch"] == 1.0, one
    assert set(one["batch_sizes"]) == {"policy", "critic"} and pts[2]["mean_policy_batch"] >= 1.0
    assert proc.returncode == (0 if rep["passed_at_load"] else 1)
    assert (tmp_path / "lt.png").stat().st_size > 10_000
    assert "exit code 0" in rep["stack"]  # the stack under test drained and stopped cleanly


def test_overload_is_refused_quickly_and_queues_stay_bounded(tmp_path):
    proc, rep = _run(
        tmp_path,
        "--preset",
        "distilled-a100",
        "--time-scale",
        "0.01",
        "--robots",
        "6",
        "--load",
        "6",
        "--duration",
        "80",
        "--warmup",
        "10",
        "--max-concurrent-steps",
        "1",
        "--max-queued-steps",
        "0",
    )
    assert rep is not None, proc.stderr
    (p,) = rep["points"]
    assert p["errors"].get("RESOURCE_EXHAUSTED", 0) > 0, p
    assert set(p["errors"]) <= {"RESOURCE_EXHAUSTED"}, p
    # refusals come back in a fraction of a real second, never after waiting out a step
    assert p["failed_p99_s"] * rep["time_scale"] < 0.25, p
    # admitted steps still answer within their deadline (no queue grows behind the one planning slot)
    assert p["max_s"] <= rep["budget_s"] + 1.0, p
    assert not p["passed"] and proc.returncode == 1
    assert rep["capacity_robots"] == 0


def test_past_capacity_steps_are_shed_at_once_and_goodput_holds(tmp_path):
    common = (
        "--preset",
        "paper-a100-sp8",
        "--time-scale",
        "0.02",
        "--robots",
        "3",
        "--load",
        "3",
        "--duration",
        "200",
        "--warmup",
        "30",
    )
    _, shed = _run(tmp_path, *common)
    _, unshed = _run(tmp_path, *common, "--set", "steering.shed=false")
    assert shed is not None and unshed is not None
    (on,), (off,) = shed["points"], unshed["points"]
    assert shed["steering"]["shed"] is True and unshed["steering"]["shed"] is False
    # 3 robots on a node that holds 1: with shedding the others' steps fall back at once...
    assert on["fallback_reasons"].get("world_model_shed", 0) > 0 and on["p50_s"] < 3.0, on
    assert on["steered_steps_per_s"] > 0.02, on  # ...and the node keeps steering (1 robot: ~0.045/s)
    # without it every step waits behind videos that end after its deadline
    assert "world_model_shed" not in off["fallback_reasons"] and off["p50_s"] > 20.0, off
    assert on["steered_steps_per_s"] > off["steered_steps_per_s"]


def test_speculating_robots_are_answered_by_hits_and_misses_as_they_move(tmp_path):
    # 1 robot, 7.3 model-s steps and 1.6 s of execution: a hit's plan started 1.6 s before its
    # observation arrived, so it waits ~5.7 s; a miss plans afresh (~7.3 s); half the observations miss.
    proc, rep = _run(
        tmp_path,
        "--preset", "distilled-a100", "--time-scale", "0.02", "--robots", "1", "--load", "1",
        "--duration", "200", "--warmup", "20", "--cost", "spec_miss_rate=0.5",
        "--set", "steering.speculate=true",
    )  # fmt: skip
    assert rep is not None, proc.stderr
    (p,) = rep["points"]
    assert rep["steering"]["speculate"] is True and rep["cost_model"]["spec_miss_rate"] == 0.5
    spec = p["speculation"]
    assert spec.get("hit", 0) >= 3 and spec.get("miss", 0) >= 3, p
    assert p["failed"] == 0 and p["fallback_rate"] == 0.0, p
    lat = p["speculation_latency_s"]
    assert lat["hit"]["max"] < lat["miss"]["min"], lat  # every hit was answered sooner than any miss
    assert lat["miss"]["p50"] - lat["hit"]["p50"] > 1.0, lat  # by about the execution it planned behind


@pytest.mark.timeout(240)
def test_the_stack_under_test_can_run_the_models_in_ray_serve(tmp_path):
    # time scale 0.1, not 0.02: each step also pays Serve's real hops (70-145 ms on 2-CPU boxes, measured),
    # which at 0.02 count 50x as model seconds and pushed p50 past the bound on a loaded CI run
    proc, rep = _run(
        tmp_path,
        "--stack-mode",
        "ray",
        "--preset",
        "distilled-a100",
        "--time-scale",
        "0.1",
        "--robots",
        "2",
        "--load",
        "2",
        "--duration",
        "100",
        "--warmup",
        "20",
        timeout=220,
    )
    assert rep is not None, proc.stderr
    (p,) = rep["points"]
    assert rep["stack"].startswith("own (ray") and "exit code 0" in rep["stack"], rep["stack"]
    assert p["steps"] > 0 and p["failed"] == 0, p
    # a step's model cost (7.3 s) plus the two robots' videos sharing 8 slots: the latency backends ran in the replicas
    assert 7.3 <= p["p50_s"] < 7.3 + 6.0, p
    assert p["utilisation"] is not None and p["utilisation"] > 0.2, p  # the replica wrote its slot accounting


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--time-scale", "2"], "--time-scale"),
        (["--target", "10.0.0.7:50051"], "--target"),
        (["--robots", "0-3"], "--robots"),
        (["--cost", "gpus=0"], "'gpus'"),
        (["--preset", "nope"], "--preset"),
        (["--duration", "100000", "--time-scale", "1"], "--max-wall-s"),
    ],
)
def test_bad_input_exits_2_naming_the_option(tmp_path, args, needle):
    proc, rep = _run(tmp_path, *args, timeout=30)
    assert proc.returncode == 2 and needle in proc.stderr and rep is None, proc.stderr
