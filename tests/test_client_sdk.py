"""The client SDK against an in-process fake server that follows the protocol: results in order,
lossless float frames, refusals with RetryInfo, drains, auth, deadlines, big messages, asyncio."""

from __future__ import annotations

import asyncio
import threading
import time
from concurrent import futures

import grpc
import numpy as np
import pytest
from google.protobuf import any_pb2, duration_pb2
from google.rpc import error_details_pb2, status_pb2

from xstreamvggt.v1 import reconstruction_pb2 as pb, reconstruction_pb2_grpc as pb_grpc
from xstreamvggt_client import (
    AdmissionRefused,
    AuthenticationFailed,
    CacheRequest,
    DeadlineExceeded,
    InvalidRequest,
    ProtocolError,
    RetryPolicy,
    SessionConfig,
    SessionDrained,
    SessionEnded,
    XStreamClient,
    XStreamError,
)
from xstreamvggt_client.aio_client import AsyncXStreamClient

BIG = 64 * 1024 * 1024


def _tensor(a: np.ndarray) -> pb.Tensor:
    a = np.ascontiguousarray(a, dtype="<f4")
    return pb.Tensor(data=a.tobytes(), shape=list(a.shape), dtype=pb.DTYPE_FLOAT32)


class _Status(grpc.Status):
    def __init__(self, code, details, trailing_metadata):
        self.code, self.details, self.trailing_metadata = code, details, trailing_metadata


def _refusal(delay_s: float) -> grpc.Status:
    st = status_pb2.Status(code=grpc.StatusCode.RESOURCE_EXHAUSTED.value[0], message="no room")
    any_ = any_pb2.Any()
    any_.Pack(error_details_pb2.RetryInfo(retry_delay=duration_pb2.Duration(nanos=int(delay_s * 1e9))))
    st.details.append(any_)
    return _Status(grpc.StatusCode.RESOURCE_EXHAUSTED, "no room", (("grpc-status-details-bin", st.SerializeToString()),))


class FakeServer(pb_grpc.ReconstructionServicer):
    """Echoes frames back as geometry: depth = red channel of the frame as float, pose t = (seq, 0, 0)."""

    def __init__(self, refuse=0, retry_hint=0.05, drain_after=None, token=None, invalid_after=None, delay=0.0,
                 proxy_cancels=False, idle_after=None, corrupt_after=None):
        self.idle_after, self.corrupt_after = idle_after, corrupt_after
        self.refuse, self.retry_hint, self.drain_after = refuse, retry_hint, drain_after
        self.token, self.invalid_after, self.delay = token, invalid_after, delay
        # As HAProxy 2.6 passes a stream the server ends first: the call's code becomes CANCELLED,
        # the in-band messages and the google.rpc.Status trailer (when there is one) come through.
        self.proxy_cancels = proxy_cancels
        self.opens = 0
        self.open_times: list[float] = []

    def GetServerInfo(self, request, context):
        return pb.ServerInfo(version="fake", sessions_capacity=1)

    def Stream(self, request_iterator, context):
        if self.token and ("authorization", f"Bearer {self.token}") not in tuple(context.invocation_metadata()):
            context.abort(grpc.StatusCode.UNAUTHENTICATED, "missing bearer token")
        first = next(request_iterator)
        self.opens += 1
        self.open_times.append(time.monotonic())
        if self.opens <= self.refuse:
            refusal = _refusal(self.retry_hint)
            if self.proxy_cancels:
                refusal = _Status(grpc.StatusCode.CANCELLED, "stream cancelled", refusal.trailing_metadata)
            context.abort_with_status(refusal)
        op = first.open
        H, W = op.frame_height, op.frame_width
        yield pb.ServerMessage(accepted=pb.SessionAccepted(
            session_id="s1", granted_budget_bytes=12345, cache_budget_bytes=10000, workspace_bytes=2345,
            input_width=W, input_height=H, precision=op.precision or pb.PRECISION_FLOAT32))
        n = 0
        for msg in request_iterator:
            if msg.WhichOneof("kind") == "close":
                break
            f = msg.frame
            if self.drain_after is not None and n == self.drain_after:
                yield pb.ServerMessage(status=pb.SessionStatus(reason=pb.END_REASON_DRAIN, code=14, message="draining"))
                context.abort(grpc.StatusCode.CANCELLED if self.proxy_cancels else grpc.StatusCode.UNAVAILABLE,
                              "server draining")
            if self.idle_after is not None and n == self.idle_after:
                yield pb.ServerMessage(status=pb.SessionStatus(reason=pb.END_REASON_IDLE_TIMEOUT, code=4,
                                                               message="no frame sent or result read for 1 s"))
                context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, "no frame sent or result read for 1 s")
            if self.invalid_after is not None and n == self.invalid_after:
                context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"frame {f.sequence_number}: bad image")
            kind = f.WhichOneof("image")
            if kind == "raw":
                img = np.frombuffer(f.raw.data, np.uint8).reshape(H, W, 3).astype(np.float32) / 255
            elif kind == "pixels":
                img = np.frombuffer(f.pixels.data, "<f4").reshape(H, W, 3)
            else:
                from io import BytesIO

                from PIL import Image

                img = np.asarray(Image.open(BytesIO(f.encoded)).convert("RGB"), np.float32) / 255
            time.sleep(self.delay)
            ext = np.concatenate([np.eye(3), [[f.sequence_number], [0], [0]]], axis=1)
            yield pb.ServerMessage(result=pb.FrameResult(
                sequence_number=f.sequence_number, frame_index=n, client_timestamp_us=f.client_timestamp_us,
                depth=_tensor(img[..., 0]), world_points=_tensor(img),
                camera=pb.Camera(extrinsic=_tensor(ext), intrinsic=_tensor(np.eye(3)), pose_enc=_tensor(np.zeros(9))),
                cache_len_global=[n + 1], cache_bytes=100 * (n + 1)))
            if self.corrupt_after is not None and n == self.corrupt_after:
                bad = pb.ServerMessage(result=pb.FrameResult(sequence_number=f.sequence_number + 1,
                                                             depth=pb.Tensor(data=b"\0" * 5, shape=[2, 2],
                                                                             dtype=pb.DTYPE_FLOAT32)))
                yield bad
            n += 1
        yield pb.ServerMessage(status=pb.SessionStatus(reason=pb.END_REASON_CLIENT_END, frames_received=n,
                                                       frames_processed=n))
        if self.proxy_cancels:
            context.set_code(grpc.StatusCode.CANCELLED)
            context.set_details("stream cancelled")


