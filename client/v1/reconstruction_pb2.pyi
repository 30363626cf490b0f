from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class DType(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    DTYPE_UNSPECIFIED: _ClassVar[DType]
    DTYPE_FLOAT16: _ClassVar[DType]
    DTYPE_FLOAT32: _ClassVar[DType]
    DTYPE_FLOAT64: _ClassVar[DType]
    DTYPE_UINT8: _ClassVar[DType]
    DTYPE_INT32: _ClassVar[DType]

class CachePolicy(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    CACHE_POLICY_UNSPECIFIED: _ClassVar[CachePolicy]
    CACHE_POLICY_FULL: _ClassVar[CachePolicy]
    CACHE_POLICY_XSTREAM: _ClassVar[CachePolicy]
    CACHE_POLICY_SLIDING: _ClassVar[CachePolicy]
    CACHE_POLICY_RANDOM: _ClassVar[CachePolicy]

class Output(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    OUTPUT_UNSPECIFIED: _ClassVar[Output]
    OUTPUT_DEPTH: _ClassVar[Output]
    OUTPUT_DEPTH_CONF: _ClassVar[Output]
    OUTPUT_WORLD_POINTS: _ClassVar[Output]
    OUTPUT_WORLD_POINTS_CONF: _ClassVar[Output]
    OUTPUT_CAMERA: _ClassVar[Output]

class Precision(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    PRECISION_UNSPECIFIED: _ClassVar[Precision]
    PRECISION_FLOAT32: _ClassVar[Precision]
    PRECISION_FLOAT16: _ClassVar[Precision]

class ResizeMode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    RESIZE_MODE_UNSPECIFIED: _ClassVar[ResizeMode]
    RESIZE_MODE_CROP: _ClassVar[ResizeMode]
    RESIZE_MODE_PAD: _ClassVar[ResizeMode]
    RESIZE_MODE_NONE: _ClassVar[ResizeMode]

class BackpressurePolicy(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    BACKPRESSURE_POLICY_UNSPECIFIED: _ClassVar[BackpressurePolicy]
    BACKPRESSURE_POLICY_WAIT: _ClassVar[BackpressurePolicy]
    BACKPRESSURE_POLICY_DROP_OLDEST: _ClassVar[BackpressurePolicy]

class DropReason(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    DROP_REASON_UNSPECIFIED: _ClassVar[DropReason]
    DROP_REASON_QUEUE_FULL: _ClassVar[DropReason]
    DROP_REASON_DRAINING: _ClassVar[DropReason]
    DROP_REASON_RESULT_LOST: _ClassVar[DropReason]

class EndReason(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    END_REASON_UNSPECIFIED: _ClassVar[EndReason]
    END_REASON_CLIENT_END: _ClassVar[EndReason]
    END_REASON_IDLE_TIMEOUT: _ClassVar[EndReason]
    END_REASON_CANCELLED: _ClassVar[EndReason]
    END_REASON_ERROR: _ClassVar[EndReason]
    END_REASON_DRAIN: _ClassVar[EndReason]
DTYPE_UNSPECIFIED: DType
DTYPE_FLOAT16: DType
DTYPE_FLOAT32: DType
DTYPE_FLOAT64: DType
DTYPE_UINT8: DType
DTYPE_INT32: DType
CACHE_POLICY_UNSPECIFIED: CachePolicy
CACHE_POLICY_FULL: CachePolicy
CACHE_POLICY_XSTREAM: CachePolicy
CACHE_POLICY_SLIDING: CachePolicy
CACHE_POLICY_RANDOM: CachePolicy
OUTPUT_UNSPECIFIED: Output
OUTPUT_DEPTH: Output
OUTPUT_DEPTH_CONF: Output
OUTPUT_WORLD_POINTS: Output
OUTPUT_WORLD_POINTS_CONF: Output
OUTPUT_CAMERA: Output
PRECISION_UNSPECIFIED: Precision
PRECISION_FLOAT32: Precision
PRECISION_FLOAT16: Precision
RESIZE_MODE_UNSPECIFIED: ResizeMode
RESIZE_MODE_CROP: ResizeMode
RESIZE_MODE_PAD: ResizeMode
RESIZE_MODE_NONE: ResizeMode
BACKPRESSURE_POLICY_UNSPECIFIED: BackpressurePolicy
BACKPRESSURE_POLICY_WAIT: BackpressurePolicy
BACKPRESSURE_POLICY_DROP_OLDEST: BackpressurePolicy
DROP_REASON_UNSPECIFIED: DropReason
DROP_REASON_QUEUE_FULL: DropReason
DROP_REASON_DRAINING: DropReason
DROP_REASON_RESULT_LOST: DropReason
END_REASON_UNSPECIFIED: EndReason
END_REASON_CLIENT_END: EndReason
END_REASON_IDLE_TIMEOUT: EndReason
END_REASON_CANCELLED: EndReason
END_REASON_ERROR: EndReason
END_REASON_DRAIN: EndReason

class Tensor(_message.Message):
    __slots__ = ("data", "shape", "dtype")
    DATA_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    data: bytes
    shape: _containers.RepeatedScalarFieldContainer[int]
    dtype: DType
    def __init__(self, data: _Optional[bytes] = ..., shape: _Optional[_Iterable[int]] = ..., dtype: _Optional[_Union[DType, str]] = ...) -> None: ...

class CacheSettings(_message.Message):
    __slots__ = ("policy", "max_tokens", "kv_bits", "pool_size", "group_size", "max_frames", "quantize_camera")
    POLICY_FIELD_NUMBER: _ClassVar[int]
    MAX_TOKENS_FIELD_NUMBER: _ClassVar[int]
    KV_BITS_FIELD_NUMBER: _ClassVar[int]
    POOL_SIZE_FIELD_NUMBER: _ClassVar[int]
    GROUP_SIZE_FIELD_NUMBER: _ClassVar[int]
    MAX_FRAMES_FIELD_NUMBER: _ClassVar[int]
    QUANTIZE_CAMERA_FIELD_NUMBER: _ClassVar[int]
    policy: CachePolicy
    max_tokens: int
    kv_bits: int
    pool_size: int
    group_size: int
    max_frames: int
    quantize_camera: bool
    def __init__(self, policy: _Optional[_Union[CachePolicy, str]] = ..., max_tokens: _Optional[int] = ..., kv_bits: _Optional[int] = ..., pool_size: _Optional[int] = ..., group_size: _Optional[int] = ..., max_frames: _Optional[int] = ..., quantize_camera: _Optional[bool] = ...) -> None: ...

class ClientMessage(_message.Message):
    __slots__ = ("open", "frame", "close")
    OPEN_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    CLOSE_FIELD_NUMBER: _ClassVar[int]
    open: SessionOpen
    frame: Frame
    close: SessionClose
    def __init__(self, open: _Optional[_Union[SessionOpen, _Mapping]] = ..., frame: _Optional[_Union[Frame, _Mapping]] = ..., close: _Optional[_Union[SessionClose, _Mapping]] = ...) -> None: ...

class SessionOpen(_message.Message):
    __slots__ = ("cache", "outputs", "precision", "client_label", "frame_width", "frame_height", "resize_mode", "target_size", "backpressure", "wait_for_admission", "admission_timeout_ms", "resumable", "resume_token", "next_frame_index")
    CACHE_FIELD_NUMBER: _ClassVar[int]
    OUTPUTS_FIELD_NUMBER: _ClassVar[int]
    PRECISION_FIELD_NUMBER: _ClassVar[int]
    CLIENT_LABEL_FIELD_NUMBER: _ClassVar[int]
    FRAME_WIDTH_FIELD_NUMBER: _ClassVar[int]
    FRAME_HEIGHT_FIELD_NUMBER: _ClassVar[int]
    RESIZE_MODE_FIELD_NUMBER: _ClassVar[int]
    TARGET_SIZE_FIELD_NUMBER: _ClassVar[int]
    BACKPRESSURE_FIELD_NUMBER: _ClassVar[int]
    WAIT_FOR_ADMISSION_FIELD_NUMBER: _ClassVar[int]
    ADMISSION_TIMEOUT_MS_FIELD_NUMBER: _ClassVar[int]
    RESUMABLE_FIELD_NUMBER: _ClassVar[int]
    RESUME_TOKEN_FIELD_NUMBER: _ClassVar[int]
    NEXT_FRAME_INDEX_FIELD_NUMBER: _ClassVar[int]
    cache: CacheSettings
    outputs: _containers.RepeatedScalarFieldContainer[Output]
    precision: Precision
    client_label: str
    frame_width: int
    frame_height: int
    resize_mode: ResizeMode
    target_size: int
    backpressure: BackpressurePolicy
    wait_for_admission: bool
    admission_timeout_ms: int
    resumable: bool
    resume_token: str
    next_frame_index: int
    def __init__(self, cache: _Optional[_Union[CacheSettings, _Mapping]] = ..., outputs: _Optional[_Iterable[_Union[Output, str]]] = ..., precision: _Optional[_Union[Precision, str]] = ..., client_label: _Optional[str] = ..., frame_width: _Optional[int] = ..., frame_height: _Optional[int] = ..., resize_mode: _Optional[_Union[ResizeMode, str]] = ..., target_size: _Optional[int] = ..., backpressure: _Optional[_Union[BackpressurePolicy, str]] = ..., wait_for_admission: _Optional[bool] = ..., admission_timeout_ms: _Optional[int] = ..., resumable: _Optional[bool] = ..., resume_token: _Optional[str] = ..., next_frame_index: _Optional[int] = ...) -> None: ...

class Frame(_message.Message):
    __slots__ = ("sequence_number", "client_timestamp_us", "encoded", "raw", "pixels")
    SEQUENCE_NUMBER_FIELD_NUMBER: _ClassVar[int]
    CLIENT_TIMESTAMP_US_FIELD_NUMBER: _ClassVar[int]
    ENCODED_FIELD_NUMBER: _ClassVar[int]
    RAW_FIELD_NUMBER: _ClassVar[int]
    PIXELS_FIELD_NUMBER: _ClassVar[int]
    sequence_number: int
    client_timestamp_us: int
    encoded: bytes
    raw: RawImage
    pixels: Tensor
    def __init__(self, sequence_number: _Optional[int] = ..., client_timestamp_us: _Optional[int] = ..., encoded: _Optional[bytes] = ..., raw: _Optional[_Union[RawImage, _Mapping]] = ..., pixels: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...

class RawImage(_message.Message):
    __slots__ = ("data", "width", "height")
    DATA_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    data: bytes
    width: int
    height: int
    def __init__(self, data: _Optional[bytes] = ..., width: _Optional[int] = ..., height: _Optional[int] = ...) -> None: ...

class SessionClose(_message.Message):
    __slots__ = ("abandon",)
    ABANDON_FIELD_NUMBER: _ClassVar[int]
    abandon: bool
    def __init__(self, abandon: _Optional[bool] = ...) -> None: ...

class ServerMessage(_message.Message):
    __slots__ = ("accepted", "result", "dropped", "status")
    ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    RESULT_FIELD_NUMBER: _ClassVar[int]
    DROPPED_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    accepted: SessionAccepted
    result: FrameResult
    dropped: FrameDropped
    status: SessionStatus
    def __init__(self, accepted: _Optional[_Union[SessionAccepted, _Mapping]] = ..., result: _Optional[_Union[FrameResult, _Mapping]] = ..., dropped: _Optional[_Union[FrameDropped, _Mapping]] = ..., status: _Optional[_Union[SessionStatus, _Mapping]] = ...) -> None: ...

class SessionAccepted(_message.Message):
    __slots__ = ("session_id", "granted_budget_bytes", "cache_budget_bytes", "workspace_bytes", "cache", "model", "input_width", "input_height", "outputs", "precision", "max_pending_frames", "backpressure", "idle_timeout_ms", "admission_wait_ms", "resume_token", "resume_window_ms", "resumed", "frames_received", "last_sequence_number_received", "frames_processed")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    GRANTED_BUDGET_BYTES_FIELD_NUMBER: _ClassVar[int]
    CACHE_BUDGET_BYTES_FIELD_NUMBER: _ClassVar[int]
    WORKSPACE_BYTES_FIELD_NUMBER: _ClassVar[int]
    CACHE_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    INPUT_WIDTH_FIELD_NUMBER: _ClassVar[int]
    INPUT_HEIGHT_FIELD_NUMBER: _ClassVar[int]
    OUTPUTS_FIELD_NUMBER: _ClassVar[int]
    PRECISION_FIELD_NUMBER: _ClassVar[int]
    MAX_PENDING_FRAMES_FIELD_NUMBER: _ClassVar[int]
    BACKPRESSURE_FIELD_NUMBER: _ClassVar[int]
    IDLE_TIMEOUT_MS_FIELD_NUMBER: _ClassVar[int]
    ADMISSION_WAIT_MS_FIELD_NUMBER: _ClassVar[int]
    RESUME_TOKEN_FIELD_NUMBER: _ClassVar[int]
    RESUME_WINDOW_MS_FIELD_NUMBER: _ClassVar[int]
    RESUMED_FIELD_NUMBER: _ClassVar[int]
    FRAMES_RECEIVED_FIELD_NUMBER: _ClassVar[int]
    LAST_SEQUENCE_NUMBER_RECEIVED_FIELD_NUMBER: _ClassVar[int]
    FRAMES_PROCESSED_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    granted_budget_bytes: int
    cache_budget_bytes: int
    workspace_bytes: int
    cache: CacheSettings
    model: ModelInfo
    input_width: int
    input_height: int
    outputs: _containers.RepeatedScalarFieldContainer[Output]
    precision: Precision
    max_pending_frames: int
    backpressure: BackpressurePolicy
    idle_timeout_ms: int
    admission_wait_ms: int
    resume_token: str
    resume_window_ms: int
    resumed: bool
    frames_received: int
    last_sequence_number_received: int
    frames_processed: int
    def __init__(self, session_id: _Optional[str] = ..., granted_budget_bytes: _Optional[int] = ..., cache_budget_bytes: _Optional[int] = ..., workspace_bytes: _Optional[int] = ..., cache: _Optional[_Union[CacheSettings, _Mapping]] = ..., model: _Optional[_Union[ModelInfo, _Mapping]] = ..., input_width: _Optional[int] = ..., input_height: _Optional[int] = ..., outputs: _Optional[_Iterable[_Union[Output, str]]] = ..., precision: _Optional[_Union[Precision, str]] = ..., max_pending_frames: _Optional[int] = ..., backpressure: _Optional[_Union[BackpressurePolicy, str]] = ..., idle_timeout_ms: _Optional[int] = ..., admission_wait_ms: _Optional[int] = ..., resume_token: _Optional[str] = ..., resume_window_ms: _Optional[int] = ..., resumed: _Optional[bool] = ..., frames_received: _Optional[int] = ..., last_sequence_number_received: _Optional[int] = ..., frames_processed: _Optional[int] = ...) -> None: ...

class Camera(_message.Message):
    __slots__ = ("pose_enc", "extrinsic", "intrinsic")
    POSE_ENC_FIELD_NUMBER: _ClassVar[int]
    EXTRINSIC_FIELD_NUMBER: _ClassVar[int]
    INTRINSIC_FIELD_NUMBER: _ClassVar[int]
    pose_enc: Tensor
    extrinsic: Tensor
    intrinsic: Tensor
    def __init__(self, pose_enc: _Optional[_Union[Tensor, _Mapping]] = ..., extrinsic: _Optional[_Union[Tensor, _Mapping]] = ..., intrinsic: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...

class FrameResult(_message.Message):
    __slots__ = ("sequence_number", "frame_index", "client_timestamp_us", "depth", "depth_conf", "world_points", "world_points_conf", "camera", "queue_seconds", "compute_seconds", "batch_size", "cache_len_global", "cache_len_camera", "cache_bytes")
    SEQUENCE_NUMBER_FIELD_NUMBER: _ClassVar[int]
    FRAME_INDEX_FIELD_NUMBER: _ClassVar[int]
    CLIENT_TIMESTAMP_US_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    DEPTH_CONF_FIELD_NUMBER: _ClassVar[int]
    WORLD_POINTS_FIELD_NUMBER: _ClassVar[int]
    WORLD_POINTS_CONF_FIELD_NUMBER: _ClassVar[int]
    CAMERA_FIELD_NUMBER: _ClassVar[int]
    QUEUE_SECONDS_FIELD_NUMBER: _ClassVar[int]
    COMPUTE_SECONDS_FIELD_NUMBER: _ClassVar[int]
    BATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    CACHE_LEN_GLOBAL_FIELD_NUMBER: _ClassVar[int]
    CACHE_LEN_CAMERA_FIELD_NUMBER: _ClassVar[int]
    CACHE_BYTES_FIELD_NUMBER: _ClassVar[int]
    sequence_number: int
    frame_index: int
    client_timestamp_us: int
    depth: Tensor
    depth_conf: Tensor
    world_points: Tensor
    world_points_conf: Tensor
    camera: Camera
    queue_seconds: float
    compute_seconds: float
    batch_size: int
    cache_len_global: _containers.RepeatedScalarFieldContainer[int]
    cache_len_camera: _containers.RepeatedScalarFieldContainer[int]
    cache_bytes: int
    def __init__(self, sequence_number: _Optional[int] = ..., frame_index: _Optional[int] = ..., client_timestamp_us: _Optional[int] = ..., depth: _Optional[_Union[Tensor, _Mapping]] = ..., depth_conf: _Optional[_Union[Tensor, _Mapping]] = ..., world_points: _Optional[_Union[Tensor, _Mapping]] = ..., world_points_conf: _Optional[_Union[Tensor, _Mapping]] = ..., camera: _Optional[_Union[Camera, _Mapping]] = ..., queue_seconds: _Optional[float] = ..., compute_seconds: _Optional[float] = ..., batch_size: _Optional[int] = ..., cache_len_global: _Optional[_Iterable[int]] = ..., cache_len_camera: _Optional[_Iterable[int]] = ..., cache_bytes: _Optional[int] = ...) -> None: ...

class FrameDropped(_message.Message):
    __slots__ = ("sequence_number", "reason", "message", "count", "first_sequence_number")
    SEQUENCE_NUMBER_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    COUNT_FIELD_NUMBER: _ClassVar[int]
    FIRST_SEQUENCE_NUMBER_FIELD_NUMBER: _ClassVar[int]
    sequence_number: int
    reason: DropReason
    message: str
    count: int
    first_sequence_number: int
    def __init__(self, sequence_number: _Optional[int] = ..., reason: _Optional[_Union[DropReason, str]] = ..., message: _Optional[str] = ..., count: _Optional[int] = ..., first_sequence_number: _Optional[int] = ...) -> None: ...

class SessionStatus(_message.Message):
    __slots__ = ("reason", "code", "message", "frames_received", "frames_processed", "frames_dropped", "resumable")
    REASON_FIELD_NUMBER: _ClassVar[int]
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    FRAMES_RECEIVED_FIELD_NUMBER: _ClassVar[int]
    FRAMES_PROCESSED_FIELD_NUMBER: _ClassVar[int]
    FRAMES_DROPPED_FIELD_NUMBER: _ClassVar[int]
    RESUMABLE_FIELD_NUMBER: _ClassVar[int]
    reason: EndReason
    code: int
    message: str
    frames_received: int
    frames_processed: int
    frames_dropped: int
    resumable: bool
    def __init__(self, reason: _Optional[_Union[EndReason, str]] = ..., code: _Optional[int] = ..., message: _Optional[str] = ..., frames_received: _Optional[int] = ..., frames_processed: _Optional[int] = ..., frames_dropped: _Optional[int] = ..., resumable: _Optional[bool] = ...) -> None: ...

class GetServerInfoRequest(_message.Message):
    __slots__ = ("session",)
    SESSION_FIELD_NUMBER: _ClassVar[int]
    session: SessionOpen
    def __init__(self, session: _Optional[_Union[SessionOpen, _Mapping]] = ...) -> None: ...

class ModelInfo(_message.Message):
    __slots__ = ("name", "num_parameters", "dtype", "img_size", "patch_size", "global_layers", "camera_layers")
    NAME_FIELD_NUMBER: _ClassVar[int]
    NUM_PARAMETERS_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    IMG_SIZE_FIELD_NUMBER: _ClassVar[int]
    PATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    GLOBAL_LAYERS_FIELD_NUMBER: _ClassVar[int]
    CAMERA_LAYERS_FIELD_NUMBER: _ClassVar[int]
    name: str
    num_parameters: int
    dtype: str
    img_size: int
    patch_size: int
    global_layers: int
    camera_layers: int
    def __init__(self, name: _Optional[str] = ..., num_parameters: _Optional[int] = ..., dtype: _Optional[str] = ..., img_size: _Optional[int] = ..., patch_size: _Optional[int] = ..., global_layers: _Optional[int] = ..., camera_layers: _Optional[int] = ...) -> None: ...

class DeviceInfo(_message.Message):
    __slots__ = ("name", "description", "memory_allocated_bytes")
    NAME_FIELD_NUMBER: _ClassVar[int]
    DESCRIPTION_FIELD_NUMBER: _ClassVar[int]
    MEMORY_ALLOCATED_BYTES_FIELD_NUMBER: _ClassVar[int]
    name: str
    description: str
    memory_allocated_bytes: int
    def __init__(self, name: _Optional[str] = ..., description: _Optional[str] = ..., memory_allocated_bytes: _Optional[int] = ...) -> None: ...

class Budget(_message.Message):
    __slots__ = ("total_bytes", "cache_bytes", "workspace_bytes", "cache_parts", "input_width", "input_height", "tokens_per_frame")
    class CachePartsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: int
        def __init__(self, key: _Optional[str] = ..., value: _Optional[int] = ...) -> None: ...
    TOTAL_BYTES_FIELD_NUMBER: _ClassVar[int]
    CACHE_BYTES_FIELD_NUMBER: _ClassVar[int]
    WORKSPACE_BYTES_FIELD_NUMBER: _ClassVar[int]
    CACHE_PARTS_FIELD_NUMBER: _ClassVar[int]
    INPUT_WIDTH_FIELD_NUMBER: _ClassVar[int]
    INPUT_HEIGHT_FIELD_NUMBER: _ClassVar[int]
    TOKENS_PER_FRAME_FIELD_NUMBER: _ClassVar[int]
    total_bytes: int
    cache_bytes: int
    workspace_bytes: int
    cache_parts: _containers.ScalarMap[str, int]
    input_width: int
    input_height: int
    tokens_per_frame: int
    def __init__(self, total_bytes: _Optional[int] = ..., cache_bytes: _Optional[int] = ..., workspace_bytes: _Optional[int] = ..., cache_parts: _Optional[_Mapping[str, int]] = ..., input_width: _Optional[int] = ..., input_height: _Optional[int] = ..., tokens_per_frame: _Optional[int] = ...) -> None: ...

class Limits(_message.Message):
    __slots__ = ("max_frame_pixels", "max_receive_message_bytes", "max_send_message_bytes", "max_cache_tokens", "full_policy_allowed", "max_full_frames", "max_pending_frames", "default_cache", "max_session_bytes", "max_sessions_per_client", "default_target_size", "default_resize_mode")
    MAX_FRAME_PIXELS_FIELD_NUMBER: _ClassVar[int]
    MAX_RECEIVE_MESSAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    MAX_SEND_MESSAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    MAX_CACHE_TOKENS_FIELD_NUMBER: _ClassVar[int]
    FULL_POLICY_ALLOWED_FIELD_NUMBER: _ClassVar[int]
    MAX_FULL_FRAMES_FIELD_NUMBER: _ClassVar[int]
    MAX_PENDING_FRAMES_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_CACHE_FIELD_NUMBER: _ClassVar[int]
    MAX_SESSION_BYTES_FIELD_NUMBER: _ClassVar[int]
    MAX_SESSIONS_PER_CLIENT_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_TARGET_SIZE_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_RESIZE_MODE_FIELD_NUMBER: _ClassVar[int]
    max_frame_pixels: int
    max_receive_message_bytes: int
    max_send_message_bytes: int
    max_cache_tokens: int
    full_policy_allowed: bool
    max_full_frames: int
    max_pending_frames: int
    default_cache: CacheSettings
    max_session_bytes: int
    max_sessions_per_client: int
    default_target_size: int
    default_resize_mode: ResizeMode
    def __init__(self, max_frame_pixels: _Optional[int] = ..., max_receive_message_bytes: _Optional[int] = ..., max_send_message_bytes: _Optional[int] = ..., max_cache_tokens: _Optional[int] = ..., full_policy_allowed: _Optional[bool] = ..., max_full_frames: _Optional[int] = ..., max_pending_frames: _Optional[int] = ..., default_cache: _Optional[_Union[CacheSettings, _Mapping]] = ..., max_session_bytes: _Optional[int] = ..., max_sessions_per_client: _Optional[int] = ..., default_target_size: _Optional[int] = ..., default_resize_mode: _Optional[_Union[ResizeMode, str]] = ...) -> None: ...

class ServerInfo(_message.Message):
    __slots__ = ("version", "model", "device", "capacity_bytes", "reserved_bytes", "cache_bytes_in_use", "sessions_active", "sessions_capacity", "sessions_free", "budget", "limits", "admission_queue_length", "draining", "measured_fps", "target_fps_per_session", "device_bytes", "weights_bytes", "batch_workspace_bytes", "sessions_fit")
    VERSION_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    DEVICE_FIELD_NUMBER: _ClassVar[int]
    CAPACITY_BYTES_FIELD_NUMBER: _ClassVar[int]
    RESERVED_BYTES_FIELD_NUMBER: _ClassVar[int]
    CACHE_BYTES_IN_USE_FIELD_NUMBER: _ClassVar[int]
    SESSIONS_ACTIVE_FIELD_NUMBER: _ClassVar[int]
    SESSIONS_CAPACITY_FIELD_NUMBER: _ClassVar[int]
    SESSIONS_FREE_FIELD_NUMBER: _ClassVar[int]
    BUDGET_FIELD_NUMBER: _ClassVar[int]
    LIMITS_FIELD_NUMBER: _ClassVar[int]
    ADMISSION_QUEUE_LENGTH_FIELD_NUMBER: _ClassVar[int]
    DRAINING_FIELD_NUMBER: _ClassVar[int]
    MEASURED_FPS_FIELD_NUMBER: _ClassVar[int]
    TARGET_FPS_PER_SESSION_FIELD_NUMBER: _ClassVar[int]
    DEVICE_BYTES_FIELD_NUMBER: _ClassVar[int]
    WEIGHTS_BYTES_FIELD_NUMBER: _ClassVar[int]
    BATCH_WORKSPACE_BYTES_FIELD_NUMBER: _ClassVar[int]
    SESSIONS_FIT_FIELD_NUMBER: _ClassVar[int]
    version: str
    model: ModelInfo
    device: DeviceInfo
    capacity_bytes: int
    reserved_bytes: int
    cache_bytes_in_use: int
    sessions_active: int
    sessions_capacity: int
    sessions_free: int
    budget: Budget
    limits: Limits
    admission_queue_length: int
    draining: bool
    measured_fps: float
    target_fps_per_session: float
    device_bytes: int
    weights_bytes: int
    batch_workspace_bytes: int
    sessions_fit: int
    def __init__(self, version: _Optional[str] = ..., model: _Optional[_Union[ModelInfo, _Mapping]] = ..., device: _Optional[_Union[DeviceInfo, _Mapping]] = ..., capacity_bytes: _Optional[int] = ..., reserved_bytes: _Optional[int] = ..., cache_bytes_in_use: _Optional[int] = ..., sessions_active: _Optional[int] = ..., sessions_capacity: _Optional[int] = ..., sessions_free: _Optional[int] = ..., budget: _Optional[_Union[Budget, _Mapping]] = ..., limits: _Optional[_Union[Limits, _Mapping]] = ..., admission_queue_length: _Optional[int] = ..., draining: _Optional[bool] = ..., measured_fps: _Optional[float] = ..., target_fps_per_session: _Optional[float] = ..., device_bytes: _Optional[int] = ..., weights_bytes: _Optional[int] = ..., batch_workspace_bytes: _Optional[int] = ..., sessions_fit: _Optional[int] = ...) -> None: ...
