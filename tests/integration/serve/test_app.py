"""The Serve app end to end (services/app.py): real Ray Serve, cheap real backends.

One Ray + Serve per module (cold start ~12 s here): a small registered policy backend (random chunks,
``sample_many``), the simulator world model in its replica (falls back to a registered frame-painting
backend where Meta-World is not installed), the VLM critic on the tiny offline checkpoint. Checks:
cross-session batching coalesces, K vision encodings per step (not 2 * C(K, 2)), the handle adapters
run ``Steerer.step`` with frames passed by reference, OpenSession over the handles reports what it does
over the same models in process, REST through Serve's HTTP proxy, clean shutdown.
"""

from __future__ import annotations

import asyncio
import base64
import io
import os
import shutil
import socket
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

os.environ.setdefault("RAY_AUTH_MODE", "disabled")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
ray = pytest.importorskip("ray")
from ray import serve  # noqa: E402

from services.app import build_app  # noqa: E402
from services.common.capabilities import UNKNOWN, ModelMetadata  # noqa: E402
from services.common.deadlines import WouldMissDeadline  # noqa: E402
from services.common.obs_fields import ObservationFields  # noqa: E402
from services.common.settings import load_settings  # noqa: E402
from services.common.types import Observation  # noqa: E402
from services.critic.factory import register_backend as register_critic  # noqa: E402
from services.orchestrator.handles import APP_NAME, _Metadata, app_handles  # noqa: E402
from services.orchestrator.steerer import Steerer, StepOptions  # noqa: E402
from services.policy.factory import register_backend as register_policy  # noqa: E402
from services.worldmodel.deployment import FrameSet  # noqa: E402
from services.worldmodel.factory import register_backend as register_worldmodel  # noqa: E402

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]

REPO = Path(__file__).resolve().parents[3]
try:
    import metaworld  # noqa: F401

    HAVE_SIM = True
except ImportError:
    HAVE_SIM = False
TASK, IC, SIZE, H, K, N = "push-v3", 104, 64, 32, 4, 16


HOLD_S = 2.0  # how long a batch holding a "hold" session keeps the model thread busy


class FakePolicy:
    """Cheap but real: ``n`` uniform chunks in [-1, 1], seeded by (session, seq), ``sample_many`` too. A
    batch with a session named ``hold`` takes ``HOLD_S``: what a test needs to know requests queue up."""

    def __init__(self, path=None, horizon: int = H, action_dim: int = 4) -> None:
        self.horizon, self.action_dim = horizon, action_dim

    def metadata(self):
        return ModelMetadata(horizon=self.horizon, action_dim=self.action_dim)

    def sample(self, obs, n):
        return self.sample_many([obs], n)[0]

    def sample_many(self, observations, n):
        if any(o.session_id == "hold" for o in observations):
            time.sleep(HOLD_S)
        out = []
        for o in observations:
            rng = np.random.default_rng([sum(o.session_id.encode()), o.seq])
            out.append(rng.uniform(-1, 1, (n, self.horizon, self.action_dim)).astype(np.float32))
        return np.stack(out)


def tiny_vlm_critic(path, **kw):
    """The VLM critic on the tiny offline checkpoint, built inside the critic replica (which imports
    transformers anyway), so this driver never imports torch."""
    from services.critic.models.vlm.critic import VLMCritic
    from services.critic.models.vlm.tiny import build_tiny_checkpoint

    if not (Path(path) / "config.json").exists():
        build_tiny_checkpoint(path)
    return VLMCritic.from_pretrained(path, **kw)


class PaintWorldModel:
    """Fallback world model without Meta-World: a frame whose colour is the chunk's mean action."""

    def __init__(self, settings) -> None:
        self.size = settings.image_size

    def metadata(self):
        return ModelMetadata(cameras=("paint",), image_size=self.size)

    def predict(self, obs, candidates):
        level = ((np.asarray(candidates).mean(axis=1)[:, :3] + 1) * 127.5).astype(np.uint8)
        return np.broadcast_to(level[:, None, None, :], (len(level), self.size, self.size, 3)).copy()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _observation(session: str, seq: int = 0) -> Observation:
    if not HAVE_SIM:
        return Observation(task=TASK, state=np.zeros(39, np.float32), session_id=session, seq=seq)
    from services.sim.env import SimEnv

    rng = np.random.default_rng(seq)
    with SimEnv(TASK, IC, size=SIZE) as env:
        s = env.reset()
        for _ in range(10):
            s = env.step(rng.uniform(-1, 1, 4))[0]
        snap = env.snapshot()
    return Observation(
        task=TASK, state=s.astype(np.float32), session_id=session, seq=seq, extras={"sim_state": snap}
    )


