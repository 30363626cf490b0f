"""Hostile and broken clients against a real loopback server (tiny reference model).

A bounded fuzz run (fixed seed, fixed counts, every call under a deadline): random and truncated
bytes, oversized messages, random SessionOpen field values (enums out of range included),
protocol-order violations, clients that vanish mid-stream, many sessions opened and cancelled
at once. Meanwhile a well-behaved session must get every frame, in order, and afterwards the
ledger, the registry and the gauges must be back at zero.
"""

from __future__ import annotations

import random
import threading
import time

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from xstreamvggt.v1 import reconstruction_pb2 as pb

from server_helpers import (
    Requests,
    collect,
    open_msg,
    pixels_frame,
    running_server,
    server_fixed_bytes,
    stub_for,
    tiny_frames,
)

pytestmark = [pytest.mark.timeout(120), pytest.mark.slow]  # real servers on loopback

STREAM = "/xstreamvggt.v1.Reconstruction/Stream"
DEADLINE_S = 10.0  # any single hostile call must be answered well within this
# Every way a bad call may legitimately end; never UNKNOWN (an unhandled exception in a handler)
# and never a deadline we set ourselves (a hang).
CLEAR_CODES = {grpc.StatusCode.OK, grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.FAILED_PRECONDITION,
               grpc.StatusCode.RESOURCE_EXHAUSTED, grpc.StatusCode.OUT_OF_RANGE, grpc.StatusCode.CANCELLED,
               grpc.StatusCode.UNIMPLEMENTED, grpc.StatusCode.INTERNAL}


def _raw_stream(channel):
    """A Stream call that sends pre-serialised bytes (so the fuzzer can send anything)."""
    return channel.stream_stream(STREAM, request_serializer=lambda b: b,
                                 response_deserializer=pb.ServerMessage.FromString)


def _ends_clearly(call, what: str, started: float) -> grpc.StatusCode:
    _msgs, code = collect(call)
    assert time.monotonic() - started < DEADLINE_S, f"{what}: took too long"
    assert code in CLEAR_CODES, f"{what}: ended with {code}"
    return code


def _random_open(rng: random.Random) -> pb.ClientMessage:
    def u32(small=64):
        return rng.choice([0, 1, rng.randrange(small), rng.randrange(1 << 16), (1 << 32) - 1])

    cache = pb.CacheSettings(policy=rng.randrange(-2, 8), max_tokens=u32(4096), kv_bits=rng.randrange(0, 40),
                             pool_size=u32(), group_size=u32(), max_frames=u32(8),
                             quantize_camera=rng.random() < 0.5)
    return pb.ClientMessage(open=pb.SessionOpen(
        cache=cache, outputs=[rng.randrange(-1, 9) for _ in range(rng.randrange(4))],
        precision=rng.randrange(-1, 5), client_label="x" * rng.choice([0, 5, 129]),
        frame_width=rng.choice([0, 14, 98, 99, 300, (1 << 32) - 1]),
        frame_height=rng.choice([0, 14, 70, 71, (1 << 32) - 1]),
        resize_mode=rng.randrange(-1, 6), target_size=rng.choice([0, 14, 28, 13, 1036, 5000, (1 << 32) - 1]),
        backpressure=rng.randrange(-1, 5), wait_for_admission=rng.random() < 0.2,
        admission_timeout_ms=rng.choice([0, 1, 50])))


def _random_frame(rng: random.Random, seq: int) -> pb.ClientMessage:
    kind = rng.randrange(4)
    if kind == 0:
        f = pb.Frame(sequence_number=seq, encoded=rng.choice([b"", b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff\xe0junk",
                                                              rng.randbytes(rng.randrange(64))]))
    elif kind == 1:
        f = pb.Frame(sequence_number=seq, raw=pb.RawImage(data=rng.randbytes(rng.randrange(0, 30000)),
                                                          width=rng.choice([0, 98, 1 << 20]),
                                                          height=rng.choice([0, 70, 1 << 20])))
    elif kind == 2:
        f = pb.Frame(sequence_number=seq, pixels=pb.Tensor(
            data=rng.randbytes(rng.randrange(0, 4096)), dtype=rng.randrange(-1, 8),
            shape=[rng.choice([-5, 0, 3, 70, 1 << 40]) for _ in range(rng.randrange(5))]))
    else:
        f = pb.Frame(sequence_number=seq)  # no image at all
    return pb.ClientMessage(frame=f)


