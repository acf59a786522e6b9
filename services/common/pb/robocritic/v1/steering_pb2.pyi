# Generated from proto/robocritic/v1/steering.proto by `python -m services.common.pb.generate`. DO NOT EDIT.
from services.common.pb.robocritic.v1 import observation_pb2 as _observation_pb2
from services.common.pb.robocritic.v1 import tensor_pb2 as _tensor_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Outcome(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    OUTCOME_UNKNOWN: _ClassVar[Outcome]
    OUTCOME_SUCCESS: _ClassVar[Outcome]
    OUTCOME_FAILURE: _ClassVar[Outcome]
OUTCOME_UNKNOWN: Outcome
OUTCOME_SUCCESS: Outcome
OUTCOME_FAILURE: Outcome

class SessionOptions(_message.Message):
    __slots__ = ("task", "steering", "num_samples", "num_candidates", "deadline_s", "execute_steps", "debias", "seed", "skip_spread", "switch_delta", "anytime", "seam", "seam_weight", "speculate", "skip_score", "skip_carry", "trigger_k", "skip_budget")
    TASK_FIELD_NUMBER: _ClassVar[int]
    STEERING_FIELD_NUMBER: _ClassVar[int]
    NUM_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    NUM_CANDIDATES_FIELD_NUMBER: _ClassVar[int]
    DEADLINE_S_FIELD_NUMBER: _ClassVar[int]
    EXECUTE_STEPS_FIELD_NUMBER: _ClassVar[int]
    DEBIAS_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    SKIP_SPREAD_FIELD_NUMBER: _ClassVar[int]
    SWITCH_DELTA_FIELD_NUMBER: _ClassVar[int]
    ANYTIME_FIELD_NUMBER: _ClassVar[int]
    SEAM_FIELD_NUMBER: _ClassVar[int]
    SEAM_WEIGHT_FIELD_NUMBER: _ClassVar[int]
    SPECULATE_FIELD_NUMBER: _ClassVar[int]
    SKIP_SCORE_FIELD_NUMBER: _ClassVar[int]
    SKIP_CARRY_FIELD_NUMBER: _ClassVar[int]
    TRIGGER_K_FIELD_NUMBER: _ClassVar[int]
    SKIP_BUDGET_FIELD_NUMBER: _ClassVar[int]
    task: str
    steering: bool
    num_samples: int
    num_candidates: int
    deadline_s: float
    execute_steps: int
    debias: bool
    seed: int
    skip_spread: float
    switch_delta: float
    anytime: bool
    seam: str
    seam_weight: float
    speculate: bool
    skip_score: float
    skip_carry: bool
    trigger_k: int
    skip_budget: int
    def __init__(self, task: _Optional[str] = ..., steering: _Optional[bool] = ..., num_samples: _Optional[int] = ..., num_candidates: _Optional[int] = ..., deadline_s: _Optional[float] = ..., execute_steps: _Optional[int] = ..., debias: _Optional[bool] = ..., seed: _Optional[int] = ..., skip_spread: _Optional[float] = ..., switch_delta: _Optional[float] = ..., anytime: _Optional[bool] = ..., seam: _Optional[str] = ..., seam_weight: _Optional[float] = ..., speculate: _Optional[bool] = ..., skip_score: _Optional[float] = ..., skip_carry: _Optional[bool] = ..., trigger_k: _Optional[int] = ..., skip_budget: _Optional[int] = ...) -> None: ...

class SessionLimits(_message.Message):
    __slots__ = ("payload", "max_num_samples", "max_num_candidates", "min_deadline_s", "max_deadline_s", "idle_timeout_s")
    PAYLOAD_FIELD_NUMBER: _ClassVar[int]
    MAX_NUM_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    MAX_NUM_CANDIDATES_FIELD_NUMBER: _ClassVar[int]
    MIN_DEADLINE_S_FIELD_NUMBER: _ClassVar[int]
    MAX_DEADLINE_S_FIELD_NUMBER: _ClassVar[int]
    IDLE_TIMEOUT_S_FIELD_NUMBER: _ClassVar[int]
    payload: _observation_pb2.PayloadLimits
    max_num_samples: int
    max_num_candidates: int
    min_deadline_s: float
    max_deadline_s: float
    idle_timeout_s: float
    def __init__(self, payload: _Optional[_Union[_observation_pb2.PayloadLimits, _Mapping]] = ..., max_num_samples: _Optional[int] = ..., max_num_candidates: _Optional[int] = ..., min_deadline_s: _Optional[float] = ..., max_deadline_s: _Optional[float] = ..., idle_timeout_s: _Optional[float] = ...) -> None: ...

class OpenSessionRequest(_message.Message):
    __slots__ = ("options", "client_name", "sends")
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    CLIENT_NAME_FIELD_NUMBER: _ClassVar[int]
    SENDS_FIELD_NUMBER: _ClassVar[int]
    options: SessionOptions
    client_name: str
    sends: RobotSends
    def __init__(self, options: _Optional[_Union[SessionOptions, _Mapping]] = ..., client_name: _Optional[str] = ..., sends: _Optional[_Union[RobotSends, _Mapping]] = ...) -> None: ...

class RobotSends(_message.Message):
    __slots__ = ("cameras", "extras")
    CAMERAS_FIELD_NUMBER: _ClassVar[int]
    EXTRAS_FIELD_NUMBER: _ClassVar[int]
    cameras: _containers.RepeatedScalarFieldContainer[str]
    extras: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, cameras: _Optional[_Iterable[str]] = ..., extras: _Optional[_Iterable[str]] = ...) -> None: ...

