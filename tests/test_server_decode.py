"""Decode inside the limits (issue 12, item 5): frames above the session's size are refused from
their header before any decode, the decode pool bounds how many frames decode at once (and its
worst case is reserved in the capacity), and a slow decode is never taken for client idleness."""

from __future__ import annotations

import io
import struct
import threading
import time
import zlib

import grpc
import numpy as np
import pytest

from xstreamvggt.v1 import reconstruction_pb2 as pb

from server_helpers import (
    Requests,
    collect,
    kinds,
    open_msg,
    running_server,
    server_config,
    server_fixed_bytes,
    stub_for,
)

pytestmark = pytest.mark.timeout(120)


def png_header_only(width: int, height: int) -> bytes:
    """A PNG whose header says `width` x `height` RGB8 but whose pixel data is a few bytes: decoding
    it would fail as corrupt (or cost seconds and hundreds of MB for a real one); only a check of
    the header refuses it for its size."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 16))
            + chunk(b"IEND", b""))


def png_bytes(rgb: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="PNG")
    return buf.getvalue()


def encoded_frame(data: bytes, seq: int) -> pb.ClientMessage:
    return pb.ClientMessage(frame=pb.Frame(sequence_number=seq, encoded=data))


# ---- units ----
def test_check_frame_reads_the_size_from_the_header_only():
    from xstreamvggt_server import codec

    big = pb.Frame(sequence_number=3, encoded=png_header_only(4096, 4096))
    with pytest.raises(codec.FrameError) as e:
        codec.check_frame(big, 98, 70, 4096 * 4096)
    assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT and "4096x4096" in e.value.message
    with pytest.raises(codec.FrameError) as e:  # above the server's limit, even when the session declared it
        codec.check_frame(big, 4096, 4096, 1024 * 1024)
    assert "above the server's limit" in e.value.message
    checked = codec.check_frame(big, 4096, 4096, 4096 * 4096)  # the right size: only decoding finds it corrupt
    assert (checked.width, checked.height) == (4096, 4096)
    with pytest.raises(codec.FrameError, match="corrupt PNG"):
        checked.decode()


def test_decompression_bombs_are_refused_from_the_header(monkeypatch):
    from PIL import Image

    from xstreamvggt_server import codec

    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 1000)  # Pillow's bomb limit below the server's
    frame = pb.Frame(sequence_number=0, encoded=png_header_only(40, 40))
    with pytest.raises(codec.FrameError, match="corrupt PNG") as e:
        codec.check_frame(frame, 40, 40, 4096 * 4096)
    assert "decompression bomb" in e.value.message.lower()


def test_decode_pool_bounds_concurrency_and_gives_up_for_ended_sessions():
    from xstreamvggt_server.decode import DecodePool, DecodeReservation

    pool = DecodePool(DecodeReservation(slots=2, slot_bytes=10))
    assert pool.reservation.total_bytes == 20
    release = threading.Event()
    inside: list[int] = []
    lock = threading.Lock()
    now = [0]

    def job() -> int:
        with lock:
            now[0] += 1
            inside.append(now[0])
        release.wait(10)
        with lock:
            now[0] -= 1
        return 7

    threads = [threading.Thread(target=pool.run, args=(job,)) for _ in range(5)]
    for t in threads:
        t.start()
    deadline = time.monotonic() + 10
    while pool.stats.in_use < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.2)  # the other three are blocked on the pool, not running
    assert pool.stats.in_use == 2 and pool.stats.started == 2
    assert pool.run(job, given_up=lambda: True) is None  # a reader whose session ended gives up waiting
    release.set()
    for t in threads:
        t.join(10)
    stats = pool.stats
    assert max(inside) == 2 and stats.high_water == 2 and stats.started == stats.finished == 5
    assert pool.run(lambda: 7) == 7


def test_decode_pool_is_reserved_in_the_capacity(model):
    """On CPU the pool's worst case comes off the device memory, like the batch workspace."""
    from xstreamvggt_server.decode import DECODE_BYTES_PER_PIXEL
    from xstreamvggt_server.main import XsvServer, weights_bytes

    kw = dict(decode_threads=3, max_frame_pixels=1000 * 1000)
    total = server_fixed_bytes(model, **kw) + (1 << 30)
    srv = XsvServer(server_config(capacity_bytes=total, **kw), model=model)
    assert srv.decode_bytes == 3 * DECODE_BYTES_PER_PIXEL * 1000 * 1000
    assert srv.capacity == total - weights_bytes(model) - srv.workspace.total_bytes - srv.decode_bytes
    assert srv.capacity == 1 << 30
    with pytest.raises(ValueError, match="decode pool"):
        XsvServer(server_config(capacity_bytes=total - (1 << 30), **kw), model=model)