class GoodSession:
    """A well-behaved session streaming one frame at a time on its own thread, until `stop` is
    set (so it overlaps every hostile phase) or `n` frames are sent."""

    def __init__(self, stub, n: int) -> None:
        self.stub, self.n = stub, n
        self.seqs: list[int] = []
        self.code = None
        self.processed = None
        self.error: BaseException | None = None
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        try:
            frames = tiny_frames()
            req = Requests()
            req.put(open_msg(max_frames=self.n, client_label="good"))
            call = self.stub.Stream(req, timeout=90)
            assert next(call).WhichOneof("kind") == "accepted"
            for i in range(self.n):
                if self.stop.is_set():
                    break
                req.put(pixels_frame(frames[i % len(frames)], i))
                msg = next(call)
                assert msg.WhichOneof("kind") == "result", msg
                self.seqs.append(msg.result.sequence_number)
                time.sleep(0.02)
            req.close()
            rest, self.code = collect(call)
            self.processed = rest[-1].status.frames_processed
        except BaseException as e:  # reported by the test thread
            self.error = e


def _wait_until_idle(server, timeout=10.0):
    deadline = time.monotonic() + timeout
    while len(server.registry) or server.admission.ledger.reserved or server.admission.queue_length:
        assert time.monotonic() < deadline, (
            f"server not idle: {len(server.registry)} sessions, {server.admission.ledger.reserved} bytes reserved")
        time.sleep(0.02)


def _gauge(metric) -> float:
    return metric.collect()[0].samples[0].value


def _budget(model, max_frames: int) -> int:
    from xstreamvggt_server.sizing import session_reservation

    from server_helpers import FULL16

    return session_reservation(model.cfg, FULL16, (70, 98), 4, max_frames).total_bytes


class LedgerWatch:
    """Samples the ledger while the test runs: reserved never above capacity, the session limit
    never exceeded, and the gauges agree with the ledger."""

    def __init__(self, srv) -> None:
        self.srv, self.violations, self.samples = srv, [], 0
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        ledger, adm = self.srv.admission.ledger, self.srv.admission
        while not self._stop.wait(0.005):
            reserved, held = ledger.reserved, len(ledger)
            if reserved > ledger.capacity or held > adm.session_limit:
                self.violations.append((reserved, held))
            self.samples += 1

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(5)