@pytest.fixture
def serve():
    servers = []

    def start(servicer: FakeServer) -> str:
        server = grpc.server(futures.ThreadPoolExecutor(max_workers=4),
                             options=[("grpc.max_receive_message_length", BIG), ("grpc.max_send_message_length", BIG)])
        pb_grpc.add_ReconstructionServicer_to_server(servicer, server)
        port = server.add_insecure_port("127.0.0.1:0")
        server.start()
        servers.append(server)
        return f"127.0.0.1:{port}"

    yield start
    for s in servers:
        s.stop(0)


FAST = RetryPolicy(max_attempts=4, initial_backoff_s=0.01, max_backoff_s=1.0, jitter=0.0)


def _frames(n=5, H=14, W=28, dtype=np.uint8, seed=0):
    rng = np.random.default_rng(seed)
    if dtype == np.uint8:
        return [rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(n)]
    return [rng.random((H, W, 3), dtype=np.float32) for _ in range(n)]


def test_stream_yields_every_result_in_order_with_arrays(serve):
    target = serve(FakeServer())
    frames = _frames(6)
    with XStreamClient(target) as client:
        out = []
        results = list(client.stream(frames, SessionConfig(label="t"), session_out=out))
    session = out[0]
    assert [r.sequence_number for r in results] == list(range(6))
    assert [r.frame_index for r in results] == list(range(6))
    for f, r in zip(frames, results):
        np.testing.assert_array_equal(r.depth, f[..., 0].astype(np.float32) / 255)
        assert r.world_points.shape == (14, 28, 3) and r.world_points.dtype == np.float32
        np.testing.assert_array_equal(r.camera_to_world[:, 3], [-r.sequence_number, 0, 0])
        assert r.latency_s >= 0
    assert session.info.granted_budget_bytes == 12345 and session.info.input_size == (14, 28)
    assert session.end.reason == "client_end" and session.end.frames_processed == 6
    assert session.stats.sent == session.stats.received == 6


