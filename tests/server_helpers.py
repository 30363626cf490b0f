"""Helpers for the server integration tests: start a real server on loopback, stream frames."""

from __future__ import annotations

import contextlib
import queue
from pathlib import Path

import grpc
import numpy as np

from xstreamvggt.cache.config import CacheConfig
from xstreamvggt.v1 import reconstruction_pb2 as pb, reconstruction_pb2_grpc as pb_grpc

TINY = Path(__file__).resolve().parents[1].parent / "shared" / "reference" / "tiny"
FULL16 = CacheConfig(policy="full", kv_bits=16)
CLIENT_OPTIONS = [("grpc.max_receive_message_length", 64 << 20), ("grpc.max_send_message_length", 64 << 20)]


def tiny_frames() -> np.ndarray:
    """The reference stream: [6, 3, 70, 98] float32 in [0, 1]."""
    return np.load(TINY / "inputs.npz")["images"]


def server_config(**overrides):
    from xstreamvggt_server.config import ModelSource, ServerConfig

    base = dict(model=ModelSource(model_config=TINY / "config.json", weights=TINY / "weights.safetensors"),
                device="cpu", host="127.0.0.1", port=0, metrics_host="127.0.0.1", metrics_port=0,
                default_cache=FULL16, idle_timeout_s=30.0, drain_grace_s=5.0)
    base.update(overrides)
    return ServerConfig(**base)


@contextlib.contextmanager
def running_server(model=None, **overrides):
    from xstreamvggt_server.main import XsvServer

    server = XsvServer(server_config(**overrides), model=model).start()
    try:
        yield server
    finally:
        server.stop(0.2)


def stub_for(server, **channel_kw):
    channel = grpc.insecure_channel(f"127.0.0.1:{server.port}", options=CLIENT_OPTIONS)
    return pb_grpc.ReconstructionStub(channel), channel


def open_msg(width=98, height=70, max_frames=6, **kw) -> pb.ClientMessage:
    cache = kw.pop("cache", pb.CacheSettings(policy=pb.CACHE_POLICY_FULL, kv_bits=16, max_frames=max_frames))
    return pb.ClientMessage(open=pb.SessionOpen(frame_width=width, frame_height=height,
                                                resize_mode=kw.pop("resize_mode", pb.RESIZE_MODE_NONE),
                                                cache=cache, **kw))


def pixels_frame(chw: np.ndarray, seq: int) -> pb.ClientMessage:
    """A float frame `[3, H, W]` sent losslessly as `pixels`."""
    hwc = np.ascontiguousarray(chw.transpose(1, 2, 0), dtype="<f4")
    return pb.ClientMessage(frame=pb.Frame(sequence_number=seq, client_timestamp_us=1000 * seq, pixels=pb.Tensor(
        data=hwc.tobytes(), shape=list(hwc.shape), dtype=pb.DTYPE_FLOAT32)))


class Requests:
    """A request iterator the test feeds by hand (`put`, `close`)."""

    _END = object()

    def __init__(self) -> None:
        self._q: queue.Queue = queue.Queue()

    def put(self, msg) -> None:
        self._q.put(msg)

    def close(self) -> None:
        self._q.put(self._END)

    def __iter__(self):
        return self

    def __next__(self):
        item = self._q.get()
        if item is self._END:
            raise StopIteration
        return item


def seqs_of(m: pb.ServerMessage) -> list[int]:
    """The sequence numbers a result or drop notice stands for (a coalesced notice covers a run of
    consecutive frames [first_sequence_number, sequence_number]; the tests send consecutive numbers)."""
    if m.WhichOneof("kind") == "result":
        return [m.result.sequence_number]
    d = m.dropped
    first = d.first_sequence_number if d.count > 1 else d.sequence_number
    return list(range(first, d.sequence_number + 1))


def collect(call):
    """All messages of a finished stream, and its final gRPC code."""
    msgs = []
    try:
        for m in call:
            msgs.append(m)
        code = grpc.StatusCode.OK
    except grpc.RpcError as e:
        code = e.code()
    return msgs, code


def kinds(msgs):
    return [m.WhichOneof("kind") for m in msgs]


def array(tensor: pb.Tensor) -> np.ndarray:
    from xstreamvggt.wire import decode_tensor

    return decode_tensor(tensor)


def server_fixed_bytes(model, **overrides) -> int:
    """What a CPU server on `model` with these config overrides places before any session: the
    weights + the (estimated) batch workspace + the decode pool. `capacity_bytes = this + room for sessions`."""
    from xstreamvggt_server.decode import decode_reservation
    from xstreamvggt_server.main import weights_bytes
    from xstreamvggt_server.sizing import estimate_batch_workspace

    cfg = server_config(**overrides)
    return (weights_bytes(model) + estimate_batch_workspace(model.cfg, cfg).total_bytes
            + decode_reservation(cfg).total_bytes)
