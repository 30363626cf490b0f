"""Graceful drain: SIGTERM on a real `xstreamvggt serve` process, and the drain states in process."""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from xstreamvggt.v1 import reconstruction_pb2 as pb, reconstruction_pb2_grpc as pb_grpc
from xstreamvggt_server.launcher import ServerProcess

from server_helpers import (
    CLIENT_OPTIONS,
    TINY,
    Requests,
    collect,
    open_msg,
    pixels_frame,
    running_server,
    seqs_of,
    stub_for,
    tiny_frames,
)

pytestmark = [pytest.mark.timeout(120), pytest.mark.slow]  # real servers on loopback


def _start_server_process() -> ServerProcess:
    return ServerProcess.start(["--model-config", str(TINY / "config.json"), "--weights", str(TINY / "weights.safetensors"),
                                "--device", "cpu", "--metrics-port", "off", "--cache", "full", "--kv-bits", "16",
                                "--drain-grace", "10"], timeout_s=60)


def test_sigterm_finishes_inflight_frames_tells_clients_and_exits():
    server = _start_server_process()
    proc = server.proc
    try:
        channel = grpc.insecure_channel(server.address, options=CLIENT_OPTIONS)
        stub = pb_grpc.ReconstructionStub(channel)
        frames = tiny_frames()
        req = Requests()
        req.put(open_msg(max_frames=6))
        call = stub.Stream(req)
        assert next(call).WhichOneof("kind") == "accepted"
        req.put(pixels_frame(frames[0], 0))
        assert next(call).result.sequence_number == 0
        for i in range(1, 4):
            req.put(pixels_frame(frames[i], i))
        time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        rest, code = collect(call)
        req.close()
        assert code == grpc.StatusCode.UNAVAILABLE
        status = rest[-1].status
        assert status.reason == pb.END_REASON_DRAIN and "shutting down" in status.message
        done = [m.result.sequence_number for m in rest if m.WhichOneof("kind") == "result"]
        dropped = [seq for m in rest if m.WhichOneof("kind") == "dropped" for seq in seqs_of(m)]
        # frames sent before the drain are finished or reported, never lost; order kept
        assert sorted(done + dropped) == [1, 2, 3] and done == sorted(done)
        assert status.frames_processed == 1 + len(done)
        assert server.wait(20) == 0
        channel.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    events = server.events()
    names = [e.get("event") for e in events]
    assert "drain_start" in names and "drain_end" in names and "server_stop" in names
    ends = [e for e in events if e.get("event") == "session_end"]
    assert len(ends) == 1 and ends[0]["reason"] == "drain"
    # no --torch-threads on a CPU device: all cores but one, said in the log
    threads = [e for e in events if e.get("event") == "torch_threads"]
    assert [e["threads"] for e in threads] == [max(1, len(os.sched_getaffinity(0)) - 1)]


def test_drain_turns_health_off_and_refuses_new_sessions(monkeypatch):
    """With a slow model step the drain is observable: NOT_SERVING, new sessions UNAVAILABLE,
    the queued frames of the open session still finish."""
    from xstreamvggt.session import StreamingSession

    original = StreamingSession.step

    def slow_step(self, frame, **kw):
        time.sleep(0.3)
        return original(self, frame, **kw)

    monkeypatch.setattr(StreamingSession, "step", slow_step)
    frames = tiny_frames()
    with running_server(drain_grace_s=10) as srv:
        stub, channel = stub_for(srv)
        health = health_pb2_grpc.HealthStub(channel)
        req = Requests()
        req.put(open_msg(max_frames=6))
        call = stub.Stream(req)
        assert next(call).WhichOneof("kind") == "accepted"
        for i in range(3):
            req.put(pixels_frame(frames[i], i))
        time.sleep(0.1)  # frames queued
        drainer = threading.Thread(target=srv.drain)
        drainer.start()
        time.sleep(0.05)
        check = health.Check(health_pb2.HealthCheckRequest(service="xstreamvggt.v1.Reconstruction"))
        assert check.status == health_pb2.HealthCheckResponse.NOT_SERVING
        with pytest.raises(grpc.RpcError) as e:
            next(stub.Stream(iter([open_msg()])))
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE and "draining" in e.value.details()
        rest, code = collect(call)
        drainer.join(15)
        req.close()
        assert code == grpc.StatusCode.UNAVAILABLE
        assert [m.result.sequence_number for m in rest if m.WhichOneof("kind") == "result"] == [0, 1, 2]
        assert rest[-1].status.reason == pb.END_REASON_DRAIN
        assert srv.metrics.admission_rejections.labels(reason="draining")._value.get() == 1
        assert srv.metrics.sessions_ended.labels(reason="drain")._value.get() == 1
        channel.close()


def _slow_steps(monkeypatch, seconds: float) -> None:
    from xstreamvggt.session import StreamingSession

    original = StreamingSession.step

    def slow_step(self, frame, **kw):
        time.sleep(seconds)
        return original(self, frame, **kw)

    monkeypatch.setattr(StreamingSession, "step", slow_step)


