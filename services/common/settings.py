"""The one settings object. Sources, highest priority first: explicit overrides (CLI ``--set a.b=v``),
environment (``ROBOCRITIC_<SECTION>__<KEY>``), a YAML file, defaults.

Nothing reads settings at import time: ``load_settings`` builds a ``Settings`` and callers pass it (or one
section of it) down explicitly.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

DEFAULT_ASSETS = Path(__file__).resolve().parents[1] / "assets"


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class SteeringSettings(_Section):
    """The paper's selection loop (N, K, horizon, execute, FPS weights) and its step deadline."""

    num_samples: int = Field(100, ge=1, le=1024)
    num_candidates: int = Field(5, ge=1, le=64)
    horizon: int = Field(32, ge=1)
    execute_steps: int = Field(16, ge=1)
    gripper_dims: tuple[int, ...] = (3,)
    gripper_weight: float = Field(0.5, ge=0.0)
    debias: bool = False
    deadline_s: float = Field(25.0, gt=0)
    # Time kept back from the deadline to encode and send the reply.
    deadline_margin_s: float = Field(0.05, ge=0)
    # Tell world models the time a step has left (minus the critic's recent share), so one that cannot
    # make it refuses at once (fallback "world_model_shed") instead of answering after the deadline.
    shed: bool = True
    # Hold a steered answer that came faster than the node's recent steps to their mean, so closed-loop
    # robots sharing a saturated GPU pool keep evenly spread phases (services/orchestrator/pacing.py).
    # Off by default: it only pays on a loaded multi-robot node (on in the GPU deploy configs).
    pace: bool = False
    pace_window: int = Field(8, ge=1, le=1024)
    # Issue 19's steering options; each is off by default, chosen by measurement (docs/steering.md, "Defaults").
    # Adaptive trigger: skip the world model and critic when the K FPS candidates' spread (their largest
    # pairwise distance in FPS's weighted joint space) is below this; candidate 0 is returned, "skipped".
    skip_spread: float = Field(0.0, ge=0)
    # Per-task thresholds (the spread's scale differs by task): a session of a listed task that sets no
    # skip_spread of its own gets its task's; other tasks get skip_spread. Chosen per task from steered
    # episodes by bench/skip_spread_tasks.py.
    skip_spread_tasks: dict[str, float] = Field(default_factory=dict)
    # Learned trigger (services/orchestrator/trigger.py): a model of P(the re-plan is decisive) from the
    # candidates, the policy's whole draw, the re-plan's index and proprio state values (a JSON
    # bench/trigger_features.py --fit-out writes; services/assets/trigger_draw_gripper.json and
    # trigger_gripper.json read Meta-World's gripper opening); a session
    # with skip_score > 0 skips when P < skip_score (the model's own fitted threshold is in its file).
    skip_model: str = ""
    skip_score: float = Field(0.0, ge=0, le=1)
    # A skipped step carries the previous step's verdict: of the K candidates, the one nearest (seam
    # distance) the previous chunk's unexecuted tail, which the last tournament judged to its horizon,
    # instead of candidate 0. Without a tail (first step, another replica) candidate 0 as before.
    skip_carry: bool = False
    # A step either trigger flags runs a smaller tournament instead of none: among the first trigger_k
    # FPS candidates (candidate 0 and the farthest from it, ...; selection "reduced"). 0 or 1: skip it.
    trigger_k: int = Field(0, ge=0)
    # At most this many steps of a session are flagged by either trigger; later ones run the full
    # tournament (0: no limit). The learned trigger's skips cost episodes where a stuck robot keeps
    # re-planning: late re-plans look undecisive (docs/steering.md, the skip budget).
    skip_budget: int = Field(0, ge=0)
    # Conservative switch: leave candidate 0 only for a winner with P(beats candidate 0) >= 0.5 + this.
    switch_delta: float = Field(0.0, ge=0, le=0.5)
    # Anytime tournament: at the world model's cut-off, vote among the candidates whose frames arrived
    # (any two, candidate 0 among them or not), with a world model that returns them one by one
    # (IncrementalWorldModel).
    anytime: bool = False
    # Seam-aware selection: the distance of each candidate's first actions to the previous chunk's
    # not-yet-executed tail breaks vote ties ("tiebreak") or is subtracted from the votes ("weight",
    # seam_weight votes per unit of RMS distance).
    seam: Literal["off", "tiebreak", "weight"] = "off"
    seam_weight: float = Field(1.0, ge=0)
    # Pipelined (speculative) steering: after each reply, plan the next step from the world model's
    # predicted observation (an ObservationPredictor) while the robot executes; the plan answers the real
    # observation when its state lies within speculate_state_tolerance (L2 over the whole state, each
    # dimension divided by speculate_state_scale when given) and, when speculate_image_tolerance > 0,
    # each predicted camera image within that mean absolute pixel difference (0-255).
    speculate: bool = False
    speculate_state_tolerance: float = Field(0.05, ge=0)
    speculate_state_scale: tuple[float, ...] = ()
    speculate_image_tolerance: float = Field(0.0, ge=0)
    # A session whose last 8 checked speculations hit less often than this stops speculating (but for a
    # probe every 4th step): a miss's plan is thrown-away GPU work. 0: always speculate.
    speculate_min_hit_rate: float = Field(0.0, ge=0, le=1)

    @field_validator("skip_spread_tasks")
    @classmethod
    def _threshold_per_task(cls, v: dict[str, float]) -> dict[str, float]:
        bad = [t for t, x in v.items() if not (math.isfinite(x) and x >= 0)]
        if bad:
            raise ValueError(f"skip_spread_tasks[{bad[0]!r}] must be a finite number >= 0")
        return v

    @field_validator("speculate_state_scale")
    @classmethod
    def _positive_scale(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if any(not x > 0 for x in v):
            raise ValueError("every speculate_state_scale value must be > 0")
        return v


class OpenpiSettings(_Section):
    """``policy.backend: openpi``: a policy served by openpi's websocket server (pi0, pi0-FAST, pi0.5),
    ``services/policy/remote/openpi.py``. Each candidate is one ``infer`` request (the server draws its own
    noise); ``connections`` requests are in flight at once, one per websocket."""

    address: str = "ws://127.0.0.1:8000"  # ws:// or wss:// URL, or host:port
    api_key: str = ""  # sent as "Authorization: Api-Key <key>", as openpi-client does
    connect_timeout_s: float = Field(10.0, gt=0)
    request_timeout_s: float = Field(10.0, gt=0)
    connections: int = Field(4, ge=1, le=64)
    # How an Observation becomes openpi's observation dict (the keys its policy config's transforms read,
    # e.g. LIBERO: "observation/state", "observation/image", "observation/wrist_image", "prompt").
    state_key: str = "observation/state"
    image_keys: dict[str, str] = {}  # robot camera (Observation.images key) -> openpi observation key
    prompt_key: str = "prompt"
    actions_key: str = "actions"
    # The chunk shape when the server's metadata does not say: horizon is required then; action_dim 0 = learned
    # from the first answer (OpenSession then reports 0, "not said").
    horizon: int = Field(0, ge=0)
    action_dim: int = Field(0, ge=0)


class Gr00tSettings(_Section):
    """``policy.backend: gr00t``: a policy served by Isaac-GR00T's ZMQ inference server (``PolicyServer``),
    ``services/policy/remote/gr00t.py``. The N candidates go as ONE batched ``get_action`` (batch N: the
    model draws each row's own noise), split into requests of at most ``max_batch`` rows."""

    address: str = "tcp://127.0.0.1:5555"  # tcp://host:port, or host:port
    api_token: str = ""  # the server's --api-token (sent in every request as "api_token")
    connect_timeout_s: float = Field(10.0, gt=0)
    request_timeout_s: float = Field(30.0, gt=0)
    max_batch: int = Field(0, ge=0)  # rows per get_action request; 0: all N in one
    connections: int = Field(1, ge=1, le=64)  # requests in flight at once when N is split
    # Observation.state (flat, newest row) split into the server's state keys, in order: {key: dims}. Empty:
    # the whole state to the modality config's only state key.
    state_dims: dict[str, int] = {}
    video_keys: dict[str, str] = {}  # GR00T video key -> robot camera; unlisted keys: the same name
    action_dim: int = Field(0, ge=0)  # the summed action keys' width; 0: learned from the first answer


class PolicySettings(_Section):
    backend: str = "diffusion"
    path: str = str(DEFAULT_ASSETS / "policy")
    openpi: OpenpiSettings = OpenpiSettings()
    gr00t: Gr00tSettings = Gr00tSettings()
    # Keyword arguments for a plug-in backend's loader (``robocritic.policies`` entry points): the plug-in
    # types and checks them. The built-in backends take none.
    options: dict[str, Any] = {}
    # Actions per second the robot executes (advertised at OpenSession); the embedded policy is Meta-World's
    # 80 Hz (timestep 2.5 ms x frame skip 5). 0: not said.
    control_hz: float = Field(80.0, ge=0)
    max_batch_size: int = Field(4, ge=1)
    # The gather window: a policy batch waits (at most this) for the robots due to re-plan within it, by
    # their session's cycle, and for no one else: a lone robot never waits. 0: a batch is whatever queued
    # while the model was busy. Pays only where the world model can run the robots' steps side by side
    # (docs/serving.md, "Batching": measured with bench/batching.py); set it to about cycle / robots there.
    batch_wait_timeout_s: float = Field(0.0, ge=0)
    num_replicas: int = Field(1, ge=1)
    num_cpus: float = Field(0.5, gt=0)
    num_gpus: float = Field(0.0, ge=0)


class WorldModelSettings(_Section):
    backend: str = "sim"
    path: str = ""
    # Simulator worker processes for the K candidates; 0 = in process (best on 2 cores, measured).
    workers: int = Field(0, ge=0)
    camera: str = "corner+gripperPOV"  # the embedded critic's two cameras (services/assets/critic)
    image_size: int = Field(128, ge=16)
    # 0: as many replicas as the cluster's GPUs allow, one per num_gpus GPUs (what the policy and critic
    # ask for set aside); a CPU world model (num_gpus 0) then gets one (services/worldmodel/fanout.py).
    num_replicas: int = Field(1, ge=0)
    num_cpus: float = Field(0.5, gt=0)
    # GPUs of one replica: the group one video runs on ("gpus_per_video"). The video backend uses one.
    num_gpus: float = Field(0.0, ge=0)
    inference_steps: int = Field(10, ge=1)
    # Split a step's K candidates over the replicas, sent at once (one video per GPU group); off: the
    # K go to one replica in one request, batched there (the simulator's workers, K videos on one GPU).
    fan_out: bool = False
    options: dict[str, Any] = {}  # keyword arguments for a plug-in backend's loader (robocritic.worldmodels)


class CriticSettings(_Section):
    backend: str = "compact"
    path: str = str(DEFAULT_ASSETS / "critic")
    max_batch_size: int = Field(64, ge=1)
    # At most this long a critic batch waits to fill; it starts at once when it holds as many steps as the
    # recent policy batch (embedded) or its own recent batches (Serve). 0: whatever queued while busy.
    batch_wait_timeout_s: float = Field(0.0, ge=0)
    num_replicas: int = Field(1, ge=1)
    num_cpus: float = Field(0.5, gt=0)
    num_gpus: float = Field(0.0, ge=0)
    max_images: int = Field(16, ge=2)
    max_image_pixels: int = Field(1024 * 1024, ge=1)
    options: dict[str, Any] = {}  # keyword arguments for a plug-in backend's loader (robocritic.critics)


class OrchestratorSettings(_Section):
    host: str = "127.0.0.1"
    grpc_port: int = Field(50051, ge=0, le=65535)
    max_sessions: int = Field(64, ge=1)
    max_message_bytes: int = Field(16 * 1024 * 1024, ge=1024)
    auth_token: str = ""
    # Serve a non-loopback host without auth_token anyway (`robocritic serve --insecure`); without it such
    # a configuration refuses to start.
    insecure: bool = False
    tls_cert: str = ""
    tls_key: str = ""
    record_dir: str = ""
    session_store: str = "memory"  # "memory" or "redis"
    redis_url: str = "redis://127.0.0.1:6379/0"
    # Server-side caps on what a session may ask for in OpenSession.
    max_num_samples: int = Field(256, ge=1)
    max_num_candidates: int = Field(16, ge=1)
    max_deadline_s: float = Field(60.0, gt=0)
    min_deadline_s: float = Field(0.05, gt=0)
    session_idle_timeout_s: float = Field(600.0, ge=0)
    # Steps planned at once per orchestrator process, and how many may wait; past that RESOURCE_EXHAUSTED.
    max_concurrent_steps: int = Field(16, ge=1)
    max_queued_steps: int = Field(32, ge=0)
    # Kept back from the caller's gRPC deadline to encode and send the reply.
    rpc_margin_s: float = Field(0.05, ge=0)
    drain_grace_s: float = Field(10.0, ge=0)
    metrics_port: int = Field(0, ge=0, le=65535)  # Prometheus /metrics of the orchestrator process; 0 = off
    # Ray Serve's handle fast path (gRPC between handles and replicas, replica code on its own loop):
    # services/common/serve_env.py says what it sets, docs/serving.md what it saves.
    serve_fast_path: bool = True
    # How the world model's frames reach the critic deployment: "reference" (object store, world-model node
    # -> critic node, never through this process), "value" (through this process over Serve's gRPC channel:
    # cheaper a step, but the pixels cross twice), "auto" (value on a one-node cluster started by
    # `robocritic serve --mode ray`, where nothing crosses a network; reference when joining a cluster).
    serve_frames: Literal["auto", "reference", "value"] = "auto"


class HttpSettings(_Section):
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    auth_token: str = ""
    insecure: bool = False  # as orchestrator.insecure, for the REST API
    max_body_bytes: int = Field(32 * 1024 * 1024, ge=1024)


class Settings(BaseSettings):
    model_config = SettingsConfigDict(
        env_prefix="ROBOCRITIC_", env_nested_delimiter="__", extra="forbid", validate_default=True
    )

    steering: SteeringSettings = SteeringSettings()
    policy: PolicySettings = PolicySettings()
    worldmodel: WorldModelSettings = WorldModelSettings()
    critic: CriticSettings = CriticSettings()
    orchestrator: OrchestratorSettings = OrchestratorSettings()
    http: HttpSettings = HttpSettings()

    @field_validator("steering")
    @classmethod
    def _execute_within_horizon(cls, v: SteeringSettings) -> SteeringSettings:
        if v.execute_steps > v.horizon:
            raise ValueError(
                f"steering.execute_steps ({v.execute_steps}) exceeds steering.horizon ({v.horizon})"
            )
        if v.num_candidates > v.num_samples:
            raise ValueError("steering.num_candidates must not exceed steering.num_samples")
        if v.skip_score > 0 and not v.skip_model:
            raise ValueError("steering.skip_score needs a trigger model: set steering.skip_model")
        return v


def _yaml(text: str, where: str) -> Any:
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:  # its own text spans lines and quotes the input: one line, the place
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise ValueError(
            f"{where} is not valid YAML ({getattr(exc, 'problem', None) or 'unreadable'}{at})"
        ) from None


def _parse_value(raw: str, where: str) -> Any:
    # Scalars stay strings (pydantic coerces "100" -> int, "true" -> bool, and keeps a token "0123" a
    # string); lists/mappings are written as YAML/JSON flow collections.
    text = raw.strip()
    return _yaml(text, where) if text[:1] and text[:1] in "[{" else text


def _set_dotted(tree: dict[str, Any], dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    node = tree
    for k in keys[:-1]:
        node = node.setdefault(k, {})
        if not isinstance(node, dict):
            raise ValueError(f"override {dotted!r}: {k!r} is not a section")
    node[keys[-1]] = value


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``["policy.backend=diffusion", "steering.num_samples=10"]`` -> nested dict (values parsed as YAML)."""
    tree: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"override {item!r} must look like section.key=value")
        key, raw = item.split("=", 1)
        _set_dotted(tree, key.strip(), _parse_value(raw, f"override {key.strip()}"))
    return tree


def merge_trees(base: Mapping[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    """``top`` over ``base``, section by section (nested mappings merge, anything else replaces)."""
    out = dict(base)
    for k, v in top.items():
        out[k] = merge_trees(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) else v
    return out


def _env_tree(environ: dict[str, str]) -> dict[str, Any]:
    tree: dict[str, Any] = {}
    for name, raw in environ.items():
        if name.startswith("ROBOCRITIC_") and "__" in name:
            dotted = name[len("ROBOCRITIC_") :].lower().replace("__", ".")
            _set_dotted(tree, dotted, _parse_value(raw, f"environment variable {name}"))
    return tree


def load_settings(
    path: str | Path | None = None,
    overrides: list[str] | dict[str, Any] | None = None,
    environ: dict[str, str] | None = None,
) -> Settings:
    tree: dict[str, Any] = {}
    if path:
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"settings file not found: {p}")
        loaded = _yaml(p.read_text(), f"settings file {p}") or {}
        if not isinstance(loaded, dict):
            raise ValueError(f"settings file {p} must hold a mapping at the top level")
        tree = loaded
    tree = merge_trees(tree, _env_tree(dict(os.environ if environ is None else environ)))
    if overrides:
        tree = merge_trees(tree, overrides if isinstance(overrides, dict) else parse_overrides(overrides))
    # model_validate (not __init__) so BaseSettings does not read the environment a second time.
    return Settings.model_validate(tree)


def settings_error(exc: Exception) -> str:
    """One line for a command line: pydantic's own text spans lines and ends in a link; each error here
    is its field and message."""
    if isinstance(exc, ValidationError):
        return "; ".join(
            f"{'.'.join(str(part) for part in e['loc']) or 'settings'}: {e['msg']}" for e in exc.errors()
        )
    return " ".join(str(exc).split())