def _run(awaitable):
    """Run a coroutine or a DeploymentResponse to completion from this (non-async) test."""
    return asyncio.run(_awaited(awaitable))


async def _awaited(awaitable):
    return await awaitable


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    t0 = time.perf_counter()
    ckpt = tmp_path_factory.mktemp("tiny_vlm")
    # Registered here, forwarded by build_app to the replicas that build the models.
    register_policy("fake", FakePolicy, replace=True)
    register_critic("tiny-vlm", tiny_vlm_critic, replace=True)
    if not HAVE_SIM:
        register_worldmodel("paint", PaintWorldModel, replace=True)
    settings = load_settings(
        environ={},
        overrides={
            "steering": {"num_samples": N, "num_candidates": K, "horizon": H, "execute_steps": 16},
            "policy": {"backend": "fake", "path": "", "max_batch_size": 8, "batch_wait_timeout_s": 0.02},
            "worldmodel": {
                "backend": "sim" if HAVE_SIM else "paint",
                "workers": 0,
                "image_size": SIZE,
                "camera": "corner",
            },  # one view: the tiny VLM critic takes any frame
            "critic": {
                "backend": "tiny-vlm",
                "path": str(ckpt),
                "max_batch_size": 8,
                "batch_wait_timeout_s": 0.02,
            },
            "http": {"max_body_bytes": 1 << 20},
        },
    )
    temp = tempfile.mkdtemp(prefix="ray-", dir="/tmp")  # short: Ray's socket paths have a length limit
    port = _free_port()
    env_vars = {
        "RAY_AUTH_MODE": "disabled",
        "OMP_NUM_THREADS": "1",
        "MUJOCO_GL": os.environ["MUJOCO_GL"],
        "HF_HUB_OFFLINE": "1",
        "TOKENIZERS_PARALLELISM": "false",
        "PYTHONPATH": str(REPO),
    }  # replicas import this module for the registered backends
    ray.init(
        num_cpus=2,
        _temp_dir=temp,
        include_dashboard=False,
        log_to_driver=False,
        runtime_env={"env_vars": env_vars},
    )
    t_init = time.perf_counter() - t0
    serve.start(http_options={"host": "127.0.0.1", "port": port})
    t_start = time.perf_counter() - t0
    serve.run(build_app(settings), name=APP_NAME, route_prefix="/")
    ready_s = time.perf_counter() - t0
    print(
        f"\n[serve] app ready in {ready_s:.1f} s (ray.init {t_init:.1f}, serve.start {t_start - t_init:.1f}, "
        f"serve.run {ready_s - t_start:.1f}; sim={HAVE_SIM})"
    )
    yield SimpleNamespace(
        settings=settings, url=f"http://127.0.0.1:{port}", port=port, obs=_observation("s0")
    )
    if ray.is_initialized():
        serve.shutdown()
        ray.shutdown()
    shutil.rmtree(temp, ignore_errors=True)


def test_policy_batches_across_sessions(app):
    """Requests that arrive while the model is busy form one batch. The model is held busy on purpose
    (a "hold" session's batch), not by hoping 8 requests meet by timing: on a loaded machine they reach
    the replica one by one, and a lone robot never waits."""
    policy, _, _ = app_handles()
    observations = [
        Observation(task=TASK, state=np.zeros(39, np.float32), session_id=f"s{i}", seq=i) for i in range(8)
    ]
    hold = Observation(task=TASK, state=np.zeros(39, np.float32), session_id="hold", seq=0)

    async def many():
        before = (await policy.handle.stats.remote())["batches"]
        held = asyncio.ensure_future(policy.sample(hold, N))
        for _ in range(200):  # until the hold's batch is running on the model thread
            if (await policy.handle.stats.remote())["batches"] > before:
                break
            await asyncio.sleep(0.01)
        out = await asyncio.gather(*(policy.sample(o, N) for o in observations))
        await held
        return before, out

    before, out = _run(many())
    assert [o.shape for o in out] == [(N, H, 4)] * 8
    assert not np.array_equal(out[0], out[1])  # each session got its own samples
    after = _run(policy.handle.stats.remote())
    sizes = after["recent_batch_sizes"][-(after["batches"] - before) :]
    print(f"\n[serve] policy batch sizes for 8 concurrent sessions behind a held one: {sizes}")
    assert sizes[0] == 1 and sum(sizes[1:]) == 8 and max(sizes[1:]) > 1


