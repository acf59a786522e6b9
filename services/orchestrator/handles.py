"""Async ``Policy`` / ``WorldModel`` / ``Critic`` implementations over Ray Serve DeploymentHandles.

The orchestrator builds ``Steerer(PolicyHandle(h1), WorldModelHandle(h2), CriticHandle(h3))`` and runs
the pure steering core itself; these adapters only translate a verb into ``await handle.<verb>.remote``.

Frames cross once. ``WorldModelHandle.predict`` does not return pixels: it returns the world model
replica's :class:`~services.worldmodel.deployment.FrameSet` (an object-store reference plus shape), which
the steering core passes through untouched to ``CriticHandle.compare_set`` (it only does so for critics
that take frames by index). That adapter hands the reference to the critic deployment as a top-level
argument, so Ray resolves it inside the critic replica: frames go world-model replica -> critic replica
without passing through this process. The world model's small reply still arrives here, so a late,
failing or malformed world model is attributed to the world-model stage (deadline, error, shape check).

Adapter module: it imports ray, so only processes that have ray installed import it (the core does not).
"""

from __future__ import annotations

import asyncio
import time
from typing import Any

import numpy as np
import ray
from ray import serve
from ray.exceptions import RayTaskError
from ray.serve.exceptions import RayServeException
from ray.serve.handle import DeploymentHandle, DeploymentResponse

from services.common.obs_fields import ALL, ObservationFields
from services.common.types import Observation
from services.worldmodel.deployment import FrameSet

APP_NAME = "robocritic"
POLICY, WORLDMODEL, CRITIC, INGRESS = "policy", "worldmodel", "critic", "ingress"


async def _result(response: DeploymentResponse) -> Any:
    """Await a handle call. If the step gives up on it (deadline -> cancelled), cancel the request too,
    so a late call does not keep a replica's queue or batch slot busy for an answer nobody reads. A
    replica's exception is re-raised as itself (``ValueError: ...``), not as Ray's wrapper, whose text
    carries the remote traceback (the step's fallback detail must never hold one)."""
    try:
        return await response
    except asyncio.CancelledError:
        response.cancel()
        raise
    except RayTaskError as exc:
        cause = getattr(exc, "cause", None)
        if isinstance(cause, Exception):
            raise cause from None
        raise


class _Fields:
    """The fields a deployment's backend reads, asked once (on the first call) and kept: each step then
    sends only those (a state-conditioned policy or the simulator gets no camera frames). A deployment
    that cannot say gets everything."""

    def __init__(self, handle: DeploymentHandle) -> None:
        self._handle, self._fields, self._lock = handle, None, asyncio.Lock()

    async def keep(self, obs: Observation) -> Observation:
        if self._fields is None:
            async with self._lock:
                if self._fields is None:
                    self._fields = await self._ask()
        return self._fields.keep(obs)

    async def _ask(self) -> ObservationFields:
        try:
            fields = await _result(self._handle.observation_fields.remote())
        except AttributeError:  # a stand-in handle without the verb
            return ALL
        except RayServeException as exc:  # a deployment without it (an app built before it): everything
            if "does not exist" in str(exc):  # Serve 2.61's words; tests/integration/serve/test_app.py checks
                return ALL
            raise
        return fields if isinstance(fields, ObservationFields) else ALL


class PolicyHandle:
    def __init__(self, handle: DeploymentHandle) -> None:
        self.handle = handle
        self._fields = _Fields(handle)

    async def sample(self, obs: Observation, n: int, seed: int | None = None) -> np.ndarray:
        obs = await self._fields.keep(obs)
        return await _result(self.handle.sample.remote(obs, int(n), None if seed is None else int(seed)))