def test_float_frames_travel_losslessly(serve):
    target = serve(FakeServer())
    frames = _frames(3, dtype=np.float32)
    with XStreamClient(target) as client:
        results = list(client.stream(frames))
    for f, r in zip(frames, results):
        np.testing.assert_array_equal(r.world_points, f)  # bit-exact: no 8-bit rounding on the way


def test_refusals_are_retried_after_the_servers_hint(serve):
    fake = FakeServer(refuse=2, retry_hint=0.2)
    target = serve(fake)
    with XStreamClient(target, retry=FAST) as client:
        with client.open_session(SessionConfig(frame_size=(14, 28))) as session:
            results = list(session.stream(_frames(2)))
    assert len(results) == 2
    assert session.stats.open.refusals == 2 and session.stats.open.retries == 2
    assert session.stats.open.retry_hints_s == pytest.approx([0.2, 0.2])
    gaps = np.diff(fake.open_times)
    assert (gaps >= 0.19).all(), gaps  # waited the hint, not the 10 ms backoff


def test_refusal_after_the_last_attempt_raises_with_the_hint(serve):
    fake = FakeServer(refuse=10, retry_hint=0.01)
    target = serve(fake)
    with XStreamClient(target, retry=FAST) as client:
        with pytest.raises(AdmissionRefused) as info:
            client.open_session(SessionConfig(frame_size=(14, 28)))
    assert fake.opens == FAST.max_attempts
    assert info.value.retry_after == pytest.approx(0.01)
    assert info.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED


def test_drain_mid_stream_keeps_received_results_and_raises(serve):
    target = serve(FakeServer(drain_after=3))
    got = []
    with XStreamClient(target) as client:
        with pytest.raises(SessionDrained):
            for r in client.stream(_frames(8)):
                got.append(r.sequence_number)
    assert got == [0, 1, 2]


def test_unreachable_server_is_unavailable_after_bounded_retries():
    from xstreamvggt_client import ServerUnavailable

    policy = RetryPolicy(max_attempts=3, initial_backoff_s=0.01, jitter=0.0)
    with XStreamClient("127.0.0.1:1", retry=policy) as client:
        t0 = time.monotonic()
        with pytest.raises(ServerUnavailable):
            client.open_session(SessionConfig(frame_size=(14, 14)))
        assert time.monotonic() - t0 < 10


def test_bad_frame_is_invalid_request(serve):
    target = serve(FakeServer(invalid_after=1))
    with XStreamClient(target) as client:
        with pytest.raises(InvalidRequest, match="bad image"):
            list(client.stream(_frames(4)))


def test_bearer_token_is_sent(serve):
    target = serve(FakeServer(token="s3cret"))
    with XStreamClient(target, token="s3cret") as client:
        assert len(list(client.stream(_frames(2)))) == 2
    with XStreamClient(target, token="wrong") as client:
        with pytest.raises(AuthenticationFailed):
            list(client.stream(_frames(2)))


def test_deadline_is_enforced(serve):
    target = serve(FakeServer(delay=0.5))
    with XStreamClient(target) as client:
        with pytest.raises(DeadlineExceeded):
            list(client.stream(_frames(10), timeout=0.8))


def test_results_above_grpc_default_message_size(serve):
    target = serve(FakeServer())
    frames = _frames(1, H=700, W=700, dtype=np.float32)  # pixels 5.9 MB out, points 5.9 MB back
    with XStreamClient(target) as client:
        (r,) = list(client.stream(frames))
    np.testing.assert_array_equal(r.world_points, frames[0])


def test_source_errors_end_the_session_and_surface(serve):
    target = serve(FakeServer())

    def frames():
        yield from _frames(2)
        raise RuntimeError("camera unplugged")

    with XStreamClient(target) as client:
        with pytest.raises(RuntimeError, match="camera unplugged"):
            list(client.stream(frames()))


def test_asyncio_client_streams_and_retries(serve):
    fake = FakeServer(refuse=1, retry_hint=0.05)
    target = serve(fake)
    frames = _frames(5)

    async def main():
        async with AsyncXStreamClient(target, retry=FAST) as client:
            out = []
            results = [r async for r in client.stream(frames, session_out=out)]
            return results, out[0]

    results, session = asyncio.run(main())
    assert [r.sequence_number for r in results] == list(range(5))
    for f, r in zip(frames, results):
        np.testing.assert_array_equal(r.depth, f[..., 0].astype(np.float32) / 255)
    assert session.stats.open.refusals == 1 and session.end.reason == "client_end"


