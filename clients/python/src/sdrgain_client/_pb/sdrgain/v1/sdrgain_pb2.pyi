from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Layout(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    LAYOUT_UNSPECIFIED: _ClassVar[Layout]
    LAYOUT_OPENPOSE18: _ClassVar[Layout]
    LAYOUT_COCO17: _ClassVar[Layout]
    LAYOUT_BODY25: _ClassVar[Layout]

class PartStatus(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    PART_STATUS_UNSPECIFIED: _ClassVar[PartStatus]
    PART_STATUS_IMPUTED: _ClassVar[PartStatus]
    PART_STATUS_COMPLETE: _ClassVar[PartStatus]
    PART_STATUS_TOO_FEW_OBSERVED: _ClassVar[PartStatus]
    PART_STATUS_DEGENERATE_EXTENT: _ClassVar[PartStatus]
LAYOUT_UNSPECIFIED: Layout
LAYOUT_OPENPOSE18: Layout
LAYOUT_COCO17: Layout
LAYOUT_BODY25: Layout
PART_STATUS_UNSPECIFIED: PartStatus
PART_STATUS_IMPUTED: PartStatus
PART_STATUS_COMPLETE: PartStatus
PART_STATUS_TOO_FEW_OBSERVED: PartStatus
PART_STATUS_DEGENERATE_EXTENT: PartStatus

class Keypoint(_message.Message):
    __slots__ = ("x", "y", "c")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    C_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    c: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., c: _Optional[float] = ...) -> None: ...

class BoundingBox(_message.Message):
    __slots__ = ("x_min", "y_min", "x_max", "y_max")
    X_MIN_FIELD_NUMBER: _ClassVar[int]
    Y_MIN_FIELD_NUMBER: _ClassVar[int]
    X_MAX_FIELD_NUMBER: _ClassVar[int]
    Y_MAX_FIELD_NUMBER: _ClassVar[int]
    x_min: float
    y_min: float
    x_max: float
    y_max: float
    def __init__(self, x_min: _Optional[float] = ..., y_min: _Optional[float] = ..., x_max: _Optional[float] = ..., y_max: _Optional[float] = ...) -> None: ...

class Pose(_message.Message):
    __slots__ = ("keypoints", "bbox")
    KEYPOINTS_FIELD_NUMBER: _ClassVar[int]
    BBOX_FIELD_NUMBER: _ClassVar[int]
    keypoints: _containers.RepeatedCompositeFieldContainer[Keypoint]
    bbox: BoundingBox
    def __init__(self, keypoints: _Optional[_Iterable[_Union[Keypoint, _Mapping]]] = ..., bbox: _Optional[_Union[BoundingBox, _Mapping]] = ...) -> None: ...

class CompleteRequest(_message.Message):
    __slots__ = ("layout", "min_confidence", "poses")
    LAYOUT_FIELD_NUMBER: _ClassVar[int]
    MIN_CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    POSES_FIELD_NUMBER: _ClassVar[int]
    layout: Layout
    min_confidence: float
    poses: _containers.RepeatedCompositeFieldContainer[Pose]
    def __init__(self, layout: _Optional[_Union[Layout, str]] = ..., min_confidence: _Optional[float] = ..., poses: _Optional[_Iterable[_Union[Pose, _Mapping]]] = ...) -> None: ...

class PartResult(_message.Message):
    __slots__ = ("name", "status")
    NAME_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    name: str
    status: PartStatus
    def __init__(self, name: _Optional[str] = ..., status: _Optional[_Union[PartStatus, str]] = ...) -> None: ...

class CompletedPose(_message.Message):
    __slots__ = ("keypoints", "imputed", "parts", "radius")
    KEYPOINTS_FIELD_NUMBER: _ClassVar[int]
    IMPUTED_FIELD_NUMBER: _ClassVar[int]
    PARTS_FIELD_NUMBER: _ClassVar[int]
    RADIUS_FIELD_NUMBER: _ClassVar[int]
    keypoints: _containers.RepeatedCompositeFieldContainer[Keypoint]
    imputed: _containers.RepeatedScalarFieldContainer[bool]
    parts: _containers.RepeatedCompositeFieldContainer[PartResult]
    radius: _containers.RepeatedCompositeFieldContainer[Radius]
    def __init__(self, keypoints: _Optional[_Iterable[_Union[Keypoint, _Mapping]]] = ..., imputed: _Optional[_Iterable[bool]] = ..., parts: _Optional[_Iterable[_Union[PartResult, _Mapping]]] = ..., radius: _Optional[_Iterable[_Union[Radius, _Mapping]]] = ...) -> None: ...

class Radius(_message.Message):
    __slots__ = ("pixels",)
    PIXELS_FIELD_NUMBER: _ClassVar[int]
    pixels: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, pixels: _Optional[_Iterable[float]] = ...) -> None: ...

class CompleteResponse(_message.Message):
    __slots__ = ("model", "layout", "poses", "radius_levels")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    LAYOUT_FIELD_NUMBER: _ClassVar[int]
    POSES_FIELD_NUMBER: _ClassVar[int]
    RADIUS_LEVELS_FIELD_NUMBER: _ClassVar[int]
    model: str
    layout: Layout
    poses: _containers.RepeatedCompositeFieldContainer[CompletedPose]
    radius_levels: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, model: _Optional[str] = ..., layout: _Optional[_Union[Layout, str]] = ..., poses: _Optional[_Iterable[_Union[CompletedPose, _Mapping]]] = ..., radius_levels: _Optional[_Iterable[float]] = ...) -> None: ...

class CompleteStreamRequest(_message.Message):
    __slots__ = ("frame_id", "request")
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    REQUEST_FIELD_NUMBER: _ClassVar[int]
    frame_id: int
    request: CompleteRequest
    def __init__(self, frame_id: _Optional[int] = ..., request: _Optional[_Union[CompleteRequest, _Mapping]] = ...) -> None: ...

class CompleteStreamResponse(_message.Message):
    __slots__ = ("frame_id", "response", "error")
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    RESPONSE_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    frame_id: int
    response: CompleteResponse
    error: Error
    def __init__(self, frame_id: _Optional[int] = ..., response: _Optional[_Union[CompleteResponse, _Mapping]] = ..., error: _Optional[_Union[Error, _Mapping]] = ...) -> None: ...

class Error(_message.Message):
    __slots__ = ("code", "reason", "message")
    CODE_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    code: int
    reason: str
    message: str
    def __init__(self, code: _Optional[int] = ..., reason: _Optional[str] = ..., message: _Optional[str] = ...) -> None: ...
