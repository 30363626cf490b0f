"""Detach and resume on a real server (tiny model, loopback): a resumable session whose stream
breaks is kept DETACHED, a new stream with its token reattaches it (same session, caches and frame
counter) and gets the results it missed; unknown, expired and foreign tokens are refused."""

from __future__ import annotations

import time

import grpc
import numpy as np
import pytest

from xstreamvggt.v1 import reconstruction_pb2 as pb

from server_helpers import Requests, array, collect, open_msg, pixels_frame, running_server, stub_for, tiny_frames

pytestmark = [pytest.mark.timeout(120), pytest.mark.slow]  # real servers on loopback


@pytest.fixture(scope="module")
def server(model):
    with running_server(model, resume_window_s=20.0) as s:
        yield s


@pytest.fixture(scope="module")
def stub(server):
    stub, channel = stub_for(server)
    yield stub
    channel.close()


def wait_until(predicate, timeout=20.0, what="condition"):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


def detached(server) -> float:
    return server.metrics.sessions_detached._value.get()


def resumes(server, outcome: str) -> float:
    return server.metrics.session_resumes.labels(outcome=outcome)._value.get()


def reference(stub, frames):
    msgs, code = collect(stub.Stream(iter([open_msg(max_frames=len(frames))]
                                          + [pixels_frame(f, i) for i, f in enumerate(frames)])))
    assert code == grpc.StatusCode.OK
    return [m.result for m in msgs if m.WhichOneof("kind") == "result"]


def same_result(a: pb.FrameResult, b: pb.FrameResult) -> None:
    assert (a.sequence_number, a.frame_index) == (b.sequence_number, b.frame_index)
    for name in ("depth", "depth_conf", "world_points", "world_points_conf"):
        assert np.array_equal(array(getattr(a, name)), array(getattr(b, name))), name
    assert np.array_equal(array(a.camera.extrinsic), array(b.camera.extrinsic))


@pytest.mark.parametrize("read_before_break", [0, 2])
def test_broken_stream_detaches_and_resumes_bit_identically(server, stub, read_before_break):
    frames = tiny_frames()
    ref = reference(stub, frames)
    resumed_before = resumes(server, "resumed")

    first = Requests()
    first.put(open_msg(max_frames=len(frames), resumable=True))
    call = stub.Stream(first)
    accepted = next(call).accepted
    assert accepted.resume_token and len(accepted.resume_token) >= 22  # >= 128 bits of base64
    assert accepted.resume_window_ms == 20000 and not accepted.resumed
    for i in range(4):
        first.put(pixels_frame(frames[i], i))
    got = []
    while len(got) < read_before_break:
        m = next(call)
        if m.WhichOneof("kind") == "result":
            got.append(m.result)
    # every frame sent has reached the server before the break (so none is resent below)
    session = next(s for s in server.registry.snapshot() if s.id == accepted.session_id)
    wait_until(lambda: session.counters.received == 4, what="4 frames received")
    call.cancel()  # the stream breaks without a SessionClose
    wait_until(lambda: session.state.value == "detached", what="detached")
    assert detached(server) >= 1
    # frames queued before the break still run while detached
    wait_until(lambda: session.counters.processed == 4, what="frames processed while detached")

    second = Requests()
    second.put(pb.ClientMessage(open=pb.SessionOpen(resume_token=accepted.resume_token,
                                                    next_frame_index=len(got))))
    call2 = stub.Stream(second)
    reply = next(call2).accepted
    assert reply.resumed and reply.session_id == accepted.session_id
    assert reply.frames_received == 4 and reply.last_sequence_number_received == 3
    assert reply.frames_processed == 4
    for i in range(4, len(frames)):
        second.put(pixels_frame(frames[i], i))
    second.put(pb.ClientMessage(close=pb.SessionClose()))
    second.close()
    msgs, code = collect(call2)
    assert code == grpc.StatusCode.OK
    got += [m.result for m in msgs if m.WhichOneof("kind") == "result"]
    assert [r.frame_index for r in got] == list(range(len(frames)))  # in order, none twice, none missing
    for a, b in zip(got, ref, strict=True):
        same_result(a, b)
    assert msgs[-1].status.frames_processed == len(frames)
    assert resumes(server, "resumed") == resumed_before + 1
    wait_until(lambda: detached(server) == 0, what="detached gauge back to 0")


