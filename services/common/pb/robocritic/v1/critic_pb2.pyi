# Generated from proto/robocritic/v1/critic.proto by `python -m services.common.pb.generate`. DO NOT EDIT.
from services.common.pb.robocritic.v1 import tensor_pb2 as _tensor_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Preference(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    PREFERENCE_UNSPECIFIED: _ClassVar[Preference]
    PREFERENCE_A: _ClassVar[Preference]
    PREFERENCE_B: _ClassVar[Preference]
PREFERENCE_UNSPECIFIED: Preference
PREFERENCE_A: Preference
PREFERENCE_B: Preference

class CompareRequest(_message.Message):
    __slots__ = ("task", "a", "b")
    TASK_FIELD_NUMBER: _ClassVar[int]
    A_FIELD_NUMBER: _ClassVar[int]
    B_FIELD_NUMBER: _ClassVar[int]
    task: str
    a: _tensor_pb2.Image
    b: _tensor_pb2.Image
    def __init__(self, task: _Optional[str] = ..., a: _Optional[_Union[_tensor_pb2.Image, _Mapping]] = ..., b: _Optional[_Union[_tensor_pb2.Image, _Mapping]] = ...) -> None: ...

class CompareResponse(_message.Message):
    __slots__ = ("prob_b_better", "preferred")
    PROB_B_BETTER_FIELD_NUMBER: _ClassVar[int]
    PREFERRED_FIELD_NUMBER: _ClassVar[int]
    prob_b_better: float
    preferred: Preference
    def __init__(self, prob_b_better: _Optional[float] = ..., preferred: _Optional[_Union[Preference, str]] = ...) -> None: ...

class RankRequest(_message.Message):
    __slots__ = ("task", "images", "debias")
    TASK_FIELD_NUMBER: _ClassVar[int]
    IMAGES_FIELD_NUMBER: _ClassVar[int]
    DEBIAS_FIELD_NUMBER: _ClassVar[int]
    task: str
    images: _containers.RepeatedCompositeFieldContainer[_tensor_pb2.Image]
    debias: bool
    def __init__(self, task: _Optional[str] = ..., images: _Optional[_Iterable[_Union[_tensor_pb2.Image, _Mapping]]] = ..., debias: _Optional[bool] = ...) -> None: ...

class RankResponse(_message.Message):
    __slots__ = ("votes", "pairwise", "winner")
    VOTES_FIELD_NUMBER: _ClassVar[int]
    PAIRWISE_FIELD_NUMBER: _ClassVar[int]
    WINNER_FIELD_NUMBER: _ClassVar[int]
    votes: _containers.RepeatedScalarFieldContainer[float]
    pairwise: _tensor_pb2.Tensor
    winner: int
    def __init__(self, votes: _Optional[_Iterable[float]] = ..., pairwise: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., winner: _Optional[int] = ...) -> None: ...