def test_asyncio_drain_and_refusal_errors(serve):
    drain = serve(FakeServer(drain_after=2))
    full = serve(FakeServer(refuse=99, retry_hint=0.01))

    async def main():
        got = []
        async with AsyncXStreamClient(drain) as client:
            with pytest.raises(SessionDrained):
                async for r in client.stream(_frames(5)):
                    got.append(r.sequence_number)
        async with AsyncXStreamClient(full, retry=FAST) as client:
            with pytest.raises(AdmissionRefused):
                async with client.open_session(SessionConfig(frame_size=(14, 28))):
                    pass
        return got

    assert asyncio.run(main()) == [0, 1]


def test_config_names_are_validated_before_sending():
    with pytest.raises(ValueError, match="cache policy"):
        SessionConfig(frame_size=(14, 14), cache=CacheRequest(policy="lru")).to_proto()
    with pytest.raises(ValueError, match="precision"):
        SessionConfig(frame_size=(14, 14), precision="int8").to_proto()
    m = SessionConfig(frame_size=(28, 42), cache=CacheRequest(policy="xstream", max_tokens=100, kv_bits=4),
                      precision="float16", resize="none", wait_for_admission=True, admission_timeout_s=1.5).to_proto()
    assert (m.frame_height, m.frame_width, m.cache.max_tokens, m.cache.kv_bits) == (28, 42, 100, 4)
    assert m.precision == pb.PRECISION_FLOAT16 and m.resize_mode == pb.RESIZE_MODE_NONE
    assert m.admission_timeout_ms == 1500 and m.wait_for_admission


# --- behind a proxy that reports server-ended streams as CANCELLED (HAProxy 2.6) -------------

def test_refusal_reported_as_cancelled_is_still_retried(serve):
    fake = FakeServer(refuse=2, retry_hint=0.05, proxy_cancels=True)
    target = serve(fake)
    with XStreamClient(target, retry=FAST) as client:
        out = []
        results = list(client.stream(_frames(3), session_out=out))
    assert [r.sequence_number for r in results] == [0, 1, 2]
    assert out[0].stats.open.refusals == 2 and out[0].stats.open.retry_hints_s == pytest.approx([0.05, 0.05])
    with XStreamClient(serve(FakeServer(refuse=99, retry_hint=0.01, proxy_cancels=True)), retry=FAST) as client:
        with pytest.raises(AdmissionRefused) as info:
            client.open_session(SessionConfig(frame_size=(14, 28)))
    assert info.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED and info.value.retry_after == pytest.approx(0.01)


def test_clean_close_reported_as_cancelled_ends_normally(serve):
    target = serve(FakeServer(proxy_cancels=True))
    with XStreamClient(target) as client:
        out = []
        results = list(client.stream(_frames(4), session_out=out))
    assert [r.sequence_number for r in results] == [0, 1, 2, 3]
    assert out[0].end.reason == "client_end" and out[0].end.frames_processed == 4

    async def main():
        async with AsyncXStreamClient(target) as client:
            out = []
            return [r.sequence_number async for r in client.stream(_frames(3), session_out=out)], out[0]

    seqs, session = asyncio.run(main())
    assert seqs == [0, 1, 2] and session.end.reason == "client_end"


def test_drain_reported_as_cancelled_is_a_drain(serve):
    target = serve(FakeServer(drain_after=2, proxy_cancels=True))
    got = []
    with XStreamClient(target) as client:
        with pytest.raises(SessionDrained) as info:
            for r in client.stream(_frames(5)):
                got.append(r.sequence_number)
    assert got == [0, 1] and info.value.code == grpc.StatusCode.UNAVAILABLE


def test_asyncio_drain_while_frames_are_still_being_sent_is_a_drain(serve):
    # the server drains after 2 results while the sender task still writes the other 58 frames: a write
    # that fails then makes grpc.aio report INTERNAL "Internal error from Core" in place of the server's
    # UNAVAILABLE (grpc/grpc#36066; before the fix about half of these rounds raised SessionEnded), and
    # read() no longer hands out the drain status that came first (the rounds of a loaded machine)
    drain = serve(FakeServer(drain_after=2))

    async def main():
        outcomes = []
        for _ in range(10):
            got = []
            async with AsyncXStreamClient(drain) as client:
                try:
                    async for r in client.stream(_frames(60)):
                        got.append(r.sequence_number)
                except SessionDrained as e:
                    outcomes.append((got, e.code))
        return outcomes

    assert asyncio.run(main()) == [([0, 1], grpc.StatusCode.UNAVAILABLE)] * 10


