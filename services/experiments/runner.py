"""Runs many Meta-World episodes (task x initial condition x seed) with one selector, in parallel worker
processes, optionally recording them in the dataset format. Used by ``robocritic collect``, ``policy
eval`` and the steering evaluation.

Everything a worker needs travels as a plain ``RunSpec`` (specs.py: strings and numbers): each worker loads its own
policy / critic / simulator once and keeps one env per task, re-pinned to each initial condition.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from services.episodes.smoothness import seam_jerk
from services.experiments.slow_replicas import SlowReplicaWorldModel, episode_counts
from services.experiments.specs import EpisodeResult, Job, RunSpec, to_dicts
from services.experiments.success import finite_or_none
from services.orchestrator.session_options import SESSION_OPTIONS
from services.orchestrator.step import StepOptions
from services.orchestrator.trigger import TriggerModel

# The run's data types live in specs.py; callers import them from here with run_jobs.
__all__ = ["EpisodeResult", "Job", "RunSpec", "jobs_for", "run_jobs", "to_dicts"]

_W: dict[str, Any] = {}  # per worker process: built once by _init

# The options a remote robot asks for as session options (the rest are the server's settings), derived so
# a new session option reaches remote arms: task, steering and seed are the remote selector's own
# arguments, the robot executes the spec's execute_steps, and debias stays the server's setting here.
_REMOTE_OPTIONS = tuple(
    n for n in SESSION_OPTIONS if n not in ("task", "steering", "seed", "execute_steps", "debias")
)


def _init(spec: RunSpec) -> None:
    _W.clear()
    _W["spec"] = spec
    _W["envs"] = {}
    if spec.selector == "remote":
        _init_remote(spec)
        return
    os.environ.setdefault("OMP_NUM_THREADS", str(spec.torch_threads))
    import torch

    from services.policy.factory import make_policy

    torch.set_num_threads(spec.torch_threads)
    _W["policy"] = make_policy("diffusion", spec.policy_path)
    _W["options"] = StepOptions(
        **spec.options, trigger=TriggerModel.load(spec.skip_model) if spec.skip_model else None
    )
    if spec.selector == "oracle" or (
        spec.selector == "critic" and (spec.worldmodel_backend == "sim" or spec.diagnose)
    ):
        from services.worldmodel.sim import SimWorldModel

        _W["truth"] = SimWorldModel(camera=spec.camera, size=spec.size, workers=0)
    if spec.selector == "critic":
        _W["wm"] = _W["truth"] if spec.worldmodel_backend == "sim" else _learned_worldmodel(spec)
        if spec.slow_replicas is not None:
            _W["wm"] = SlowReplicaWorldModel(_W["wm"], spec.slow_replicas)
            if not spec.diagnose:  # the wrapper is not the truth: no second simulation per step
                _W.pop("truth", None)
        from services.common.capabilities import CameraCheckedCritic
        from services.critic.factory import make_critic

        _W["critic"] = make_critic(spec.critic_backend, spec.critic_path)
        if isinstance(
            _W["critic"], CameraCheckedCritic
        ):  # a camera mismatch fails here, not as per-step fallbacks
            _W["critic"].check_camera(spec.camera)
    _init_writer(spec)


def _learned_worldmodel(spec: RunSpec) -> Any:
    from services.common.settings import WorldModelSettings
    from services.worldmodel.factory import make_worldmodel

    return make_worldmodel(
        WorldModelSettings(
            backend=spec.worldmodel_backend,
            path=spec.worldmodel_path,
            camera=spec.camera,
            image_size=spec.size,
        )
    )


def _init_remote(spec: RunSpec) -> None:
    """A thin robot: no policy or models in this process, only the simulator and a gRPC client."""
    from services.orchestrator.client import RobotClient
    from services.sim.rollout import EXECUTE_STEPS

    _W["client"] = RobotClient(spec.address, token=spec.token or None, client_name="robocritic-sim-robot")
    _W["execute_steps"] = int(spec.options.get("execute_steps", EXECUTE_STEPS))
    _init_writer(spec)


def _init_writer(spec: RunSpec) -> None:
    if spec.record_dir:
        from services.episodes.store import EpisodeWriter

        _W["writer"] = EpisodeWriter(spec.record_dir)


def _env(task: str, ic: int, pool: str = "envs"):
    """This worker's env for ``task``, reset to ``ic``. The branch selector drives its own pool: its env
    must not be the episode's env."""
    from services.sim.env import SimEnv

    envs = _W.setdefault(pool, {})
    spec: RunSpec = _W["spec"]
    if task not in envs:
        envs[task] = SimEnv(task, ic, camera=spec.camera, size=spec.size)
    else:
        envs[task].set_initial_condition(ic)
    return envs[task]