def test_worldmodel_frames_in_replica_are_real(app):
    _, wm, _ = app_handles()
    cands = np.random.default_rng(1).uniform(-1, 1, (K, H, 4)).astype(np.float32)
    frames = _run(wm.handle.predict.remote(app.obs, cands))
    assert frames.shape == (K, SIZE, SIZE, 3) and frames.dtype == np.uint8
    assert all(f.std() > 0 for f in frames)  # not the black frames of a GL context on the wrong thread
    assert not np.array_equal(frames[0], frames[1])
    ref = _run(wm.predict(app.obs, cands))
    assert isinstance(ref, FrameSet) and ref.shape == frames.shape
    assert isinstance(ref.ref, ray.ObjectRef)  # the orchestrator received a reference, not pixels
    assert np.array_equal(_run(ref.resolve()), frames)  # deterministic backend
    assert np.array_equal(ref.fetch(), frames)  # the recording thread's blocking fetch


def test_the_predicted_observation_comes_through_the_handle(app):
    """Pipelined steering in ray mode: the world-model handle forwards ``predict_observation``; the
    simulator's, from its replica, equals the same backend's in this process."""
    from services.common.capabilities import NoObservationPredictor, WorldModelCapabilities
    from services.worldmodel.factory import make_worldmodel

    _, wm, _ = app_handles()
    assert WorldModelCapabilities.of(wm).predicts_observation
    chunk = np.random.default_rng(3).uniform(-1, 1, (H, 4)).astype(np.float32)
    if not HAVE_SIM:  # the paint stand-in predicts none: said at once, no request sent
        with pytest.raises(NoObservationPredictor):
            _run(wm.predict_observation(app.obs, chunk, 16))
        return
    got = _run(wm.predict_observation(app.obs, chunk, 16))
    local = make_worldmodel(app.settings.worldmodel)
    try:
        want = local.predict_observation(app.obs, chunk, 16)
    finally:
        local.close()
    assert got.task == want.task and got.state.shape == app.obs.state.shape
    np.testing.assert_array_equal(got.state, want.state)
    assert not np.array_equal(got.state, app.obs.state)  # 16 steps of a random chunk moved the arm
    assert set(got.extras) == set(want.extras) == {"sim_state"}


def test_deployments_say_what_of_an_observation_they_read(app):
    policy, wm, critic = app_handles()
    assert _run(policy.handle.metadata.remote()).observation_fields.everything  # FakePolicy declares nothing
    if HAVE_SIM:  # the simulator reads its snapshot only: the step sends it no camera frames
        fields = _run(wm.handle.metadata.remote()).observation_fields
        assert fields == ObservationFields(images=False, extras=("sim_state",))
    # A deployment without the verb (an app built before it): Serve's error reads as "send everything".
    old_app = SimpleNamespace(metadata=critic.handle.options(method_name="no_such_verb"))
    assert _run(_Metadata(old_app)._ask()) is UNKNOWN
    with_image = Observation(
        task=TASK,
        state=app.obs.state,
        session_id="s0",
        extras=app.obs.extras,
        images={"corner": np.zeros((SIZE, SIZE, 3), np.uint8)},
    )
    cands = np.random.default_rng(2).uniform(-1, 1, (K, H, 4)).astype(np.float32)
    a = _run(_run_predict(wm, with_image, cands))
    b = _run(wm.handle.predict.remote(with_image, cands))
    assert np.array_equal(a, b)  # the trimmed observation predicts what the whole one does


async def _run_predict(wm, obs, cands):
    frames = await wm.predict(obs, cands)
    return await frames.resolve() if isinstance(frames, FrameSet) else frames