class _FailedWriteCall:
    """A grpc.aio call after a write failed under a server that had just ended the stream: `read()`
    raises grpc.aio's INTERNAL at once while core still holds the server's last messages (the call's
    private reader hands them out), as grpc/grpc#36066 leaves it."""

    def __init__(self, unread):
        self.unread = list(unread)
        self.cancelled = False

    async def read(self):
        raise grpc.aio.AioRpcError(grpc.StatusCode.INTERNAL, grpc.aio.Metadata(), grpc.aio.Metadata(),
                                   details="Internal error from Core")

    async def _read(self):
        return self.unread.pop(0) if self.unread else grpc.aio.EOF

    def cancel(self):
        self.cancelled = True


def _result_message(seq, index):
    ext = np.concatenate([np.eye(3), [[seq], [0], [0]]], axis=1)
    return pb.ServerMessage(result=pb.FrameResult(
        sequence_number=seq, frame_index=index, depth=_tensor(np.zeros((2, 4), np.float32)),
        camera=pb.Camera(extrinsic=_tensor(ext), intrinsic=_tensor(np.eye(3)), pose_enc=_tensor(np.zeros(9)))))


@pytest.mark.parametrize("unread, outcome", [
    # the server's last result and its drain status were still unread: both count
    ([_result_message(7, 0), pb.ServerMessage(status=pb.SessionStatus(reason=pb.END_REASON_DRAIN, code=14,
                                                                      message="draining"))],
     ([7], SessionDrained, grpc.StatusCode.UNAVAILABLE)),
    # an idle timeout's in-band status gives the server's code back
    ([pb.ServerMessage(status=pb.SessionStatus(reason=pb.END_REASON_IDLE_TIMEOUT, code=4, message="idle"))],
     ([], SessionEnded, grpc.StatusCode.DEADLINE_EXCEEDED)),
    # nothing unread: the INTERNAL is all there is to say
    ([], ([], SessionEnded, grpc.StatusCode.INTERNAL)),
])
def test_asyncio_reads_what_the_server_sent_before_a_failed_write_ended_the_call(unread, outcome):
    from xstreamvggt_client.aio_client import AsyncSession

    async def main():
        client = AsyncXStreamClient("127.0.0.1:1")  # never dialled: the call is the fake below
        try:
            session = AsyncSession(client, SessionConfig(frame_size=(4, 2)), timeout=None)
            session._call = _FailedWriteCall(unread)
            got = []
            with pytest.raises(XStreamError) as raised:
                async for r in session.results():
                    got.append(r.sequence_number)
            return got, type(raised.value), raised.value.code
        finally:
            await client.close()

    assert asyncio.run(main()) == outcome


def test_effective_status_keeps_a_real_cancel():
    from xstreamvggt_client.errors import effective_status
    from xstreamvggt_client.wire import SessionEnd

    class Err(grpc.RpcError):
        def __init__(self, code, trailers=(), details="call details"):
            self._code, self._trailers, self._details = code, trailers, details

        def code(self):
            return self._code

        def details(self):
            return self._details

        def trailing_metadata(self):
            return self._trailers

    assert effective_status(Err(grpc.StatusCode.CANCELLED)) == (grpc.StatusCode.CANCELLED, "call details")
    refusal = _refusal(0.5)
    masked = Err(grpc.StatusCode.CANCELLED, refusal.trailing_metadata)
    assert effective_status(masked) == (grpc.StatusCode.RESOURCE_EXHAUSTED, "no room")
    ended = SessionEnd("idle_timeout", grpc.StatusCode.DEADLINE_EXCEEDED.value[0], "idle", 3, 3, 0)
    assert effective_status(Err(grpc.StatusCode.UNKNOWN), ended) == (grpc.StatusCode.DEADLINE_EXCEEDED, "idle")
    # the call's own code wins when it is not one a proxy puts in place of the server's
    assert effective_status(Err(grpc.StatusCode.INTERNAL, refusal.trailing_metadata), ended)[0] == \
        grpc.StatusCode.INTERNAL
    # ... or grpc.aio after a write that failed because the server had ended the stream
    failed_write = Err(grpc.StatusCode.INTERNAL, details="Internal error from Core")
    assert effective_status(failed_write, ended) == (grpc.StatusCode.DEADLINE_EXCEEDED, "idle")
    assert effective_status(failed_write, None) == (grpc.StatusCode.INTERNAL, "Internal error from Core")