def test_unknown_token_is_not_found(stub, server):
    before = resumes(server, "not_found")
    call = stub.Stream(iter([pb.ClientMessage(open=pb.SessionOpen(resume_token="no-such-token"))]))
    with pytest.raises(grpc.RpcError) as e:
        next(call)
    assert e.value.code() == grpc.StatusCode.NOT_FOUND
    assert "resume token" in e.value.details()
    assert resumes(server, "not_found") == before + 1


def test_not_resumable_without_asking(stub, server):
    frames = tiny_frames()
    req = Requests()
    req.put(open_msg(max_frames=len(frames)))
    call = stub.Stream(req)
    accepted = next(call).accepted
    assert accepted.resume_token == ""
    session = next(s for s in server.registry.snapshot() if s.id == accepted.session_id)
    call.cancel()
    wait_until(lambda: session.ended, what="a non-resumable session ends on cancel")


def test_foreign_identity_is_permission_denied(stub, server):
    frames = tiny_frames()
    req = Requests()
    req.put(open_msg(max_frames=len(frames), resumable=True))
    call = stub.Stream(req, metadata=[("authorization", "Bearer alice")])
    accepted = next(call).accepted
    session = next(s for s in server.registry.snapshot() if s.id == accepted.session_id)
    call.cancel()
    wait_until(lambda: session.state.value == "detached", what="detached")
    before = resumes(server, "permission_denied")
    resume = pb.ClientMessage(open=pb.SessionOpen(resume_token=accepted.resume_token))
    for metadata in ([("authorization", "Bearer mallory")], None):
        with pytest.raises(grpc.RpcError) as e:
            next(stub.Stream(iter([resume]), metadata=metadata))
        assert e.value.code() == grpc.StatusCode.PERMISSION_DENIED
        assert "another client" in e.value.details()
    assert resumes(server, "permission_denied") == before + 2
    assert session.state.value == "detached"  # a refused resume does not harm the session
    call2 = stub.Stream(iter([resume, pb.ClientMessage(close=pb.SessionClose())]),
                        metadata=[("authorization", "Bearer alice")])
    msgs, code = collect(call2)
    assert code == grpc.StatusCode.OK and msgs[0].accepted.resumed


def test_expired_window_ends_the_session_and_refuses_the_token(model):
    with running_server(model, resume_window_s=0.3) as server:
        stub, channel = stub_for(server)
        req = Requests()
        req.put(open_msg(max_frames=6, resumable=True))
        call = stub.Stream(req)
        accepted = next(call).accepted
        session = next(s for s in server.registry.snapshot() if s.id == accepted.session_id)
        reserved = server.admission.ledger.reserved
        assert reserved > 0
        call.cancel()
        wait_until(lambda: session.state.value == "detached", what="detached")
        assert server.admission.ledger.reserved == reserved  # memory stays reserved while detached
        wait_until(lambda: session.ended, what="the resume window to pass")
        wait_until(lambda: server.admission.ledger.reserved == 0, what="the reservation to go back")
        assert "resume window" in session.end_info.message
        with pytest.raises(grpc.RpcError) as e:
            next(stub.Stream(iter([pb.ClientMessage(open=pb.SessionOpen(resume_token=accepted.resume_token))])))
        assert e.value.code() == grpc.StatusCode.NOT_FOUND
        channel.close()


def test_resume_window_zero_gives_no_token(model):
    with running_server(model, resume_window_s=0.0) as server:
        stub, channel = stub_for(server)
        msgs, code = collect(stub.Stream(iter([open_msg(max_frames=6, resumable=True),
                                               pb.ClientMessage(close=pb.SessionClose())])))
        assert code == grpc.StatusCode.OK and msgs[0].accepted.resume_token == ""
        channel.close()