def test_open_session_reports_the_same_in_embedded_and_ray_mode(app):
    """The horizon, action dimension and cameras OpenSession reports come from the models' metadata,
    forwarded by the Serve handles: the same over handles as over the same backends loaded in process
    (over handles they used to be the settings' horizon, action_dim 0, and no camera check ran)."""
    from services.orchestrator.client import RobotClient
    from services.orchestrator.server import build_server
    from services.steerers import embedded_steerer

    settings = app.settings.model_copy(
        update={
            "orchestrator": app.settings.orchestrator.model_copy(update={"host": "127.0.0.1", "grpc_port": 0})
        }
    )

    async def open_session(steerer):
        srv = build_server(settings, steerer=steerer)
        await srv.start()
        try:

            def call():
                with RobotClient(f"127.0.0.1:{srv.port}") as c:
                    return c.open_session(task=TASK, timeout=60)

            return await asyncio.to_thread(call)
        finally:
            await srv.stop()

    over_handles = _run(open_session(Steerer(*app_handles())))
    embedded = embedded_steerer(settings)
    try:
        in_process = _run(open_session(embedded))
    finally:
        embedded.close()
        embedded.worldmodel.close()
    shown = [(i.action_horizon, i.action_dim, i.cameras) for i in (in_process, over_handles)]
    assert shown[0] == shown[1] == (H, 4, ("corner",) if HAVE_SIM else ("paint",))