# ---- through a real server ----
def test_oversized_header_is_refused_before_any_decode(model):
    with running_server(model) as srv:
        stub, channel = stub_for(srv)
        req = Requests()
        req.put(open_msg(width=98, height=70, max_frames=4))
        req.put(encoded_frame(png_header_only(4096, 4096), 0))  # declared 98x70; the header says 4096x4096
        call = stub.Stream(req, timeout=30)
        msgs, code = collect(call)
        req.close()
        channel.close()
        assert code == grpc.StatusCode.INVALID_ARGUMENT
        assert "4096x4096" in call.details() and "98x70" in call.details()
        assert kinds(msgs) == ["accepted", "status"]
        assert srv.decode_pool.stats.started == 0  # refused from the header: nothing entered the pool


def test_concurrent_big_decodes_never_exceed_the_pool(model, monkeypatch):
    """Six sessions send frames at once; the costly step (made slow here) never runs more than
    `decode_threads` times at once, and every frame still gets its result in order."""
    from xstreamvggt_server import codec

    real = codec.to_model_input
    lock = threading.Lock()
    now, most = [0], [0]

    def slow_to_model_input(rgb, mode, target):
        with lock:
            now[0] += 1
            most[0] = max(most[0], now[0])
        try:
            time.sleep(0.15)  # a big frame's decode, without burning the shared CPU
            return real(rgb, mode, target)
        finally:
            with lock:
                now[0] -= 1

    monkeypatch.setattr(codec, "to_model_input", slow_to_model_input)
    sessions, frames = 6, 3
    rgb = (np.arange(70 * 98 * 3) % 251).astype(np.uint8).reshape(70, 98, 3)
    data = png_bytes(rgb)
    with running_server(model, decode_threads=2, max_sessions=sessions) as srv:
        stub, channel = stub_for(srv)
        results: dict[int, tuple[list, grpc.StatusCode]] = {}

        def one(i: int) -> None:
            msgs = [open_msg(width=98, height=70, max_frames=frames)]
            msgs += [encoded_frame(data, s) for s in range(frames)]
            msgs.append(pb.ClientMessage(close=pb.SessionClose()))
            results[i] = collect(stub.Stream(iter(msgs), timeout=90))

        threads = [threading.Thread(target=one, args=(i,)) for i in range(sessions)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(100)
        channel.close()
        stats = srv.decode_pool.stats
    assert most[0] <= 2 and stats.high_water <= 2
    assert most[0] == 2  # the six sessions did overlap: the bound, not a lack of load, kept it at 2
    assert stats.started == stats.finished == sessions * frames
    for msgs, code in results.values():
        assert code == grpc.StatusCode.OK
        assert [m.result.sequence_number for m in msgs if m.WhichOneof("kind") == "result"] == list(range(frames))


@pytest.mark.slow
def test_slow_decode_is_not_client_idleness(model, monkeypatch):
    """A frame whose decode outlasts --idle-timeout several times over: the session is not ended
    as idle (decoding is the server's time), the frame gets its result and the close is clean."""
    from xstreamvggt_server import codec

    real = codec.to_model_input

    def slow_to_model_input(rgb, mode, target):
        time.sleep(1.6)  # 4x the idle timeout; the reaper looks every 0.1 s
        return real(rgb, mode, target)

    monkeypatch.setattr(codec, "to_model_input", slow_to_model_input)
    rgb = np.full((70, 98, 3), 128, np.uint8)
    with running_server(model, idle_timeout_s=0.4) as srv:
        stub, channel = stub_for(srv)
        req = Requests()
        req.put(open_msg(width=98, height=70, max_frames=2))
        req.put(encoded_frame(png_bytes(rgb), 0))
        call = stub.Stream(req, timeout=60)
        msgs = []
        for m in call:
            msgs.append(m)
            if m.WhichOneof("kind") == "result":
                req.put(pb.ClientMessage(close=pb.SessionClose()))
        req.close()
        channel.close()
        assert kinds(msgs) == ["accepted", "result", "status"]
        assert msgs[-1].status.reason == pb.END_REASON_CLIENT_END, msgs[-1].status.message
        assert call.code() == grpc.StatusCode.OK
