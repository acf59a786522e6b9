# Generated from proto/robocritic/v1/observation.proto by `python -m services.common.pb.generate`. DO NOT EDIT.
from services.common.pb.robocritic.v1 import tensor_pb2 as _tensor_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Observation(_message.Message):
    __slots__ = ("session_id", "seq", "timestamp", "task", "images", "state", "extras")
    class ImagesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: _tensor_pb2.Image
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[_tensor_pb2.Image, _Mapping]] = ...) -> None: ...
    class ExtrasEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: _tensor_pb2.Tensor
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ...) -> None: ...
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    TASK_FIELD_NUMBER: _ClassVar[int]
    IMAGES_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    EXTRAS_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    seq: int
    timestamp: float
    task: str
    images: _containers.MessageMap[str, _tensor_pb2.Image]
    state: _tensor_pb2.Tensor
    extras: _containers.MessageMap[str, _tensor_pb2.Tensor]
    def __init__(self, session_id: _Optional[str] = ..., seq: _Optional[int] = ..., timestamp: _Optional[float] = ..., task: _Optional[str] = ..., images: _Optional[_Mapping[str, _tensor_pb2.Image]] = ..., state: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., extras: _Optional[_Mapping[str, _tensor_pb2.Tensor]] = ...) -> None: ...

class PayloadLimits(_message.Message):
    __slots__ = ("max_message_bytes", "max_tensor_bytes", "max_tensor_dims", "max_image_bytes", "max_image_pixels", "max_total_pixels", "max_images", "max_extras", "max_task_chars")
    MAX_MESSAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    MAX_TENSOR_BYTES_FIELD_NUMBER: _ClassVar[int]
    MAX_TENSOR_DIMS_FIELD_NUMBER: _ClassVar[int]
    MAX_IMAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    MAX_IMAGE_PIXELS_FIELD_NUMBER: _ClassVar[int]
    MAX_TOTAL_PIXELS_FIELD_NUMBER: _ClassVar[int]
    MAX_IMAGES_FIELD_NUMBER: _ClassVar[int]
    MAX_EXTRAS_FIELD_NUMBER: _ClassVar[int]
    MAX_TASK_CHARS_FIELD_NUMBER: _ClassVar[int]
    max_message_bytes: int
    max_tensor_bytes: int
    max_tensor_dims: int
    max_image_bytes: int
    max_image_pixels: int
    max_total_pixels: int
    max_images: int
    max_extras: int
    max_task_chars: int
    def __init__(self, max_message_bytes: _Optional[int] = ..., max_tensor_bytes: _Optional[int] = ..., max_tensor_dims: _Optional[int] = ..., max_image_bytes: _Optional[int] = ..., max_image_pixels: _Optional[int] = ..., max_total_pixels: _Optional[int] = ..., max_images: _Optional[int] = ..., max_extras: _Optional[int] = ..., max_task_chars: _Optional[int] = ...) -> None: ...