def test_hostile_clients_never_harm_a_parallel_session(model):
    rng = random.Random(1234)
    # room for the good session and about two small ones, so memory refusals and waiters happen too
    room = _budget(model, 500) + 2 * _budget(model, 3) + _budget(model, 3) // 2
    capacity = server_fixed_bytes(model, max_frame_pixels=200 * 200) + room  # + weights, batch workspace, decode pool
    with running_server(model, max_frame_pixels=200 * 200, max_message_bytes=256 << 10, max_sessions=8,
                        admission_queue_size=4, idle_timeout_s=5.0, capacity_bytes=capacity,
                        max_session_bytes=room) as srv:
        watch = LedgerWatch(srv)
        stub, channel = stub_for(srv)
        raw = _raw_stream(channel)
        good = GoodSession(stub, n=500)  # <= --max-full-frames
        good.thread.start()
        time.sleep(0.2)
        valid_open = open_msg(max_frames=3).SerializeToString()
        valid_frame = pixels_frame(tiny_frames()[0], 0).SerializeToString()

        # 1. random and truncated bytes as the first (or a later) message
        for i in range(25):
            t0 = time.monotonic()
            junk = rng.randbytes(rng.randrange(1, 200))
            cut = valid_frame[:rng.randrange(1, len(valid_frame))]
            msgs = [junk] if i % 3 == 0 else [valid_open, cut] if i % 3 == 1 else [valid_open, junk]
            _ends_clearly(raw(iter(msgs), timeout=DEADLINE_S), f"bytes #{i}", t0)

        # 2. a message above --max-message-bytes, as the open and as a frame
        for msgs in ([b"\n" + b"\xff" * (300 << 10)], [valid_open, b"\x12" + b"\x00" * (300 << 10)]):
            t0 = time.monotonic()
            assert _ends_clearly(raw(iter(msgs), timeout=DEADLINE_S), "oversized", t0) in (
                grpc.StatusCode.RESOURCE_EXHAUSTED, grpc.StatusCode.INTERNAL, grpc.StatusCode.CANCELLED)

        # 3. random SessionOpen values, each followed by random frames (accepted ones get bad frames)
        for i in range(40):
            t0 = time.monotonic()
            msgs = [_random_open(rng)] + [_random_frame(rng, s) for s in range(rng.randrange(3))]
            _ends_clearly(stub.Stream(iter(msgs), timeout=DEADLINE_S), f"random open #{i}: {msgs[0]}", t0)

        # 4. protocol order: frames before open, double open, close twice, sequence going backwards
        close = pb.ClientMessage(close=pb.SessionClose())
        frames = tiny_frames()
        orders = {
            "frame first": ([pixels_frame(frames[0], 0)], grpc.StatusCode.FAILED_PRECONDITION),
            "double open": ([open_msg(), open_msg()], grpc.StatusCode.FAILED_PRECONDITION),
            "close twice": ([open_msg(), close, close], grpc.StatusCode.OK),
            "close first": ([close], grpc.StatusCode.FAILED_PRECONDITION),
            "empty message first": ([pb.ClientMessage()], grpc.StatusCode.FAILED_PRECONDITION),
            "nothing at all": ([], grpc.StatusCode.INVALID_ARGUMENT),
            "sequence backwards": ([open_msg(), pixels_frame(frames[0], 5), pixels_frame(frames[1], 4)],
                                   grpc.StatusCode.INVALID_ARGUMENT),
            "sequence repeated": ([open_msg(), pixels_frame(frames[0], 0), pixels_frame(frames[1], 0)],
                                  grpc.StatusCode.INVALID_ARGUMENT),
        }
        for name, (msgs, want) in orders.items():
            t0 = time.monotonic()
            assert _ends_clearly(stub.Stream(iter(msgs), timeout=DEADLINE_S), name, t0) == want, name

        # 5. clients that vanish: cancel right after a frame, and a channel closed mid-stream
        for i in range(6):
            req = Requests()
            req.put(open_msg(max_frames=3))
            call = stub.Stream(req, timeout=DEADLINE_S)
            assert next(call).WhichOneof("kind") == "accepted"
            req.put(pixels_frame(frames[i % 6], 0))
            if i % 2:
                time.sleep(0.01)
            call.cancel()
        side_stub, side_channel = stub_for(srv)
        req = Requests()
        req.put(open_msg(max_frames=3))
        call = side_stub.Stream(req, timeout=DEADLINE_S)
        assert next(call).WhichOneof("kind") == "accepted"
        req.put(pixels_frame(frames[0], 0))
        side_channel.close()  # the connection goes away with a frame in flight

        # 6. many sessions opened and cancelled at once (some waiting for admission)
        calls = []
        for i in range(24):
            req = Requests()
            req.put(open_msg(max_frames=3, wait_for_admission=i % 2 == 0, admission_timeout_ms=2000))
            calls.append(stub.Stream(req, timeout=DEADLINE_S))
        time.sleep(0.1)
        for c in calls:
            c.cancel()

        assert good.thread.is_alive(), "the well-behaved session ended before the hostile clients did"
        good.stop.set()
        good.thread.join(60)
        assert not good.thread.is_alive(), "the well-behaved session hung"
        assert good.error is None, repr(good.error)
        assert len(good.seqs) >= 2 and good.seqs == list(range(len(good.seqs)))  # it ran throughout (alive above)
        assert good.code == grpc.StatusCode.OK and good.processed == len(good.seqs)

        _wait_until_idle(srv)
        watch.stop()
        assert watch.samples > 100 and not watch.violations, watch.violations[:5]
        assert srv.metrics.admission_rejections.labels(reason="memory")._value.get() > 0
        m = srv.metrics
        assert _gauge(m.cache_reserved_bytes) == 0 and _gauge(m.sessions_active) == 0
        assert _gauge(m.pending_frames) == 0 and _gauge(m.cache_in_use_bytes) == 0
        assert srv.worker.alive
        health = health_pb2_grpc.HealthStub(channel)
        assert health.Check(health_pb2.HealthCheckRequest(), timeout=5).status == \
            health_pb2.HealthCheckResponse.SERVING
        channel.close()