def _selector(job: Job):
    from services.experiments.selectors import BaseSelector, OracleSelector, SteeredSelector

    spec: RunSpec = _W["spec"]
    if spec.selector == "base":
        return BaseSelector(_W["policy"], seed=job.seed, ic=job.ic)
    if spec.selector == "oracle":
        return OracleSelector(_W["policy"], _W["truth"], _W["options"], seed=job.seed, ic=job.ic)
    if spec.selector == "branch":
        from services.experiments.branches import BranchSelector

        return BranchSelector(
            _W["policy"],
            _env(job.task, job.ic, "branch_envs"),
            _W["options"],
            seed=job.seed,
            ic=job.ic,
            follow=spec.branch_follow,
        )
    if spec.selector == "remote":
        from services.experiments.remote import RemoteSelector
        from services.sim.rollout import robot_sends

        opts = {k: v for k, v in spec.options.items() if k in _REMOTE_OPTIONS}
        return RemoteSelector(
            _W["client"],
            job.task,
            steering=spec.steering,
            seed=job.seed,
            step_timeout_s=spec.step_timeout_s,
            options=opts,
            robot=spec.robot,
            sends=robot_sends(spec.robot, spec.camera),
            execute_s=_W["execute_steps"] / spec.control_hz if spec.control_hz > 0 else 0.0,
            obs_noise=spec.obs_noise,
            ic=job.ic,
        )
    if spec.selector == "critic":
        return SteeredSelector(
            _W["policy"],
            _W["wm"],
            _W["critic"],
            _W["options"],
            seed=job.seed,
            ic=job.ic,
            truth=_W.get("truth"),
            robot=spec.robot,
        )
    raise ValueError(f"unknown selector {spec.selector!r}")


def _run(job: Job) -> EpisodeResult:
    from services.sim.rollout import run_episode

    spec: RunSpec = _W["spec"]
    choose = _selector(job)
    execute = _W["execute_steps"] if "execute_steps" in _W else _W["options"].execute_steps
    t0 = time.perf_counter()
    try:
        ep = run_episode(
            _env(job.task, job.ic),
            choose,
            execute_steps=execute,
            max_steps=spec.max_steps.get(job.task, spec.default_max_steps),
            frame_stride=spec.frame_stride,
            seed=job.seed,
            kind=spec.kind,
            meta={"selector": spec.selector},
        )
        if hasattr(choose, "finish"):
            choose.finish(bool(ep.success))
    finally:
        if hasattr(choose, "close"):
            choose.close()
    if "writer" in _W:
        # A branch run records the candidates it rolled out, not the base trajectory they branched from.
        for e in getattr(choose, "branches", None) or [ep]:
            _W["writer"].append(e)
    res = replace(_summarise(job, spec.selector, ep), wall_s=time.perf_counter() - t0)
    if hasattr(choose, "fallback_reasons"):
        res = replace(res, fallback_reasons=dict(choose.fallback_reasons))
    if isinstance(_W.get("wm"), SlowReplicaWorldModel):
        res = replace(res, **episode_counts(_W["wm"].take_routes(), ep.extras.get("fallback", ())))
    return res


