"""What an episode run is given and what it gives back: plain data, so it travels to worker processes
(``RunSpec``: strings and numbers) and into reports (``EpisodeResult``, ``to_dicts``)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

from services.experiments.slow_replicas import SlowReplicas
from services.sim.tasks import FRAME_STRIDE


@dataclass(frozen=True)
class Job:
    task: str
    ic: int
    seed: int


@dataclass(frozen=True)
class RunSpec:
    policy_path: str
    # "base" | "oracle" | "critic" | "remote" (through an orchestrator) | "branch" (records K candidates'
    # outcomes per re-plan as branch episodes; see services/experiments/branches.py)
    selector: str = "base"
    critic_backend: str = "compact"
    critic_path: str = ""
    options: dict[str, Any] = field(default_factory=dict)  # StepOptions fields
    max_steps: dict[str, int] = field(default_factory=dict)  # per task
    default_max_steps: int = 150
    camera: str = "corner"
    size: int = 128
    frame_stride: int = FRAME_STRIDE
    record_dir: str = ""  # "" = do not record
    kind: str = "rollout"
    branch_follow: str = "base"  # selector "branch": which candidate the robot executes (base | best)
    # What the robot sends (services/sim/rollout.py ROBOT_SENDS): "full" includes the simulator snapshot,
    # "pixels" only what a real robot has (frames + observation vector).
    robot: str = "full"
    # selector "critic": the world model it steers with (a factory backend; "" path: the backend's default).
    # With a learned world model, the simulator still measures each candidate's true outcome from the
    # harness's own snapshot for the selection diagnostics (never sent to the steering path).
    worldmodel_backend: str = "sim"
    worldmodel_path: str = ""
    diagnose: bool = True
    # The learned trigger (steering.skip_model) that arms with skip_score > 0 skip by; "" = none.
    skip_model: str = ""
    # selector "critic": its world model behind replicas some of which are slow (the anytime measurement).
    slow_replicas: SlowReplicas | None = None
    torch_threads: int = 1
    # selector "remote": the orchestrator's address and token, whether sessions steer, and the client's
    # per-step deadline (the server's own step deadline is the session's deadline_s).
    address: str = ""
    token: str = ""
    steering: bool = True
    step_timeout_s: float = 60.0
    # selector "remote": the robot executes each chunk in real time at this control rate (actions per
    # second; 0: at once), and sends its state with Gaussian noise of this sigma (services/experiments/
    # remote.py).
    control_hz: float = 0.0
    obs_noise: float = 0.0


@dataclass(frozen=True)
class EpisodeResult:
    task: str
    ic: int
    seed: int
    selector: str
    success: bool
    length: int
    first_success: int | None
    replans: int
    fallbacks: int
    # Per re-plan selection diagnostics (oracle/critic selectors): how many of the K candidates would
    # succeed, and whether the chosen one does.
    cand_successes: list[int] = field(default_factory=list)
    chosen_success: list[bool] = field(default_factory=list)
    chosen_rank: list[int] = field(default_factory=list)  # rank of the chosen by oracle order (0 = best)
    # selector "remote": per re-plan round trip as the robot saw it, the server's total and the time
    # inside the models; fallback reason counts.
    step_ms: list[float] = field(default_factory=list)
    server_ms: list[float] = field(default_factory=list)
    model_ms: list[float] = field(default_factory=list)
    fallback_reasons: dict[str, int] = field(default_factory=dict)
    # Issue 19: the action jump at chunk boundaries (None: no boundary), re-plans the adaptive trigger
    # skipped (no world model or critic call), partial tournaments, conservative-switch keeps, and per
    # re-plan the candidates' FPS spread and the winner's margin over candidate 0.
    seam_jerk: float | None = None
    skipped: int = 0
    partial: int = 0
    without_base: int = 0  # partial tournaments candidate 0 was not voted in
    # A world model behind slow replicas (RunSpec.slow_replicas): re-plans with a request on a slow
    # replica, and re-plans that fell back although at least two requests went to fast ones.
    slow_steps: int = 0
    fell_back_with_two_fast: int = 0
    reduced: int = 0  # tournaments the trigger made smaller (trigger_k)
    predicted: int = 0  # candidates the world model was asked for (its videos, on a video model)
    kept_base: int = 0
    fps_spread: list[float] = field(default_factory=list)
    switch_margin: list[float] = field(default_factory=list)
    # Pipelined steering (remote robots of speculating sessions): re-plans answered by a speculation hit
    # or missed; and the episode's wall time (with a real-time robot, its execution included).
    spec_hits: int = 0
    spec_misses: int = 0
    speculation: list[str] = field(default_factory=list)  # per re-plan: hit, miss, none, "-" (off)
    wall_s: float = 0.0


def to_dicts(results: Sequence[EpisodeResult]) -> list[dict[str, Any]]:
    return [asdict(r) for r in results]