def _outcomes_waiting(session) -> int:
    from xstreamvggt_server.sessions import Outcome

    return sum(isinstance(item, Outcome) for item in session.outbox.snapshot())


def test_a_client_that_never_reads_results_holds_bounded_memory(model):
    """Results the client does not read back up into its frame queue (WAIT: flow control; the
    worker stops running its frames), not into an unbounded pile of encoded arrays."""
    frames = tiny_frames()
    n = 40
    with running_server(model, max_pending_frames=2) as srv:
        stub, channel = stub_for(srv)
        req = Requests()
        req.put(open_msg(max_frames=n))
        call = stub.Stream(req, timeout=60)
        assert next(call).WhichOneof("kind") == "accepted"
        for i in range(n):
            req.put(pixels_frame(frames[i % 6], i))
        (session,) = srv.registry.snapshot()
        peak, t_end = 0, time.monotonic() + 6
        while time.monotonic() < t_end:  # the worker would run every frame in ~2 s if unbounded
            peak = max(peak, _outcomes_waiting(session))
            time.sleep(0.01)
        assert peak <= srv.cfg.max_pending_frames, f"{peak} unread results held by the server"
        # reading resumes: every frame still arrives, in order
        req.close()
        rest, code = collect(call)
        assert code == grpc.StatusCode.OK
        assert [m.result.sequence_number for m in rest if m.WhichOneof("kind") == "result"] == list(range(n))
        _wait_until_idle(srv)
        channel.close()


def test_a_stream_that_never_sends_its_open_is_ended_by_the_open_timeout(model):
    """A silent stream would otherwise hold a handler thread (and a gRPC concurrency slot, which
    health checks share) forever. The open deadline is its own setting, not --idle-timeout."""
    with running_server(model, open_timeout_s=0.5, idle_timeout_s=60.0) as srv:
        stub, channel = stub_for(srv)
        req = Requests()  # never fed
        t0 = time.monotonic()
        with pytest.raises(grpc.RpcError) as e:
            next(stub.Stream(req, timeout=10))
        assert time.monotonic() - t0 < 5
        assert e.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED and "SessionOpen" in e.value.details()
        assert srv.metrics.admission_rejections.labels(reason="invalid")._value.get() == 0
        deadline = time.monotonic() + 5  # the helper that waited for the open is gone too
        while any(t.name == "xsv-open-reader" for t in threading.enumerate()):
            assert time.monotonic() < deadline, "open reader thread leaked"
            time.sleep(0.02)
        req.close()
        channel.close()