def _summarise(job: Job, selector: str, ep: Any) -> EpisodeResult:
    x = ep.extras
    cand_succ: list[int] = []
    chosen_succ: list[bool] = []
    ranks: list[int] = []
    if "cand_success" in x and "chosen" in x:
        for cs, cp, ch in zip(x["cand_success"], x["cand_progress"], x["chosen"], strict=True):
            order = np.lexsort((-cp, ~cs))  # successes first, then progress
            cand_succ.append(int(cs.sum()))
            c = int(ch) if int(ch) >= 0 else 0
            chosen_succ.append(bool(cs[c]))
            ranks.append(int(np.nonzero(order == c)[0][0]))
    return EpisodeResult(
        task=job.task,
        ic=job.ic,
        seed=job.seed,
        selector=selector,
        success=bool(ep.success),
        length=int(ep.length),
        first_success=ep.first_success_step,
        replans=int(len(x["replan_steps"])),
        fallbacks=int(np.sum(x["fallback"])) if "fallback" in x else 0,
        cand_successes=cand_succ,
        chosen_success=chosen_succ,
        chosen_rank=ranks,
        **{
            k: [float(v) for v in x[k]]
            for k in ("step_ms", "server_ms", "model_ms", "fps_spread", "switch_margin")
            if k in x
        },
        **{
            k: int(np.sum(x[k]))
            for k in ("skipped", "partial", "without_base", "reduced", "predicted", "kept_base")
            if k in x
        },
        **_speculation(x),
        seam_jerk=finite_or_none(seam_jerk(ep.actions, x["replan_steps"])),
    )


def _speculation(x: dict[str, Any]) -> dict[str, Any]:
    if "speculation" not in x:
        return {}
    outcomes = [str(v) for v in x["speculation"]]
    return {
        "speculation": outcomes,
        "spec_hits": outcomes.count("hit"),
        "spec_misses": outcomes.count("miss"),
    }


def run_jobs(
    spec: RunSpec, jobs: Sequence[Job], workers: int = 2, progress: bool = True, desc: str | None = None
) -> list[EpisodeResult]:
    """Run every job; ``workers=0`` runs in this process. Results come back in job order."""
    from tqdm import tqdm

    bar = tqdm(
        total=len(jobs), desc=desc or spec.selector, disable=not progress, file=sys.stderr, dynamic_ncols=True
    )
    results: dict[int, EpisodeResult] = {}
    ok = 0
    try:
        if workers <= 0:
            _init(spec)
            for i, job in enumerate(jobs):
                results[i] = _run(job)
                ok += results[i].success
                bar.update(1)
                bar.set_postfix(success=f"{ok / (i + 1):.2f}")
        else:
            ctx = mp.get_context("spawn")
            with ctx.Pool(workers, initializer=_init, initargs=(spec,)) as pool:
                for n, (i, res) in enumerate(pool.imap_unordered(_indexed_run, list(enumerate(jobs))), 1):
                    results[i] = res
                    ok += res.success
                    bar.update(1)
                    bar.set_postfix(success=f"{ok / n:.2f}")
    finally:
        bar.close()
        if workers <= 0:
            _close_worker()
    return [results[i] for i in range(len(jobs))]


def _indexed_run(item: tuple[int, Job]) -> tuple[int, EpisodeResult]:
    try:
        return item[0], _run(item[1])
    except Exception as exc:
        # The pool pickles what a worker raises: a gRPC error holds locks and would arrive as a pickling
        # error that hides its status and message.
        job = item[1]
        raise RuntimeError(f"{job.task} ic {job.ic} seed {job.seed}: {type(exc).__name__}: {exc}") from None


def _close_worker() -> None:
    for env in [*_W.get("envs", {}).values(), *_W.get("branch_envs", {}).values()]:
        env.close()
    if "client" in _W:
        _W["client"].close()
    for name in ("wm", "truth"):
        if name in _W and (name == "wm" or _W[name] is not _W.get("wm")):
            _W[name].close()
    _W.clear()


def jobs_for(tasks: Iterable[str], ics: Iterable[int], seeds: Iterable[int]) -> list[Job]:
    seeds, ics = list(seeds), list(ics)
    return [Job(t, ic, s) for t in tasks for s in seeds for ic in ics]