def test_steer_step_through_handles(app):
    policy, wm, critic = app_handles()
    steerer = Steerer(
        policy, wm, critic, StepOptions.from_settings(app.settings.steering).with_(deadline_s=30.0)
    )
    c0 = _run(critic.stats())
    result = _run(steerer.step(app.obs))
    assert not result.fallback, (result.fallback_reason, result.fallback_detail)
    assert result.actions.shape == (H, 4) and 0 <= result.chosen_index < K
    assert result.result is not None and result.result.votes.sum() == K * (K - 1) / 2
    assert isinstance(result.frames, FrameSet)  # frames went world model -> critic by reference
    c1 = _run(critic.stats())
    assert c1["vision_encodings"] - c0["vision_encodings"] == K  # not 2 * C(K, 2) = 12
    assert c1["recent_requests"][-1] == {"pairs": K * (K - 1) // 2, "frames": K, "vision_encodings": K}

    debiased = _run(steerer.step(app.obs, steerer.options.with_(debias=True)))
    c2 = _run(critic.stats())
    assert not debiased.fallback and c2["vision_encodings"] - c1["vision_encodings"] == K
    assert c2["recent_requests"][-1]["pairs"] == K * (K - 1)

    latencies, stages = [], []
    for _ in range(5):
        r = _run(steerer.step(app.obs))
        assert not r.fallback
        latencies.append(r.timings_ms["total"])
        stages.append(r.timings_ms)
    med = {k: float(np.median([s[k] for s in stages])) for k in stages[0]}
    backend_ms = float(np.median(_run(wm.handle.stats.remote())["recent_predict_ms"][-5:]))
    print(
        f"\n[serve] step latency through Serve (N={N}, K={K}, {SIZE}px, sim={HAVE_SIM}): "
        f"p50 {np.median(latencies):.0f} ms, max {max(latencies):.0f} ms; per stage p50 "
        + ", ".join(f"{k} {v:.0f}" for k, v in med.items())
        + f"; world model backend alone {backend_ms:.0f}"
    )
    steerer.close()


def test_frames_by_value_choose_as_by_reference(app):
    opts = StepOptions.from_settings(app.settings.steering).with_(deadline_s=30.0)
    by_ref = Steerer(*app_handles(), opts)
    by_value = Steerer(*app_handles(frames_by_reference=False), opts)
    a, b = _run(by_ref.step(app.obs)), _run(by_value.step(app.obs))
    assert not a.fallback and not b.fallback, (b.fallback_reason, b.fallback_detail)
    assert isinstance(a.frames, FrameSet) and isinstance(b.frames, np.ndarray)
    assert b.frames.shape == a.frames.shape and np.array_equal(b.frames, _run(a.frames.resolve()))
    assert b.chosen_index == a.chosen_index and np.array_equal(b.result.votes, a.result.votes)
    by_ref.close()
    by_value.close()


def test_late_or_failing_models_fall_back_by_stage(app):
    steerer = Steerer(*app_handles(), StepOptions.from_settings(app.settings.steering))
    # Late for real: the world model replica is busy with two long requests (64 candidates each)
    # when the step's own arrives, so the step's deadline passes while it waits. (A fixed 0.12 s deadline
    # stopped being late once the step itself got faster.)
    _, busy_wm, _ = app_handles()

    async def behind_a_busy_replica():
        many = np.zeros((64, H, 4), np.float32)
        busy = asyncio.gather(*(busy_wm.predict(app.obs, many) for _ in range(2)))
        await asyncio.sleep(0.05)  # the replica has started it
        opts = steerer.options.with_(deadline_s=0.4, deadline_margin_s=0.0, shed=False)
        result = await steerer.step(app.obs, opts)
        await busy
        return result

    late = _run(behind_a_busy_replica())
    assert late.fallback and late.fallback_reason in ("world_model_deadline", "critic_deadline")
    # Shedding on, and told less time than the replica's recent requests took: refused by the replica,
    # named as such, well before the deadline.
    _, wm, _ = app_handles()
    recent_s = float(np.median(_run(wm.handle.stats.remote())["recent_predict_ms"])) / 1e3
    with pytest.raises(WouldMissDeadline, match="request\\(s\\) ahead"):
        _run(wm.predict(app.obs, np.zeros((K, H, 4), np.float32), deadline_s=recent_s / 4))
    if HAVE_SIM:  # the world model's error reaches the orchestrator in its small reply: named correctly
        bad = Observation(task=TASK, state=app.obs.state, session_id="s0")  # no sim snapshot
        failed = _run(steerer.step(bad))
        assert failed.fallback and failed.fallback_reason == "world_model_error"
        assert failed.fallback_detail.startswith("ValueError: SimWorldModel needs obs.extras['sim_state']")
        assert "Traceback" not in failed.fallback_detail and "ray::" not in failed.fallback_detail
    ok = _run(steerer.step(app.obs))  # cancelled calls left nothing stuck behind
    assert not ok.fallback
    steerer.close()


def test_critic_batches_pairwise_queries_across_sessions(app):
    _, _, critic = app_handles()
    rng = np.random.default_rng(2)
    sets = [rng.integers(0, 255, (K, SIZE, SIZE, 3), dtype=np.uint8) for _ in range(6)]
    i, j = np.triu_indices(K, 1)
    c0 = _run(critic.stats())

    async def many():
        return await asyncio.gather(*(critic.compare_set(TASK, f, i, j) for f in sets))

    out = _run(many())
    assert all(o.shape == (len(i),) and np.all((o >= 0) & (o <= 1)) for o in out)
    c1 = _run(critic.stats())
    sizes = c1["recent_batch_sizes"][len(c0["recent_batch_sizes"]) :]
    print(f"\n[serve] critic batch sizes for 6 concurrent steps: {sizes}")
    assert sum(sizes) == 6 and max(sizes) > 1
    assert c1["vision_encodings"] - c0["vision_encodings"] == 6 * K
    # Coalescing does not change answers: one request alone gives the same probabilities.
    alone = _run(critic.compare_set(TASK, sets[0], i, j))
    np.testing.assert_allclose(alone, out[0], atol=1e-5)
    # The plain Critic verb through the same queue.
    p = _run(critic.compare(TASK, sets[0][i], sets[0][j]))
    np.testing.assert_allclose(p, out[0], atol=1e-5)


def _png(arr: np.ndarray) -> dict:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="PNG")
    return {"encoding": "png", "data": base64.b64encode(buf.getvalue()).decode()}


