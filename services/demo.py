"""``robocritic demo``: the main job on the embedded default, through the real serving stack.

It starts ``robocritic serve`` (a separate process: the orchestrator's gRPC server over the trained
Diffusion Policy, the simulator world model and the compact critic, plus the REST critic), then drives
simulated Meta-World robots as thin gRPC clients (``services/experiments/remote.py``: no models in the robot
processes) on initial conditions the policy never saw: every episode once with steering off (the base
policy) and once with steering on, same initial conditions and seeds, one stack. It prints a table
(success per task, mean, delta, fallbacks, step latency) and writes ``demo.json`` + plots into ``--out``;
the server records every episode under ``--out``/recordings (unless ``orchestrator.record_dir`` is set).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from services.common.net import free_port
from services.common.settings import Settings
from services.critic.named import is_critic_folder
from services.demo_report import plot, print_table, summarise  # noqa: F401  (the demo's report)
from services.sim.tasks import DEFAULT_TASKS, EVAL_ICS, sim_task

READY_PREFIX = "robocritic serve: ready"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--quick", action="store_true", help="2 initial conditions x 1 seed per task (<= 3 minutes)"
    )
    p.add_argument(
        "--ics", type=int, default=6, help="initial conditions per task (from the evaluation block)"
    )
    p.add_argument("--seeds", type=int, default=2, help="policy seeds per initial condition")
    p.add_argument("--tasks", nargs="*", default=list(DEFAULT_TASKS), type=sim_task)
    p.add_argument("--robots", type=int, default=2, help="simulated robots (client processes) at once")
    p.add_argument(
        "--mode", choices=("embedded", "ray"), default="embedded", help="how the stack serves the models"
    )
    p.add_argument(
        "--worldmodel",
        default=None,
        metavar="BACKEND[:PATH]",
        help="the world model the stack steers with (default: worldmodel.backend, the simulator); a "
        "learned one, e.g. framepred, makes the robots pixels-only (no simulator snapshot sent)",
    )
    p.add_argument(
        "--speculate",
        action="store_true",
        help="a third arm: steered with pipelined steering (session option speculate)",
    )
    p.add_argument(
        "--real-time",
        action="store_true",
        help="robots execute each chunk in real time (execute_steps actions at --control-hz) and send "
        "the next observation only then; idle time per re-plan is then the wait for each chunk",
    )
    p.add_argument(
        "--control-hz", type=float, default=0.0, help="--real-time's rate (default: policy.control_hz)"
    )
    p.add_argument(
        "--obs-noise",
        type=float,
        default=0.0,
        metavar="SIGMA",
        help="Gaussian noise (state units) on the state robots send, every arm alike",
    )
    p.add_argument("--out", default="reports/demo", help="report folder (demo.json, plots, server log)")
    p.add_argument("--startup-timeout", type=float, default=300.0, help="seconds to wait for the stack")
    p.add_argument(
        "--viewer-episodes",
        type=int,
        default=None,
        help="cap on the recorded episodes exported to viewer.html (default: all)",
    )


def remote_robots(settings: Settings, address: str, robot: str, control_hz: float, obs_noise: float) -> dict:
    """A ``RunSpec``'s fields for simulated robots that drive the stack at ``address`` over gRPC (the
    remote selector): ``robot`` full or pixels, executing in real time at ``control_hz`` (0: at once),
    Gaussian ``obs_noise`` on the state they send."""
    from services.experiments.protocol import DEFAULT_MAX_STEPS, max_steps_per_task

    return dict(
        policy_path=settings.policy.path,
        selector="remote",
        address=address,
        token=settings.orchestrator.auth_token,
        max_steps=max_steps_per_task(settings.policy.path),
        default_max_steps=DEFAULT_MAX_STEPS,
        camera=settings.worldmodel.camera,
        size=settings.worldmodel.image_size,
        step_timeout_s=settings.steering.deadline_s + 5.0,
        robot=robot,
        control_hz=control_hz,
        obs_noise=obs_noise,
    )


class ServerProcess:
    """``robocritic serve`` in a child process with its own settings file; stdout/stderr to a log."""

    def __init__(self, settings: Settings, mode: str, log_path: Path) -> None:
        import yaml

        self.grpc_port, self.http_port = free_port(), free_port()
        cfg = settings.model_dump(mode="json")
        self._cfg = tempfile.NamedTemporaryFile("w", suffix=".yaml", prefix="robocritic-demo-", delete=False)
        yaml.safe_dump(cfg, self._cfg)
        self._cfg.close()
        cmd = [
            sys.executable,
            "-m",
            "services.cli",
            "--config",
            self._cfg.name,
            "serve",
            "--mode",
            mode,
            "--grpc-port",
            str(self.grpc_port),
            "--http-port",
            str(self.http_port),
            "--log-level",
            "WARNING",
        ]
        env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONUNBUFFERED="1")
        self.log = log_path.open("w")
        self.proc = subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=self.log,
            text=True,
            env=env,
            cwd=Path(__file__).resolve().parents[1],
        )
        self._ready = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.log.write(line)
            self.log.flush()
            if line.startswith(READY_PREFIX):
                self._ready.set()

    def wait_ready(self, timeout: float) -> bool:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if self._ready.wait(0.2):
                return True
            if self.proc.poll() is not None:
                return False
        return False

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.grpc_port}"

    def stop(self, timeout: float = 30.0) -> int | None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)  # drains in-flight steps
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._reader.join(2)
        self.log.close()
        os.unlink(self._cfg.name)
        return self.proc.returncode


def missing_model(settings: Settings) -> str | None:
    """The message for a policy or critic path that holds no trained model, else None."""
    if not (Path(settings.policy.path) / "config.json").is_file():
        return f"no trained policy at {settings.policy.path} (settings policy.path)"
    if not is_critic_folder(settings.critic.path):
        return f"no trained critic at {settings.critic.path} (settings critic.path)"
    return None


def run(args: argparse.Namespace, settings: Settings) -> int:
    missing = missing_model(settings)
    if missing:
        print(f"robocritic demo: {missing}", file=sys.stderr)
        return 2
    from services.sim.rollout import ROBOT_SENDS
    from services.sim.tasks import TASK_DESCRIPTIONS

    unknown = sorted(set(args.tasks) - set(TASK_DESCRIPTIONS))
    if not args.tasks or unknown:
        print(
            f"robocritic demo: --tasks: unknown {unknown or 'empty'}; known: {sorted(TASK_DESCRIPTIONS)}",
            file=sys.stderr,
        )
        return 2
    n_ics, seeds = (2, 1) if args.quick else (args.ics, args.seeds)
    if n_ics < 1 or seeds < 1 or args.robots < 1:
        print("robocritic demo: --ics, --seeds and --robots must be >= 1", file=sys.stderr)
        return 2
    from services.experiments.latency_report import arm_summary
    from services.experiments.runner import RunSpec, jobs_for, run_jobs, to_dicts
    from services.worldmodel.factory import with_steering_defaults

    if args.worldmodel:
        from services.experiments.arms import parse_worldmodel

        backend, path = parse_worldmodel(args.worldmodel)
        wm = settings.worldmodel.model_copy(update={"backend": backend, "path": path})
        settings = settings.model_copy(update={"worldmodel": wm})
    settings, own = with_steering_defaults(settings)
    if own:  # a learned world model's own steering defaults, unless the settings give them
        print(f"robocritic demo: steering {own} (the world model's steer_samples)", file=sys.stderr)
    robot = "full" if settings.worldmodel.backend == "sim" else "pixels"
    hz = (args.control_hz or settings.policy.control_hz) if args.real_time else 0.0
    if args.real_time and hz <= 0:
        print("robocritic demo: --real-time needs --control-hz or policy.control_hz > 0", file=sys.stderr)
        return 2
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    if not settings.orchestrator.record_dir:  # every demo episode is recorded (viewer, critic training)
        orch = settings.orchestrator.model_copy(
            update={"record_dir": str((out_dir / "recordings").resolve())}
        )
        settings = settings.model_copy(update={"orchestrator": orch})
    t0 = time.monotonic()
    server = ServerProcess(settings, args.mode, out_dir / "server.log")
    try:
        if not server.wait_ready(args.startup_timeout):
            print(
                f"robocritic demo: the stack did not come up (see {out_dir / 'server.log'})", file=sys.stderr
            )
            return 1
        t_up = time.monotonic() - t0
        print(
            f"stack up in {t_up:.1f} s ({args.mode}, gRPC {server.address}); driving {args.robots} robots",
            file=sys.stderr,
        )
        st = settings.steering
        common = remote_robots(settings, server.address, robot, hz, args.obs_noise)
        jobs = jobs_for(args.tasks, range(EVAL_ICS.start, EVAL_ICS.start + n_ics), range(seeds))

        def arm(steering: bool, speculate: bool = False) -> RunSpec:
            opts = {"execute_steps": st.execute_steps, "speculate": speculate}
            return RunSpec(steering=steering, options=opts, **common)

        base = run_jobs(arm(False), jobs, args.robots, desc="base (steering off)")
        steered = run_jobs(arm(True), jobs, args.robots, desc="steered")
        spec = run_jobs(arm(True, True), jobs, args.robots, desc="speculative") if args.speculate else []
    finally:
        rc = server.stop()
    result = summarise(base, steered, list(args.tasks))
    result["arms"] = {
        name: arm_summary(rs)
        for name, rs in (("base", base), ("steered", steered), ("speculative", spec))
        if rs
    }
    result["protocol"] = {
        "mode": args.mode,
        "ics": [EVAL_ICS.start, EVAL_ICS.start + n_ics],
        "seeds": seeds,
        "robots": args.robots,
        "num_samples": st.num_samples,
        "num_candidates": st.num_candidates,
        "execute_steps": st.execute_steps,
        "deadline_s": st.deadline_s,
        "critic": settings.critic.backend,
        "worldmodel": settings.worldmodel.backend,
        "worldmodel_path": settings.worldmodel.path,
        "robot": robot,
        "robot_sends": list(ROBOT_SENDS[robot]),
        "real_time_control_hz": hz,
        "obs_noise_sigma": args.obs_noise,
        "speculate_state_tolerance": st.speculate_state_tolerance,
    }
    result["wall_s"] = {"startup": round(t_up, 1), "total": round(time.monotonic() - t0, 1)}
    result["server_exit_code"] = rc
    result["command"] = "robocritic " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    (out_dir / "demo.json").write_text(json.dumps(result, indent=1) + "\n")
    with (out_dir / "episodes.jsonl").open("w") as f:
        for rec in to_dicts(base) + to_dicts(steered) + to_dicts(spec):
            f.write(json.dumps(rec) + "\n")
    plot(result, [x for r in steered for x in r.step_ms], out_dir)
    print_table(result)
    print(
        f"wrote {out_dir / 'demo.json'}, demo.png, demo_latency.png (demo_idle.png with --speculate), episodes.jsonl",
        file=sys.stderr,
    )
    record_dir = Path(settings.orchestrator.record_dir)
    if (record_dir / "episodes" / "index.jsonl").is_file():
        from services.viewer.export import link_report

        page = link_report(out_dir, record_dir, max_episodes=args.viewer_episodes)
        print(f"viewer: {page} (static); live: robocritic view {record_dir}", file=sys.stderr)
    return 0
