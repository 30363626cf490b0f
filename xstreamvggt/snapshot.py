"""Session snapshots: a stream's whole state as bytes, and back (`StreamingSession.snapshot` /
`StreamingSession.restore`).

A snapshot holds every cache tensor (packed codes, scales, zero points, residuals, dense K/V of
the camera trunk), the counters, the frame size, the cache settings, the compute dtype and the
identity of the model it belongs to. A restored session continues bit-identically: the next
frames give exactly the outputs the original session would have given.

Layout (little endian):

    magic b"XSVSNAP\\0" | u32 format version | u32 header length | header (UTF-8 JSON)
    | payload (`torch.save` of the cache state) | sha256 of everything before it (32 bytes)

The header is readable without torch (`read_header`). Restoring checks the magic, the version,
the checksum, the model identity and (when given) the expected cache settings, each failure a
`SnapshotError` that says which.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import struct
from typing import TYPE_CHECKING, Any

import torch

from .cache.config import CacheConfig

if TYPE_CHECKING:
    from .session import StreamingSession

MAGIC = b"XSVSNAP\0"
FORMAT_VERSION = 1  # bump when a cache class's STATE changes
_PREFIX = struct.Struct("<8sII")
_DIGEST = 32
_CHECKED_TENSORS = 4  # tensors whose first values enter the model identity
_CHECKED_VALUES = 1024


class SnapshotError(ValueError):
    """The bytes are not a snapshot this library can restore onto this model (the message says why)."""


def model_identity(model: Any) -> str:
    """A hash of the model: its config, every weight's name, shape and dtype, and the first values
    of a few weights (two checkpoints of one architecture differ). 16 hex digits."""
    h = hashlib.sha256()
    h.update(json.dumps(dataclasses.asdict(model.cfg), sort_keys=True, default=str).encode())
    state = model.state_dict()
    names = sorted(state)
    for name in names:
        t = state[name]
        h.update(f"{name}:{tuple(t.shape)}:{t.dtype};".encode())
    step = max(1, len(names) // _CHECKED_TENSORS)
    for name in names[::step][:_CHECKED_TENSORS]:
        values = state[name].detach().flatten()[:_CHECKED_VALUES].to("cpu", torch.float64)
        h.update(values.numpy().tobytes())
    return h.hexdigest()[:16]


def _dtype_name(dtype: torch.dtype) -> str:
    return str(dtype).removeprefix("torch.")


def snapshot(session: StreamingSession) -> bytes:
    """The whole state of `session` (between two steps) as bytes."""
    cache = session._live_cache()
    if session.failed is not None:
        raise RuntimeError(f"cannot snapshot a session whose last step failed ({session.failed})")
    header = {
        "model": model_identity(session.model),
        "cache_config": dataclasses.asdict(session.cache_config),
        "dtype": _dtype_name(session.dtype),
        "frame_size": list(session.frame_size) if session.frame_size is not None else None,
        "frames_seen": cache.frames_seen,
        "cache_bytes": cache.nbytes(),
        "torch": torch.__version__,
    }
    buf = io.BytesIO()
    torch.save({"cache": cache.state_dict()}, buf)
    head = json.dumps(header, sort_keys=True).encode()
    body = _PREFIX.pack(MAGIC, FORMAT_VERSION, len(head)) + head + buf.getvalue()
    return body + hashlib.sha256(body).digest()


def read_header(data: bytes) -> dict[str, Any]:
    """The checked header of a snapshot (model identity, cache settings, dtype, frame size,
    frames seen, cache bytes); raises SnapshotError if the bytes are not an intact snapshot."""
    header, _ = _split(data)
    return header


def _split(data: bytes) -> tuple[dict[str, Any], bytes]:
    if len(data) < _PREFIX.size + _DIGEST:
        raise SnapshotError(f"not a session snapshot: {len(data)} bytes is too short")
    magic, version, head_len = _PREFIX.unpack_from(data)
    if magic != MAGIC:
        raise SnapshotError("not a session snapshot (wrong magic bytes)")
    if version != FORMAT_VERSION:
        raise SnapshotError(f"snapshot format version {version}; this library reads version {FORMAT_VERSION}")
    body, digest = data[:-_DIGEST], data[-_DIGEST:]
    if hashlib.sha256(body).digest() != digest:
        raise SnapshotError("snapshot checksum mismatch: the data is truncated or corrupted")
    start = _PREFIX.size
    try:
        header = json.loads(body[start:start + head_len].decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SnapshotError(f"snapshot header is not valid JSON: {e}") from None
    return header, body[start + head_len:]


def restore(model: Any, data: bytes, cache_config: CacheConfig | None = None,
            device: str | torch.device | None = None) -> StreamingSession:
    """A new session on `model` in the state saved in `data`.

    Raises SnapshotError when the data is damaged, of another format version, of another model,
    or (with `cache_config`) of other cache settings."""
    from .session import StreamingSession

    header, payload = _split(data)
    identity = model_identity(model)
    if header["model"] != identity:
        raise SnapshotError(f"the snapshot is of another model (identity {header['model']}); this model is "
                            f"{identity}: restore onto the model (config and weights) that made it")
    try:
        saved = CacheConfig(**header["cache_config"])
    except TypeError as e:
        raise SnapshotError(f"snapshot cache settings do not fit this version: {e}") from None
    if cache_config is not None and cache_config != saved:
        raise SnapshotError(f"the snapshot's cache settings {saved} differ from the expected {cache_config}")
    session = StreamingSession(model, cache_config=saved, device=device, dtype=header["dtype"])
    try:
        state = torch.load(io.BytesIO(payload), map_location="cpu", weights_only=True)
        session._live_cache().load_state_dict(state["cache"])
    except (ValueError, KeyError, RuntimeError) as e:
        session.close()
        raise SnapshotError(f"cannot restore the snapshot's caches: {e}") from None
    fs = header["frame_size"]
    session.frame_size = None if fs is None else (int(fs[0]), int(fs[1]))
    return session