def test_streams_that_have_not_opened_are_capped_and_refused_with_retry_info(model):
    """Silent streams beyond --max-unopened-streams are refused at once (RESOURCE_EXHAUSTED +
    RetryInfo + a message) instead of each holding a handler thread; a real session still opens."""
    from xstreamvggt.v1.status_details import retry_after_seconds

    with running_server(model, open_timeout_s=3.0, max_unopened_streams=2, retry_after_s=0.25) as srv:
        stub, channel = stub_for(srv)
        silent = [Requests() for _ in range(2)]
        calls = [stub.Stream(req, timeout=10) for req in silent]
        deadline = time.monotonic() + 5
        while srv.service._unopened < 2:  # both reached the open step and wait for their open
            assert time.monotonic() < deadline
            time.sleep(0.01)
        third = Requests()
        with pytest.raises(grpc.RpcError) as e:
            next(stub.Stream(third, timeout=10))
        third.close()
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "SessionOpen" in e.value.details()
        assert retry_after_seconds(e.value) == pytest.approx(0.25)
        assert srv.metrics.admission_rejections.labels(reason="unopened")._value.get() == 1
        for req in silent:  # the two silent streams open now and are served
            req.put(open_msg(max_frames=1))
            req.put(pixels_frame(tiny_frames()[0], 0))
            req.close()
        for call in calls:
            msgs, code = collect(call)
            assert code == grpc.StatusCode.OK and [m.WhichOneof("kind") for m in msgs] == ["accepted", "result", "status"]
        channel.close()


def test_a_client_that_stops_reading_and_sending_is_reaped_by_the_idle_timeout(model):
    """Its frames stay queued behind its unread results, yet it makes no progress: after
    --idle-timeout it ends (IDLE_TIMEOUT) and its reservation goes back to the pool."""
    frames = tiny_frames()
    with running_server(model, max_pending_frames=1, idle_timeout_s=0.5) as srv:
        stub, channel = stub_for(srv)
        req = Requests()
        req.put(open_msg(max_frames=40))
        call = stub.Stream(req, timeout=30)
        assert next(call).WhichOneof("kind") == "accepted"
        for i in range(40):
            req.put(pixels_frame(frames[i % 6], i))
        time.sleep(0.3)
        (session,) = srv.registry.snapshot()
        deadline = time.monotonic() + 10
        while srv.admission.ledger.reserved:
            assert time.monotonic() < deadline, "a stalled client kept its reservation"
            time.sleep(0.05)
        assert srv.metrics.sessions_ended.labels(reason="idle_timeout")._value.get() == 1
        assert session.counters.processed < 40  # it really was stalled, not finished and then idle
        msgs, code = collect(call)  # reading again: what was done, then the idle status
        assert code == grpc.StatusCode.DEADLINE_EXCEEDED and msgs[-1].status.reason == pb.END_REASON_IDLE_TIMEOUT
        seqs = [m.result.sequence_number for m in msgs if m.WhichOneof("kind") == "result"]
        assert seqs == list(range(len(seqs)))
        req.close()
        channel.close()


def test_a_result_that_cannot_be_encoded_ends_the_session_with_internal(model, monkeypatch):
    """A bug on the way out (encoding) is a clear INTERNAL status with the session freed, not
    gRPC's UNKNOWN 'Exception iterating responses'."""
    from xstreamvggt_server import service

    real = service.result_message

    def flaky(spec, outcome):
        if outcome.frame.sequence_number == 1:
            raise ValueError("cannot encode")
        return real(spec, outcome)

    monkeypatch.setattr(service, "result_message", flaky)
    frames = tiny_frames()
    with running_server(model) as srv:
        stub, channel = stub_for(srv)
        msgs = [open_msg(max_frames=3)] + [pixels_frame(frames[i], i) for i in range(3)]
        out, code = collect(stub.Stream(iter(msgs), timeout=30))
        assert code == grpc.StatusCode.INTERNAL
        assert out[-1].status.reason == pb.END_REASON_ERROR and "cannot encode" in out[-1].status.message
        assert [m.result.sequence_number for m in out if m.WhichOneof("kind") == "result"] == [0]
        _wait_until_idle(srv)
        assert srv.metrics.sessions_ended.labels(reason="error")._value.get() == 1
        channel.close()