@contextlib.contextmanager
def _drain_when(srv, ready: Callable[[Any], bool]) -> Iterator[None]:
    """Drain the server, from a thread, as soon as `ready(its one session)` holds (polled for up to
    30 s); on exit the thread stops polling and is joined."""
    stop = threading.Event()

    def watch() -> None:
        deadline = time.monotonic() + 30
        while not stop.is_set() and time.monotonic() < deadline:
            sessions = srv.registry.snapshot()
            if sessions and ready(sessions[0]):
                srv.drain()
                return
            time.sleep(0.005)

    drainer = threading.Thread(target=watch)
    drainer.start()
    try:
        yield
    finally:
        stop.set()
        drainer.join(30)


def _input_done(session) -> bool:
    """The session has taken the client's half-close."""
    from xstreamvggt_server.sessions import SessionState

    return session.state is SessionState.INPUT_DONE


def test_a_drain_after_the_client_half_closed_is_a_drain_for_the_sdk(monkeypatch):
    """The SDK's `stream()` half-closes after its last frame; a drain after that still ends the
    session with UNAVAILABLE + END_REASON_DRAIN, and the SDK raises SessionDrained after the
    results it got (complete and in order)."""
    from xstreamvggt_client import CacheRequest, SessionConfig, SessionDrained, XStreamClient

    _slow_steps(monkeypatch, 0.3)
    frames = [f.transpose(1, 2, 0) for f in tiny_frames()]
    with running_server(drain_grace_s=10, max_pending_frames=8) as srv:
        got, sessions = [], []
        with _drain_when(srv, _input_done), XStreamClient(f"127.0.0.1:{srv.port}") as client:
            cfg = SessionConfig(resize="none", cache=CacheRequest(policy="full", kv_bits=16, max_frames=6))
            with pytest.raises(SessionDrained):
                for r in client.stream(frames, cfg, session_out=sessions):
                    got.append(r.sequence_number)
        end = sessions[0].end
        assert end.reason == "drain" and end.code == grpc.StatusCode.UNAVAILABLE.value[0]
        assert got == list(range(len(got))) and end.frames_processed == len(got)
        assert srv.metrics.sessions_ended.labels(reason="drain")._value.get() == 1
        assert srv.metrics.sessions_ended.labels(reason="client_end")._value.get() == 0


def test_stream_cli_exits_nonzero_on_a_drain_and_writes_what_it_received(monkeypatch, tmp_path, capsys):
    import json

    from xstreamvggt.cli import main as cli

    from server_helpers import TINY as tiny

    _slow_steps(monkeypatch, 0.3)
    with running_server(drain_grace_s=10, max_pending_frames=8) as srv:
        out = tmp_path / "out"
        with _drain_when(srv, _input_done):
            rc = cli(["stream", str(tiny / "inputs.npz"), "--server", f"127.0.0.1:{srv.port}", "--out", str(out),
                      "--cache", "full", "--no-progress", "--retries", "1"])
    err = capsys.readouterr().err
    assert rc == 2 and "drained" in err and "partial outputs" in err and "Traceback" not in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] >= 1 and "drained" in summary["error"]
    import numpy as np

    with np.load(out / "results.npz") as z:
        assert len(z["depth"]) == summary["frames"]


def test_a_drain_while_the_asyncio_sdk_still_sends_frames_is_a_drain(monkeypatch):
    """The real server drains after 2 frames while the asyncio SDK's sender is still writing the
    rest: the SDK raises SessionDrained after the results it got, complete and in order. (A write
    in flight as the server ends the call can make grpc.aio hide the drain status, grpc/grpc#36066;
    that state is driven deterministically in test_client_sdk.py.)"""
    import asyncio

    from xstreamvggt_client import CacheRequest, SessionConfig, SessionDrained
    from xstreamvggt_client.aio_client import AsyncXStreamClient

    _slow_steps(monkeypatch, 0.05)
    frames = [f.transpose(1, 2, 0) for f in tiny_frames()] * 50
    with running_server(drain_grace_s=10, max_pending_frames=4) as srv:
        got, sessions = [], []

        async def main():
            async with AsyncXStreamClient(f"127.0.0.1:{srv.port}") as client:
                cfg = SessionConfig(resize="none", cache=CacheRequest(policy="xstream", max_tokens=64, kv_bits=4))
                with pytest.raises(SessionDrained):
                    async for r in client.stream(frames, cfg, session_out=sessions):
                        got.append(r.sequence_number)

        with _drain_when(srv, lambda session: session.counters.processed >= 2):
            asyncio.run(main())
        end = sessions[0].end
        assert end.reason == "drain" and end.code == grpc.StatusCode.UNAVAILABLE.value[0]
        assert 2 <= len(got) < len(frames) and got == list(range(len(got))) and end.frames_processed == len(got)
        assert sessions[0].stats.sent < len(frames)  # the drain came while frames were still being sent
        assert srv.metrics.sessions_ended.labels(reason="drain")._value.get() == 1
