"""The wire vocabulary shared by the server and the client SDK (torch-free).

One owner for each mapping between Python values and the `xstreamvggt.v1` messages:

- the tensor codec: numpy arrays <-> `Tensor` (little-endian, C order) and its dtype table;
- every enum <-> name table (`POLICIES`, `PRECISIONS`, `RESIZE_MODES`, `BACKPRESSURE`, `OUTPUTS`,
  `END_REASONS`, `DROP_REASONS`), with names derived from the proto (`CACHE_POLICY_XSTREAM` ->
  "xstream"), so a new enum value needs no edit here;
- the cache settings: `CacheConfig` <-> `CacheSettings` (server) and `CacheRequest` -> `CacheSettings`
  (client). Fields are converted by name (`CACHE_FIELDS`, the settings `CacheConfig` and the proto
  share), so a new cache setting is one proto field plus the matching `CacheConfig` and
  `CacheRequest` fields; tests/test_proto.py checks that the three agree.

Imports numpy, the generated stubs and `xstreamvggt_client.cache_config` only: never torch. It ships
in the client distribution; the server imports it as `xstreamvggt.wire` (a re-export).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Generic, TypeVar, cast

import numpy as np

from xstreamvggt_client.cache_config import CacheConfig, is_integer
from xstreamvggt_client.v1 import reconstruction_pb2 as pb

# ---------------------------------------------------------------- enum tables

E = TypeVar("E", bound=int)  # a generated enum type (pb.CachePolicy, ...): an int subclass for type checkers


class EnumTable(Generic[E]):
    """Names <-> values of one proto enum, UNSPECIFIED (0) excluded: `CACHE_POLICY_FULL` -> "full"."""

    def __init__(self, enum: type[E], prefix: str, what: str) -> None:
        self.enum = enum
        self.what = what
        self._value: dict[str, E] = {name.removeprefix(prefix).lower(): cast(E, value)
                                     for name, value in enum.items() if value != 0}  # type: ignore[attr-defined]
        self._name: dict[int, str] = {v: k for k, v in self._value.items()}

    @property
    def names(self) -> tuple[str, ...]:
        """Every name, in proto order."""
        return tuple(self._value)

    @property
    def values(self) -> tuple[E, ...]:
        return tuple(self._value.values())

    def known(self, value: int) -> bool:
        """True for a value of the enum, UNSPECIFIED included (a newer peer may send others)."""
        return value in self.enum.values()  # type: ignore[attr-defined]

    def name(self, value: int, default: str | None = None) -> str:
        """The name of `value`; `default` for UNSPECIFIED. Raises ValueError for an unknown value,
        and for UNSPECIFIED without a default."""
        if value == 0 and default is not None:
            return default
        if value not in self._name:
            raise ValueError(f"unknown {self.what} value {value}")
        return self._name[value]

    def label(self, value: int) -> str:
        """The name of a set value (metric labels, logs); "unspecified" for 0, the number if unknown."""
        return self._name.get(value, "unspecified" if value == 0 else str(value))

    def value(self, name: str | None) -> E:
        """The enum value of `name` (None -> UNSPECIFIED, the peer's default); ValueError naming the choices."""
        if name is None:
            return cast(E, 0)
        if name not in self._value:
            raise ValueError(f"unknown {self.what} {name!r}; choose one of {', '.join(self._value)}")
        return self._value[name]


POLICIES = EnumTable(pb.CachePolicy, "CACHE_POLICY_", "cache policy")
PRECISIONS = EnumTable(pb.Precision, "PRECISION_", "precision")
RESIZE_MODES = EnumTable(pb.ResizeMode, "RESIZE_MODE_", "resize mode")
BACKPRESSURE = EnumTable(pb.BackpressurePolicy, "BACKPRESSURE_POLICY_", "backpressure policy")
OUTPUTS = EnumTable(pb.Output, "OUTPUT_", "output")
END_REASONS = EnumTable(pb.EndReason, "END_REASON_", "end reason")
DROP_REASONS = EnumTable(pb.DropReason, "DROP_REASON_", "drop reason")
DTYPE_NAMES = EnumTable(pb.DType, "DTYPE_", "tensor dtype")


# ---------------------------------------------------------------- tensors

DTYPES: dict[int, np.dtype[Any]] = {
    pb.DTYPE_FLOAT16: np.dtype("<f2"),
    pb.DTYPE_FLOAT32: np.dtype("<f4"),
    pb.DTYPE_FLOAT64: np.dtype("<f8"),
    pb.DTYPE_UINT8: np.dtype("u1"),
    pb.DTYPE_INT32: np.dtype("<i4"),
}


def encode_tensor(array: Any, dtype: pb.DType = pb.DTYPE_FLOAT32) -> pb.Tensor:
    """numpy array (or anything `np.asarray` takes) -> `Tensor` of the wire dtype `dtype`."""
    data = np.ascontiguousarray(array, dtype=DTYPES[dtype])
    return pb.Tensor(data=data.tobytes(), shape=list(data.shape), dtype=dtype)


def fill_tensor(tensor: pb.Tensor, array: Any, dtype: pb.DType = pb.DTYPE_FLOAT32) -> None:
    """Encode `array` into the (sub-message) `tensor` in place."""
    tensor.CopyFrom(encode_tensor(array, dtype))


def decode_tensor(tensor: pb.Tensor) -> np.ndarray:
    """`Tensor` -> numpy array in its wire dtype (a read-only view of the bytes).

    Raises ValueError when the dtype is unknown or the bytes do not match the shape."""
    if tensor.dtype not in DTYPES:
        raise ValueError(f"unknown tensor dtype {tensor.dtype}")
    dt = DTYPES[tensor.dtype]
    shape = tuple(int(s) for s in tensor.shape)
    expected = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
    if len(tensor.data) != expected:
        raise ValueError(f"tensor has {len(tensor.data)} bytes, shape {list(shape)} needs {expected}")
    return np.frombuffer(tensor.data, dtype=dt).reshape(shape)


def decode_optional_tensor(tensor: pb.Tensor) -> np.ndarray | None:
    """`decode_tensor`, or None for an unset tensor (an output the client did not ask for)."""
    if not tensor.shape and not tensor.data:
        return None
    return decode_tensor(tensor)


# ---------------------------------------------------------------- cache settings

# CacheConfig fields that travel in `CacheSettings` under the same name (the policy, an enum, aside).
CACHE_FIELDS: tuple[str, ...] = tuple(
    f.name for f in fields(CacheConfig) if f.name != "policy" and f.name in pb.CacheSettings.DESCRIPTOR.fields_by_name)


@dataclass(frozen=True)
class CacheRequest:
    """The cache settings a client asks for; None (or 0 for max_frames) leaves a field to the server.

    The same fields, names and meanings as `xstreamvggt.cache.config.CacheConfig` (see there),
    plus `max_frames`: frames the session will send (required by the `full` policy; 0 = unlimited).
    """

    policy: str | None = None  # full | xstream | sliding | random
    max_tokens: int | None = None
    pool_size: int | None = None
    kv_bits: int | None = None
    group_size: int | None = None
    quantize_camera: bool | None = None
    max_frames: int = 0

    def to_proto(self) -> pb.CacheSettings:
        """The `CacheSettings` message (checks names and signs; the server checks the rest)."""
        msg = pb.CacheSettings(policy=POLICIES.value(self.policy), max_frames=self._count("max_frames"))
        for name in CACHE_FIELDS:
            value = getattr(self, name)
            if value is not None:
                setattr(msg, name, value if isinstance(value, bool) else self._count(name))
        return msg

    def _count(self, name: str) -> int:
        raw = getattr(self, name)
        if raw is not None and not is_integer(raw):
            raise ValueError(f"cache {name} must be an integer, got {raw!r}")  # int(4.9) would send 4
        value = int(raw or 0)
        if value < 0:
            raise ValueError(f"cache {name} must be >= 0, got {value}")
        return value


def cache_config_from_proto(msg: pb.CacheSettings, defaults: CacheConfig) -> CacheConfig:
    """The `CacheConfig` a `CacheSettings` asks for, unset fields (0, false, UNSPECIFIED) from
    `defaults`. Raises ValueError for an unknown policy or invalid settings (CacheConfig's checks)."""
    given = {name: getattr(msg, name) for name in CACHE_FIELDS}
    values = {name: value or getattr(defaults, name) for name, value in given.items()}
    policy = POLICIES.name(msg.policy, default=defaults.policy)
    return CacheConfig(**{**_config_values(defaults), **values, "policy": policy})


def cache_settings_message(cache: CacheConfig, max_frames: int = 0) -> pb.CacheSettings:
    """`CacheConfig` (the settings a session got) -> `CacheSettings`."""
    msg = pb.CacheSettings(policy=POLICIES.value(cache.policy), max_frames=max_frames)
    for name in CACHE_FIELDS:
        setattr(msg, name, getattr(cache, name))
    return msg


def cache_request_from_config(cache: CacheConfig, max_frames: int = 0) -> CacheRequest:
    """A `CacheRequest` asking for exactly `cache`."""
    return CacheRequest(policy=cache.policy, max_frames=max_frames, **{n: getattr(cache, n) for n in CACHE_FIELDS})


def _config_values(cache: CacheConfig) -> dict[str, Any]:
    return {f.name: getattr(cache, f.name) for f in fields(cache)}