class WorldModelHandle:
    """``predict`` returns a :class:`FrameSet` (by reference, the default) or, with
    ``by_reference=False``, the frames themselves (for critics without ``compare_set``)."""

    def __init__(self, handle: DeploymentHandle, *, by_reference: bool = True) -> None:
        self.handle, self.by_reference = handle, by_reference
        self._fields = _Fields(handle)

    async def predict(self, obs: Observation, candidates: np.ndarray,
                      deadline_s: float | None = None) -> FrameSet | np.ndarray:
        cands = np.asarray(candidates)
        obs = await self._fields.keep(obs)
        # Sent as a wall-clock instant: the request may wait in Serve's router (this process) before a
        # replica takes it, and that wait must count against the time left.
        at = None if deadline_s is None else time.time() + float(deadline_s)
        if not self.by_reference:
            return await _result(self.handle.predict.remote(obs, cands, at))
        frames: FrameSet = await _result(self.handle.predict_ref.remote(obs, cands, at))
        shape = tuple(frames.shape)
        if len(shape) != 4 or shape[0] != len(cands) or shape[3] != 3 or frames.dtype != "uint8":
            raise ValueError(f"world model returned frames of shape {shape} dtype {frames.dtype}")
        return frames


def frames_by_reference(setting: str, *, joined: bool) -> bool:
    """``orchestrator.serve_frames`` -> whether the world model's frames go by reference. ``auto``: by value
    only on a one-node cluster this process runs in ``ray`` mode (``joined`` False), where no frame crosses a
    network either way; a joined cluster (KubeRay, compose) may span nodes, or gain them."""
    if setting == "auto":
        if joined:
            return True
        return sum(1 for n in ray.nodes() if n.get("Alive")) != 1
    return setting == "reference"


def _top_level(frames: Any) -> Any:
    """What to pass as the critic call's ``frames`` argument: an object-store reference (resolved by Ray
    in the critic replica) or a pending DeploymentResponse (ditto), else the array itself."""
    if isinstance(frames, FrameSet):
        return frames.ref
    if isinstance(frames, DeploymentResponse):
        return frames
    return np.asarray(frames)


class CriticHandle:
    def __init__(self, handle: DeploymentHandle) -> None:
        self.handle = handle
        self._ref_handle: DeploymentHandle | None = None

    def _frames_handle(self, frames: Any) -> DeploymentHandle:
        """Frames by reference go through a by-reference handle: over Serve's gRPC transport
        (``RAY_SERVE_USE_GRPC_BY_DEFAULT``) a by-value handle resolves a reference argument in this process
        and sends the pixels on, so they would cross twice (services/common/serve_env.py)."""
        if not isinstance(frames, FrameSet | DeploymentResponse):
            return self.handle
        if self._ref_handle is None:
            self._ref_handle = self.handle.options(_by_reference=True)
        return self._ref_handle

    async def compare(self, task: str, frames_a: np.ndarray, frames_b: np.ndarray) -> np.ndarray:
        return await _result(self.handle.compare.remote(task, np.asarray(frames_a), np.asarray(frames_b)))

    async def compare_set(self, task: str, frames: Any, a_idx: np.ndarray, b_idx: np.ndarray) -> np.ndarray:
        return await _result(self._frames_handle(frames).compare_set.remote(
            task, _top_level(frames), np.asarray(a_idx, dtype=np.int64), np.asarray(b_idx, dtype=np.int64)
        ))

    async def stats(self) -> dict[str, Any]:
        return await _result(self.handle.stats.remote())


def app_handles(app_name: str = APP_NAME, *, frames_by_reference: bool = True
                ) -> tuple[PolicyHandle, WorldModelHandle, CriticHandle]:
    """Adapters over the deployments of a running app built by ``services.app.build_app``."""
    return (
        PolicyHandle(serve.get_deployment_handle(POLICY, app_name)),
        WorldModelHandle(serve.get_deployment_handle(WORLDMODEL, app_name), by_reference=frames_by_reference),
        CriticHandle(serve.get_deployment_handle(CRITIC, app_name)),
    )
