"""The thin client distribution end to end, in the default run as CI's own check of it (a wheel build, a
fresh virtualenv and pip installing its four dependencies from the package registry: 7 s here with pip's
cache): ``pip wheel packages/robocritic-client``, a plain
``python -m venv`` (no system site-packages), ``pip install`` of the wheel, and a robot in that
interpreter driving sessions (sync, stream and asyncio) against an orchestrator served by this test."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.integration.orchestrator.conftest import loop_thread  # noqa: F401

pytestmark = [pytest.mark.integration, pytest.mark.timeout(900)]
ROOT = Path(__file__).resolve().parents[3]

ROBOT = r"""
import asyncio, importlib.util, json, sys
import numpy as np
from robocritic_client import AsyncRobotClient, Observation, RobotClient

target = sys.argv[1]
def obs(seq):
    rng = np.random.default_rng(seq)
    return Observation(task="push-v3", state=rng.standard_normal((2, 39)).astype(np.float32),
                       images={"corner": rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)})

out = {"torch": importlib.util.find_spec("torch") is not None, "ray": importlib.util.find_spec("ray") is not None}
with RobotClient(target) as c:
    info = c.open_session(task="push-v3", num_samples=12, num_candidates=3)
    out["shape"] = [info.action_horizon, info.action_dim]
    out["steps"] = [list(c.step(obs(i), timeout=10).actions.shape) for i in range(2)]
    with c.stream() as s:
        s.send(obs(2))
        out["streamed"] = s.recv(timeout=10).seq
    out["totals"] = c.end_session("success")

async def main():
    async with AsyncRobotClient(target) as c:
        await c.open_session(task="push-v3", num_samples=12, num_candidates=3)
        ch = await c.step(obs(0), timeout=10)
        async with c.stream() as s:
            await s.send(obs(1))
            streamed = (await s.recv(timeout=10)).seq
        return [ch.fallback, streamed, await c.end_session("failure")]

out["aio"] = asyncio.run(main())
print(json.dumps(out))
"""


def test_wheel_in_a_fresh_venv_drives_a_session(tmp_path, loop_thread):  # noqa: F811
    dist, venv = tmp_path / "dist", tmp_path / "venv"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            str(ROOT / "packages/robocritic-client"),
            "-w",
            str(dist),
        ],
        check=True,
        timeout=300,
    )
    (wheel,) = dist.glob("robocritic_client-*.whl")
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    py = venv / "bin/python"
    subprocess.run([str(py), "-m", "pip", "install", "-q", str(wheel)], check=True, timeout=600)
    frozen = subprocess.run(
        [str(py), "-m", "pip", "freeze"], capture_output=True, text=True, check=True
    ).stdout
    names = {line.split("==")[0].split(" @ ")[0].lower().replace("_", "-") for line in frozen.splitlines()}
    assert {"grpcio", "protobuf", "numpy", "pillow", "robocritic-client"} <= names
    assert not names & {"torch", "ray", "pydantic", "fastapi", "transformers"}, names
    srv = loop_thread.start()
    run = subprocess.run(
        [str(py), "-c", ROBOT, f"127.0.0.1:{srv.port}"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    out = json.loads(run.stdout)
    assert out["torch"] is False and out["ray"] is False
    assert out["shape"] == [8, 4] and out["steps"] == [[8, 4], [8, 4]] and out["streamed"] == 2
    assert out["totals"] == {"steps": 3, "fallbacks": 0, "dropped_observations": 0, "flagged": 0}
    assert out["aio"] == [False, 1, {"steps": 2, "fallbacks": 0, "dropped_observations": 0, "flagged": 0}]