def test_load_generator_counts_the_refusals_of_sessions_that_never_opened(serve):
    from xstreamvggt_client.bench import run_bench_async

    target = serve(FakeServer(refuse=99, retry_hint=0.01))

    async def main():
        async with AsyncXStreamClient(target, retry=FAST) as client:
            return await run_bench_async(client, sessions=2, frames=_frames(2), fps=None,
                                         config=SessionConfig(frame_size=(14, 28)))

    rep = asyncio.run(main())
    assert len(rep["errors"]) == 2 and all("AdmissionRefused" in e for e in rep["errors"])
    # every open attempt was refused: FAST.max_attempts per session, retried all but the last
    assert rep["refusals"] == 2 * FAST.max_attempts and rep["retries"] == 2 * (FAST.max_attempts - 1)
    assert not rep["all_frames_once_in_order"]


def test_a_server_idle_timeout_is_session_ended_not_the_clients_deadline(serve):
    target = serve(FakeServer(idle_after=1))
    with XStreamClient(target) as client:
        with pytest.raises(SessionEnded) as info:
            list(client.stream(_frames(3)))
    assert not isinstance(info.value, DeadlineExceeded)
    assert info.value.code == grpc.StatusCode.DEADLINE_EXCEEDED and "idle" in str(info.value)


def test_send_does_not_block_forever_once_the_call_has_ended(serve):
    """A caller that only sends (reads results later) must learn that the server ended the call,
    instead of blocking on the full send buffer for ever."""
    from xstreamvggt_client.errors import XStreamError

    target = serve(FakeServer(invalid_after=0))
    outcome: list = []

    def sender(session):
        try:
            for f in _frames(40):
                session.send(f)
            outcome.append("sent all")
        except XStreamError as e:
            outcome.append(e)

    with XStreamClient(target) as client:
        session = client.open_session(SessionConfig(frame_size=(14, 28)))
        t = threading.Thread(target=sender, args=(session,), daemon=True)
        t.start()
        t.join(10)
        assert not t.is_alive(), "send blocked after the server ended the call"
        assert outcome and isinstance(outcome[0], XStreamError)
        with pytest.raises(InvalidRequest):
            list(session.results())


def test_a_malformed_result_is_a_protocol_error_for_both_clients(serve):
    target = serve(FakeServer(corrupt_after=0))
    with XStreamClient(target) as client:
        with pytest.raises(ProtocolError, match="malformed result for frame 1"):
            list(client.stream(_frames(3)))

    async def main():
        async with AsyncXStreamClient(target) as client:
            with pytest.raises(ProtocolError, match="malformed result"):
                async for _ in client.stream(_frames(3)):
                    pass

    asyncio.run(main())


def test_negative_settings_and_deadlines_are_refused_by_name():
    with pytest.raises(ValueError, match="admission_timeout_s must be >= 0"):
        SessionConfig(frame_size=(14, 14), admission_timeout_s=-1).to_proto()
    with pytest.raises(ValueError, match="max_tokens must be >= 0"):
        SessionConfig(frame_size=(14, 14), cache=CacheRequest(max_tokens=-3)).to_proto()
    with XStreamClient("127.0.0.1:1") as client:
        with pytest.raises(ValueError, match="timeout must be > 0"):
            client.open_session(SessionConfig(frame_size=(14, 14)), timeout=-2)


def test_a_closed_client_says_so(serve):
    """After close(), calls raised grpc's "Cannot invoke RPC: Channel closed!" (a ValueError) and the
    asyncio client's UsageError: neither an XStreamError."""
    target = serve(FakeServer())
    client = XStreamClient(target)
    client.close()
    for call in (client.server_info, lambda: client.open_session(SessionConfig(frame_size=(14, 14))),
                 lambda: list(client.stream(_frames(1)))):
        with pytest.raises(XStreamError, match="this client is closed"):
            call()

    async def main():
        aclient = AsyncXStreamClient(target)
        await aclient.close()
        with pytest.raises(XStreamError, match="this client is closed"):
            await aclient.server_info()
        with pytest.raises(XStreamError, match="this client is closed"):
            async with aclient.open_session(SessionConfig(frame_size=(14, 14))):
                pass

    asyncio.run(main())


