"""Between Python values and the `xstreamvggt.v1` messages: session config, frames, results.

The enum names, the tensor codec and the cache settings are those of `xstreamvggt.wire`, which the
server uses too.
"""

from __future__ import annotations

import io
import numbers
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from xstreamvggt_client.cache_config import is_integer
from xstreamvggt_client.v1 import reconstruction_pb2 as pb
from xstreamvggt_client.v1.wire import (
    BACKPRESSURE,
    DROP_REASONS,
    END_REASONS,
    OUTPUTS,
    POLICIES,
    PRECISIONS,
    RESIZE_MODES,
    CacheRequest,
    decode_optional_tensor,
)

__all__ = ["CacheRequest", "DroppedFrame", "SessionConfig", "SessionEnd", "SessionInfo", "StreamResult",
           "frame_message", "frame_size_of"]

@dataclass
class SessionConfig:
    """What a session asks for. None / 0 fields take the server's defaults.

    frame_size (H, W) is the size of every frame that will be sent (filled in from the first frame
    by `stream`). cache: the KV-cache settings (`CacheRequest`: policy, max_tokens, kv_bits, ...,
    max_frames). target_size is the model-input side (multiple of 14; 518 = native).
    """

    frame_size: tuple[int, int] | None = None
    cache: CacheRequest = field(default_factory=CacheRequest)
    outputs: tuple[str, ...] = ()  # empty = all of OUTPUTS
    precision: str | None = None  # float32 | float16
    resize: str | None = None  # crop | pad | none
    target_size: int = 0
    backpressure: str | None = None  # wait | drop_oldest
    wait_for_admission: bool = False
    admission_timeout_s: float = 0.0
    label: str = ""

    def _check_types(self) -> None:
        """ValueError naming a field of the wrong type (protobuf's own errors name neither field nor value)."""
        if isinstance(self.outputs, str):
            raise ValueError(f"SessionConfig.outputs is a tuple of output names, got the string {self.outputs!r} "
                             f"(write ({self.outputs!r},))")
        if not (isinstance(self.frame_size, (tuple, list)) and len(self.frame_size) == 2
                and all(is_integer(v) for v in self.frame_size)):
            raise ValueError(f"SessionConfig.frame_size must be (H, W) integers, got {self.frame_size!r}")
        if not is_integer(self.target_size):
            raise ValueError(f"SessionConfig.target_size must be an integer, got {self.target_size!r}")
        if not isinstance(self.label, str):
            raise ValueError(f"SessionConfig.label must be a string, got {self.label!r}")
        if isinstance(self.admission_timeout_s, bool) or not isinstance(self.admission_timeout_s, numbers.Real):
            raise ValueError(f"SessionConfig.admission_timeout_s must be a number, got {self.admission_timeout_s!r}")

    def to_proto(self) -> pb.SessionOpen:
        """The `SessionOpen` message (validates the names here, before anything is sent)."""
        if self.frame_size is None:
            raise ValueError("SessionConfig.frame_size (H, W) is required")
        self._check_types()
        H, W = (int(v) for v in self.frame_size)
        for name in ("target_size", "admission_timeout_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"SessionConfig.{name} must be >= 0, got {getattr(self, name)}")
        return pb.SessionOpen(
            cache=self.cache.to_proto(),
            outputs=[OUTPUTS.value(o) for o in self.outputs],
            precision=PRECISIONS.value(self.precision),
            client_label=self.label[:128],
            frame_width=W,
            frame_height=H,
            resize_mode=RESIZE_MODES.value(self.resize),
            target_size=self.target_size,
            backpressure=BACKPRESSURE.value(self.backpressure),
            wait_for_admission=self.wait_for_admission,
            admission_timeout_ms=int(round(self.admission_timeout_s * 1000)),
        )


@dataclass
class SessionInfo:
    """The server's answer to an open: `SessionAccepted` as plain values."""

    session_id: str
    granted_budget_bytes: int
    cache_budget_bytes: int
    workspace_bytes: int
    input_size: tuple[int, int]  # (H, W) of the model input = of every output array
    model_name: str
    max_pending_frames: int
    idle_timeout_s: float
    admission_wait_s: float
    precision: str
    cache: CacheRequest | None = None  # the settings in effect, defaults filled in (None: the server did not say)
    proto: Any = field(repr=False, default=None)

    @classmethod
    def from_proto(cls, m: pb.SessionAccepted) -> SessionInfo:
        prec = PRECISIONS.label(m.precision) if m.precision else "float32"
        cache = None
        # servers report the CacheSettings in effect with every field set; a policy newer than these
        # stubs is left unreported rather than failing the session
        if m.HasField("cache") and m.cache.policy and POLICIES.known(m.cache.policy):
            c = m.cache
            cache = CacheRequest(policy=POLICIES.name(c.policy), max_tokens=c.max_tokens, pool_size=c.pool_size,
                                 kv_bits=c.kv_bits, group_size=c.group_size, quantize_camera=c.quantize_camera,
                                 max_frames=c.max_frames)
        return cls(
            session_id=m.session_id,
            granted_budget_bytes=int(m.granted_budget_bytes),
            cache_budget_bytes=int(m.cache_budget_bytes),
            workspace_bytes=int(m.workspace_bytes),
            input_size=(int(m.input_height), int(m.input_width)),
            model_name=m.model.name,
            max_pending_frames=int(m.max_pending_frames),
            idle_timeout_s=m.idle_timeout_ms / 1000.0,
            admission_wait_s=m.admission_wait_ms / 1000.0,
            precision=prec,
            cache=cache,
            proto=m,
        )


@dataclass
class StreamResult:
    """One frame's geometry (numpy, wire dtype for dense arrays; camera float32).

    depth [H, W], depth_conf [H, W], world_points [H, W, 3] (first camera's frame),
    world_points_conf [H, W]; pose_enc [9]; extrinsic [3, 4] camera-from-world (OpenCV axes,
    world = first camera); intrinsic [3, 3] in model-input pixels. Arrays not asked for are None.
    timestamp: the frame's client timestamp in seconds; latency_s: send -> result on this client.
    """

    sequence_number: int
    frame_index: int
    timestamp: float
    depth: np.ndarray | None
    depth_conf: np.ndarray | None
    world_points: np.ndarray | None
    world_points_conf: np.ndarray | None
    pose_enc: np.ndarray | None
    extrinsic: np.ndarray | None
    intrinsic: np.ndarray | None
    queue_seconds: float
    compute_seconds: float
    batch_size: int
    cache_len_global: list[int]
    cache_len_camera: list[int]
    cache_bytes: int
    latency_s: float = float("nan")

    @property
    def camera_to_world(self) -> np.ndarray:
        """[3, 4] pose of the camera in the first camera's frame: [R^T | -R^T t]."""
        if self.extrinsic is None:
            raise ValueError("the camera output was not requested (SessionConfig.outputs)")
        R, t = self.extrinsic[:, :3].astype(np.float64), self.extrinsic[:, 3].astype(np.float64)
        return np.concatenate([R.T, (-R.T @ t)[:, None]], axis=1)

    @classmethod
    def from_proto(cls, m: pb.FrameResult) -> StreamResult:
        cam = m.camera
        return cls(
            sequence_number=int(m.sequence_number),
            frame_index=int(m.frame_index),
            timestamp=m.client_timestamp_us / 1e6,
            depth=decode_optional_tensor(m.depth),
            depth_conf=decode_optional_tensor(m.depth_conf),
            world_points=decode_optional_tensor(m.world_points),
            world_points_conf=decode_optional_tensor(m.world_points_conf),
            pose_enc=decode_optional_tensor(cam.pose_enc),
            extrinsic=decode_optional_tensor(cam.extrinsic),
            intrinsic=decode_optional_tensor(cam.intrinsic),
            queue_seconds=m.queue_seconds,
            compute_seconds=m.compute_seconds,
            batch_size=int(m.batch_size),
            cache_len_global=list(m.cache_len_global),
            cache_len_camera=list(m.cache_len_camera),
            cache_bytes=int(m.cache_bytes),
        )


@dataclass
class DroppedFrame:
    """A frame the server will not process (its queue was full under drop_oldest, or it drained)."""

    sequence_number: int
    reason: str  # queue_full | draining
    message: str

    @classmethod
    def from_proto(cls, m: pb.FrameDropped) -> DroppedFrame:
        return cls(int(m.sequence_number), DROP_REASONS.label(m.reason), m.message)


def dropped_range(m: pb.FrameDropped) -> tuple[int, int]:
    """(first, last) sequence numbers a `FrameDropped` covers: one frame, or a coalesced run
    (every frame the server received with a sequence number in between was dropped)."""
    last = int(m.sequence_number)
    return (int(m.first_sequence_number), last) if m.count > 1 else (last, last)


@dataclass
class SessionEnd:
    """The final `SessionStatus`: why the session ended and its frame counts."""

    reason: str
    code: int
    message: str
    frames_received: int
    frames_processed: int
    frames_dropped: int
    resumable: bool = False  # a drained session the server saved: resume it (any replica sharing its store)

    @classmethod
    def from_proto(cls, m: pb.SessionStatus) -> SessionEnd:
        return cls(
            END_REASONS.label(m.reason),
            int(m.code),
            m.message,
            int(m.frames_received),
            int(m.frames_processed),
            int(m.frames_dropped),
            bool(m.resumable),
        )


def frame_message(frame: Any, sequence_number: int, timestamp_s: float | None = None) -> pb.ClientMessage:
    """A `ClientMessage(frame=...)` from a frame-like value.

    Accepted: a `SourceFrame` (its JPEG/PNG bytes if it has them, else raw/float pixels),
    bytes (an encoded JPEG/PNG), a [H, W, 3] uint8 array (raw RGB8), a [H, W, 3] float array
    in [0, 1] (float pixels, lossless), or a PIL image.
    """
    ts = getattr(frame, "timestamp", None) if timestamp_s is None else timestamp_s
    msg = pb.Frame(sequence_number=int(sequence_number), client_timestamp_us=int(round((ts or 0.0) * 1e6)))
    encoded = getattr(frame, "encoded", None)
    if encoded is not None:
        msg.encoded = encoded
    elif hasattr(frame, "rgb") and hasattr(frame, "pixels"):  # SourceFrame without file bytes
        _set_pixels(msg, frame.rgb if frame.rgb is not None else frame.pixels)
    elif isinstance(frame, (bytes, bytearray, memoryview)):
        msg.encoded = bytes(frame)
    elif hasattr(frame, "save") and hasattr(frame, "mode"):  # PIL image: send as PNG (lossless)
        buf = io.BytesIO()
        frame.convert("RGB").save(buf, format="PNG")
        msg.encoded = buf.getvalue()
    elif isinstance(frame, (str, os.PathLike)):  # a path is not a frame: say how to send a file
        raise ValueError(f"a frame must be an image (array, PIL image, encoded bytes), got the path {str(frame)!r}: "
                         f"read the file first (e.g. Path(...).read_bytes() for a JPEG/PNG)")
    else:
        _set_pixels(msg, np.asarray(frame))
    return pb.ClientMessage(frame=msg)


def _set_pixels(msg: pb.Frame, a: np.ndarray) -> None:
    if a.dtype == object:  # None, a dict, ...: np.asarray wraps anything
        raise ValueError(f"a frame must be an image (array, PIL image, encoded bytes), got {a.item()!r:.60}"
                         if a.ndim == 0 else "a frame array must hold numbers, got Python objects")
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"a frame array must be [H, W, 3] RGB, got shape {list(a.shape)}")
    H, W = a.shape[:2]
    if a.dtype == np.uint8:
        msg.raw.CopyFrom(pb.RawImage(data=np.ascontiguousarray(a).tobytes(), width=W, height=H))
    elif np.issubdtype(a.dtype, np.floating):
        data = np.ascontiguousarray(a, dtype="<f4")
        msg.pixels.CopyFrom(pb.Tensor(data=data.tobytes(), shape=[H, W, 3], dtype=pb.DTYPE_FLOAT32))
    else:
        raise ValueError(f"frame arrays must be uint8 or float in [0, 1], got {a.dtype}")


def frame_size_of(frame: Any) -> tuple[int, int]:
    """(H, W) of a frame-like value (decodes only the header of encoded bytes)."""
    if hasattr(frame, "size") and isinstance(frame.size, tuple) and hasattr(frame, "rgb"):
        return frame.size
    if isinstance(frame, (bytes, bytearray, memoryview)):
        from PIL import Image

        try:
            w, h = Image.open(io.BytesIO(bytes(frame))).size
        except OSError:  # PIL's UnidentifiedImageError among them
            raise ValueError(f"encoded frame bytes ({len(frame)} B) are not an image PIL can read "
                             f"(JPEG or PNG)") from None
        return h, w
    if hasattr(frame, "save") and hasattr(frame, "mode"):
        w, h = frame.size
        return h, w
    a = np.asarray(frame)
    if a.ndim < 2:  # not an image: frame_message says what is wrong with it
        frame_message(frame, 0)
    return int(a.shape[0]), int(a.shape[1])