def test_rest_through_serve_proxy(app):
    import httpx

    _, wm, _ = app_handles()
    cands = np.random.default_rng(3).uniform(-1, 1, (K, H, 4)).astype(np.float32)
    frames = _run(wm.handle.predict.remote(app.obs, cands))
    with httpx.Client(base_url=app.url, timeout=30) as http:
        assert http.get("/healthz").json() == {"status": "ok"}
        assert http.get("/readyz").json() == {"status": "ready"}
        assert "/v1/critic/rank" in http.get("/openapi.json").json()["paths"]
        t = time.perf_counter()
        r = http.post("/v1/critic/rank", json={"task": TASK, "images": [_png(f) for f in frames]})
        rank_ms = (time.perf_counter() - t) * 1e3
        assert r.status_code == 200, r.text
        body = r.json()
        assert 0 <= body["winner"] < K and sum(body["votes"]) == K * (K - 1) / 2 and body["pairs_asked"] == 6
        r = http.post("/v1/critic/compare", json={"task": TASK, "a": _png(frames[0]), "b": _png(frames[1])})
        assert r.status_code == 200 and r.json()["preferred"] in ("a", "b")
        m = np.array(body["pairwise"])
        assert r.json()["prob_b_better"] == pytest.approx(m[1, 0], abs=1e-4)
        r = http.post(
            "/v1/critic/compare",
            json={"task": TASK, "a": {"encoding": "png", "data": "!!"}, "b": _png(frames[1])},
        )
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "a", "data"]
        big = b'{"task": "' + b"x" * (2 << 20) + b'"}'
        r = http.post("/v1/critic/rank", content=big, headers={"content-type": "application/json"})
        assert r.status_code == 413
    print(f"\n[serve] REST rank of {K} {SIZE}px PNGs through Serve's proxy: {rank_ms:.0f} ms")


def test_app_builder_args(tmp_path):
    from ray.serve import Application

    from services.app import app_builder, settings_from_args

    cfg = tmp_path / "serve.yaml"
    cfg.write_text("critic:\n  backend: vlm\n  path: /models/critic\npolicy:\n  num_replicas: 3\n")
    s = settings_from_args(
        {
            "config": str(cfg),
            "critic.max_batch_size": "16",
            "worldmodel": {"num_gpus": 1},
            "steering.gripper_dims": "[3]",
        }
    )
    assert (s.critic.backend, s.critic.path, s.critic.max_batch_size) == ("vlm", "/models/critic", 16)
    assert s.policy.num_replicas == 3 and s.worldmodel.num_gpus == 1 and s.steering.gripper_dims == (3,)
    with pytest.raises(ValueError, match="critic.nope"):
        settings_from_args({"critic.nope": "1"})
    assert isinstance(app_builder({"config": str(cfg)}), Application)


def test_zz_clean_shutdown(app):
    t = time.perf_counter()
    serve.shutdown()
    ray.shutdown()
    took = time.perf_counter() - t
    print(f"\n[serve] serve + ray shutdown in {took:.1f} s")
    assert not ray.is_initialized()
    with socket.socket() as s:
        assert s.connect_ex(("127.0.0.1", app.port)) != 0  # the HTTP proxy is gone
    assert took < 30


def test_the_learned_world_model_serves_in_a_replica(app, tmp_path):
    """``worldmodel.backend: framepred`` loads in a Serve replica (a tiny model, random weights) and predicts
    from the frames and state alone: the observation carries no simulator snapshot."""
    import torch

    from services.worldmodel import deployment as wm_dep
    from services.worldmodel.framepred.checkpoint import save_model
    from services.worldmodel.framepred.config import FramePredConfig
    from services.worldmodel.framepred.model import FramePredNet

    torch.manual_seed(0)
    folder = tmp_path / "framepred"
    save_model(
        FramePredNet(
            FramePredConfig(
                tasks=(TASK,),
                camera="corner",
                out_size=SIZE,
                resolution=32,
                widths=(8, 16),
                cond_dim=32,
                horizon=H,
            )
        ),
        folder,
    )
    w = app.settings.worldmodel.model_copy(update={"backend": "framepred", "path": str(folder)})
    dep = wm_dep.WorldModelDeployment.options(name="worldmodel_framepred", **wm_dep.deployment_options(w))
    handle = serve.run(dep.bind(w, None), name="framepred_wm", route_prefix=None)
    try:
        obs = Observation(
            task=TASK,
            state=np.zeros((2, 39), np.float32),
            session_id="s",
            seq=1,
            images={"corner": np.full((SIZE, SIZE, 3), 90, np.uint8)},
        )
        cands = np.random.default_rng(2).uniform(-1, 1, (K, H, 4)).astype(np.float32)
        frames = _run(handle.predict.remote(obs, cands))
        assert frames.shape == (K, SIZE, SIZE, 3) and frames.dtype == np.uint8
        meta = _run(handle.metadata.remote())
        assert meta.observation_fields.images and meta.observation_fields.extras == () and meta.horizon == H
    finally:
        serve.delete("framepred_wm")