def test_a_frame_over_the_grpc_message_limit_is_an_invalid_request_not_a_refusal(serve):
    """gRPC's "Sent message larger than max" is RESOURCE_EXHAUSTED, which the SDK mapped to AdmissionRefused
    (a retryable lack of room, with no retry hint): it is the caller's frame, and says what to do."""
    from xstreamvggt_client import NO_RESUME, SessionConfig

    target = serve(FakeServer())
    big = np.random.default_rng(0).random((140, 140, 3), dtype=np.float32)  # 235 kB as float32 pixels
    with XStreamClient(target, max_message_bytes=64 * 1024, resume=NO_RESUME) as client:
        with pytest.raises(InvalidRequest, match="too large for gRPC's message limit.*--max-message-bytes"):
            list(client.stream([big], SessionConfig(frame_size=(140, 140))))


@pytest.mark.parametrize("frame, message", [
    (None, "a frame must be an image .*got None"),
    ("/data/frame0.png", "got the path '/data/frame0.png': read the file first"),
    (b"not an image", r"encoded frame bytes \(12 B\) are not an image PIL can read"),
    (np.zeros(5, np.float32), r"must be \[H, W, 3\] RGB"),
])
def test_what_is_not_a_frame_is_named_before_a_session_opens(serve, frame, message):
    """`c.stream([None, frame])` yielded nothing; a path raised IndexError; bytes PIL cannot read raised
    PIL.UnidentifiedImageError; none of them may open a session first."""
    fake = FakeServer()
    target = serve(fake)
    with XStreamClient(target) as client:
        with pytest.raises(ValueError, match=message):
            list(client.stream([frame, np.zeros((14, 14, 3), np.uint8)]))
    assert fake.opens == 0


@pytest.mark.parametrize("config, message", [
    (SessionConfig(frame_size=(14, 14), outputs="depth"), r"outputs is a tuple of output names.*\('depth',\)"),
    (SessionConfig(frame_size=(14, 14), target_size="518"), "target_size must be an integer, got '518'"),
    (SessionConfig(frame_size=(14, 14), label=5), "label must be a string, got 5"),
    (SessionConfig(frame_size=(14.0, 14)), r"frame_size must be \(H, W\) integers"),
    (SessionConfig(frame_size=(14, 14), cache=CacheRequest(kv_bits=4.9)), "kv_bits must be an integer, got 4.9"),
    (SessionConfig(frame_size=(14, 14), cache=CacheRequest(max_frames="9")), "max_frames must be an integer"),
])
def test_a_session_config_of_the_wrong_types_is_named_before_it_is_sent(config, message):
    """`outputs="depth"` said "unknown output 'd'"; kv_bits=4.9 was sent as 4; a str target_size or an int
    label raised protobuf's TypeError, naming neither the field nor the value."""
    with pytest.raises(ValueError, match=message):
        config.to_proto()
    assert SessionConfig(frame_size=(np.int64(14), 14), outputs=("depth",)).to_proto().frame_height == 14


def test_results_read_twice_is_an_error_not_an_empty_list(serve):
    target = serve(FakeServer())
    with XStreamClient(target) as client:
        with client.open_session(SessionConfig(frame_size=(14, 14))) as session:
            session.send(np.zeros((14, 14, 3), np.uint8))
            session.close()
            assert len(list(session.results())) == 1
            with pytest.raises(XStreamError, match="already read"):
                list(session.results())

    async def main():
        async with AsyncXStreamClient(target) as client:
            async with client.open_session(SessionConfig(frame_size=(14, 14))) as session:
                with pytest.raises(XStreamError, match="already open"):
                    await session.open()
                await session.send(np.zeros((14, 14, 3), np.uint8))
                await session.close()
                assert len([r async for r in session.results()]) == 1
                with pytest.raises(XStreamError, match="already read"):
                    [r async for r in session.results()]

    asyncio.run(main())