class ModelInputs(_message.Message):
    __slots__ = ("cameras", "state_shape", "extras", "image_encodings", "control_hz")
    CAMERAS_FIELD_NUMBER: _ClassVar[int]
    STATE_SHAPE_FIELD_NUMBER: _ClassVar[int]
    EXTRAS_FIELD_NUMBER: _ClassVar[int]
    IMAGE_ENCODINGS_FIELD_NUMBER: _ClassVar[int]
    CONTROL_HZ_FIELD_NUMBER: _ClassVar[int]
    cameras: _containers.RepeatedCompositeFieldContainer[CameraInput]
    state_shape: _containers.RepeatedScalarFieldContainer[int]
    extras: _containers.RepeatedScalarFieldContainer[str]
    image_encodings: _containers.RepeatedScalarFieldContainer[str]
    control_hz: float
    def __init__(self, cameras: _Optional[_Iterable[_Union[CameraInput, _Mapping]]] = ..., state_shape: _Optional[_Iterable[int]] = ..., extras: _Optional[_Iterable[str]] = ..., image_encodings: _Optional[_Iterable[str]] = ..., control_hz: _Optional[float] = ...) -> None: ...

class CameraInput(_message.Message):
    __slots__ = ("name", "height", "width", "read_by")
    NAME_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    READ_BY_FIELD_NUMBER: _ClassVar[int]
    name: str
    height: int
    width: int
    read_by: str
    def __init__(self, name: _Optional[str] = ..., height: _Optional[int] = ..., width: _Optional[int] = ..., read_by: _Optional[str] = ...) -> None: ...

class OpenSessionResponse(_message.Message):
    __slots__ = ("session_id", "effective_options", "limits", "action_horizon", "action_dim", "cameras", "inputs")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    EFFECTIVE_OPTIONS_FIELD_NUMBER: _ClassVar[int]
    LIMITS_FIELD_NUMBER: _ClassVar[int]
    ACTION_HORIZON_FIELD_NUMBER: _ClassVar[int]
    ACTION_DIM_FIELD_NUMBER: _ClassVar[int]
    CAMERAS_FIELD_NUMBER: _ClassVar[int]
    INPUTS_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    effective_options: SessionOptions
    limits: SessionLimits
    action_horizon: int
    action_dim: int
    cameras: _containers.RepeatedScalarFieldContainer[str]
    inputs: ModelInputs
    def __init__(self, session_id: _Optional[str] = ..., effective_options: _Optional[_Union[SessionOptions, _Mapping]] = ..., limits: _Optional[_Union[SessionLimits, _Mapping]] = ..., action_horizon: _Optional[int] = ..., action_dim: _Optional[int] = ..., cameras: _Optional[_Iterable[str]] = ..., inputs: _Optional[_Union[ModelInputs, _Mapping]] = ...) -> None: ...

class StageTimings(_message.Message):
    __slots__ = ("policy_ms", "fps_ms", "world_model_ms", "critic_ms", "total_ms", "queue_ms", "pace_ms", "speculation_saved_ms")
    POLICY_MS_FIELD_NUMBER: _ClassVar[int]
    FPS_MS_FIELD_NUMBER: _ClassVar[int]
    WORLD_MODEL_MS_FIELD_NUMBER: _ClassVar[int]
    CRITIC_MS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_MS_FIELD_NUMBER: _ClassVar[int]
    QUEUE_MS_FIELD_NUMBER: _ClassVar[int]
    PACE_MS_FIELD_NUMBER: _ClassVar[int]
    SPECULATION_SAVED_MS_FIELD_NUMBER: _ClassVar[int]
    policy_ms: float
    fps_ms: float
    world_model_ms: float
    critic_ms: float
    total_ms: float
    queue_ms: float
    pace_ms: float
    speculation_saved_ms: float
    def __init__(self, policy_ms: _Optional[float] = ..., fps_ms: _Optional[float] = ..., world_model_ms: _Optional[float] = ..., critic_ms: _Optional[float] = ..., total_ms: _Optional[float] = ..., queue_ms: _Optional[float] = ..., pace_ms: _Optional[float] = ..., speculation_saved_ms: _Optional[float] = ...) -> None: ...

class SteeringDiagnostics(_message.Message):
    __slots__ = ("num_samples", "num_candidates", "candidate_indices", "votes", "pairwise", "fps_spread", "arrived", "switch_margin", "kept_base", "seam_distances", "speculation_state_distance", "speculation_image_distance")
    NUM_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    NUM_CANDIDATES_FIELD_NUMBER: _ClassVar[int]
    CANDIDATE_INDICES_FIELD_NUMBER: _ClassVar[int]
    VOTES_FIELD_NUMBER: _ClassVar[int]
    PAIRWISE_FIELD_NUMBER: _ClassVar[int]
    FPS_SPREAD_FIELD_NUMBER: _ClassVar[int]
    ARRIVED_FIELD_NUMBER: _ClassVar[int]
    SWITCH_MARGIN_FIELD_NUMBER: _ClassVar[int]
    KEPT_BASE_FIELD_NUMBER: _ClassVar[int]
    SEAM_DISTANCES_FIELD_NUMBER: _ClassVar[int]
    SPECULATION_STATE_DISTANCE_FIELD_NUMBER: _ClassVar[int]
    SPECULATION_IMAGE_DISTANCE_FIELD_NUMBER: _ClassVar[int]
    num_samples: int
    num_candidates: int
    candidate_indices: _containers.RepeatedScalarFieldContainer[int]
    votes: _containers.RepeatedScalarFieldContainer[float]
    pairwise: _tensor_pb2.Tensor
    fps_spread: float
    arrived: _containers.RepeatedScalarFieldContainer[int]
    switch_margin: float
    kept_base: bool
    seam_distances: _containers.RepeatedScalarFieldContainer[float]
    speculation_state_distance: float
    speculation_image_distance: float
    def __init__(self, num_samples: _Optional[int] = ..., num_candidates: _Optional[int] = ..., candidate_indices: _Optional[_Iterable[int]] = ..., votes: _Optional[_Iterable[float]] = ..., pairwise: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., fps_spread: _Optional[float] = ..., arrived: _Optional[_Iterable[int]] = ..., switch_margin: _Optional[float] = ..., kept_base: _Optional[bool] = ..., seam_distances: _Optional[_Iterable[float]] = ..., speculation_state_distance: _Optional[float] = ..., speculation_image_distance: _Optional[float] = ...) -> None: ...

class ActionChunk(_message.Message):
    __slots__ = ("seq", "actions", "execute_steps", "chosen_index", "fallback", "fallback_reason", "timings", "diagnostics", "dropped_observations", "session_id", "fallback_detail", "selection", "speculation", "speculation_reason")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    EXECUTE_STEPS_FIELD_NUMBER: _ClassVar[int]
    CHOSEN_INDEX_FIELD_NUMBER: _ClassVar[int]
    FALLBACK_FIELD_NUMBER: _ClassVar[int]
    FALLBACK_REASON_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    DIAGNOSTICS_FIELD_NUMBER: _ClassVar[int]
    DROPPED_OBSERVATIONS_FIELD_NUMBER: _ClassVar[int]
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    FALLBACK_DETAIL_FIELD_NUMBER: _ClassVar[int]
    SELECTION_FIELD_NUMBER: _ClassVar[int]
    SPECULATION_FIELD_NUMBER: _ClassVar[int]
    SPECULATION_REASON_FIELD_NUMBER: _ClassVar[int]
    seq: int
    actions: _tensor_pb2.Tensor
    execute_steps: int
    chosen_index: int
    fallback: bool
    fallback_reason: str
    timings: StageTimings
    diagnostics: SteeringDiagnostics
    dropped_observations: int
    session_id: str
    fallback_detail: str
    selection: str
    speculation: str
    speculation_reason: str
    def __init__(self, seq: _Optional[int] = ..., actions: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., execute_steps: _Optional[int] = ..., chosen_index: _Optional[int] = ..., fallback: _Optional[bool] = ..., fallback_reason: _Optional[str] = ..., timings: _Optional[_Union[StageTimings, _Mapping]] = ..., diagnostics: _Optional[_Union[SteeringDiagnostics, _Mapping]] = ..., dropped_observations: _Optional[int] = ..., session_id: _Optional[str] = ..., fallback_detail: _Optional[str] = ..., selection: _Optional[str] = ..., speculation: _Optional[str] = ..., speculation_reason: _Optional[str] = ...) -> None: ...

class EndSessionRequest(_message.Message):
    __slots__ = ("session_id", "outcome")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    OUTCOME_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    outcome: Outcome
    def __init__(self, session_id: _Optional[str] = ..., outcome: _Optional[_Union[Outcome, str]] = ...) -> None: ...

class EndSessionResponse(_message.Message):
    __slots__ = ("session_id", "steps", "fallbacks", "dropped_observations", "flagged")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    FALLBACKS_FIELD_NUMBER: _ClassVar[int]
    DROPPED_OBSERVATIONS_FIELD_NUMBER: _ClassVar[int]
    FLAGGED_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    steps: int
    fallbacks: int
    dropped_observations: int
    flagged: int
    def __init__(self, session_id: _Optional[str] = ..., steps: _Optional[int] = ..., fallbacks: _Optional[int] = ..., dropped_observations: _Optional[int] = ..., flagged: _Optional[int] = ...) -> None: ...
