"""The server session's lifecycle states, its bounded outbox, and the worker's fair rounds
(no model, no timing)."""

from __future__ import annotations

import math
import time

import grpc
import pytest
import torch

from xstreamvggt.v1 import reconstruction_pb2 as pb
from xstreamvggt_client.wire import dropped_range
from xstreamvggt_server.metrics import Metrics
from xstreamvggt_server.sessions import (
    InvalidTransition,
    Outcome,
    PendingFrame,
    ServerSession,
    SessionSpec,
    SessionState,
)
from xstreamvggt_server.worker import RoundRobin


class _Stream:
    def __init__(self) -> None:
        self.closes = 0

    def close(self) -> None:
        self.closes += 1


class _Result:
    cache_bytes = 7


def _spec(backpressure: int = pb.BACKPRESSURE_POLICY_WAIT) -> SessionSpec:
    return SessionSpec(cache=None, max_frames=0, outputs=(), precision=pb.PRECISION_FLOAT32, label="",
                       frame_hw=(14, 14), input_hw=(14, 14), resize_mode="none", target_size=14,
                       backpressure=backpressure, wait_for_admission=False, admission_timeout_s=0)


def _session(max_pending: int = 4, backpressure: int = pb.BACKPRESSURE_POLICY_WAIT) -> ServerSession:
    return ServerSession("s", _spec(backpressure), None, _Stream(), max_pending, Metrics(),
                         on_finalize=lambda s: None, wake_worker=lambda: None)


def _frame(seq: int) -> PendingFrame:
    return PendingFrame(seq, 0, torch.zeros(3, 14, 14), time.monotonic())


def _final(session: ServerSession) -> pb.SessionStatus:
    (status,) = [m.status for m in session.outbox.snapshot()
                 if not isinstance(m, Outcome) and m.WhichOneof("kind") == "status"]
    return status


# ---------------------------------------------------------------- states
def test_a_drain_after_the_client_half_closed_is_reported_as_a_drain():
    s = _session()
    s.offer(_frame(0))
    s.offer(_frame(1))
    f0 = s.take()
    s.finish_input()  # the client half-closed with two frames still to do
    assert s.state is SessionState.INPUT_DONE
    s.start_drain()  # then the server drains
    assert s.state is SessionState.DRAINING
    s.complete(Outcome(f0, _Result(), 0.0, 0.0, 1))
    s.delivered()
    f1 = s.take()  # the queued frame still runs
    assert f1 is not None and f1.sequence_number == 1
    s.complete(Outcome(f1, _Result(), 0.0, 0.0, 1))
    assert s.state is SessionState.FINALIZED
    assert s.end_info.reason == pb.END_REASON_DRAIN and s.end_info.code == grpc.StatusCode.UNAVAILABLE
    assert _final(s).reason == pb.END_REASON_DRAIN and _final(s).frames_processed == 2


def test_a_half_close_during_a_drain_stays_a_drain():
    s = _session()
    s.offer(_frame(0))
    f0 = s.take()
    s.start_drain()
    s.finish_input()
    assert s.state is SessionState.DRAINING
    s.complete(Outcome(f0, _Result(), 0.0, 0.0, 1))
    assert s.end_info.reason == pb.END_REASON_DRAIN


def test_a_half_close_without_a_drain_is_a_clean_end():
    s = _session()
    s.offer(_frame(0))
    f0 = s.take()
    s.finish_input()
    assert s.state is SessionState.INPUT_DONE and not s.ended
    s.complete(Outcome(f0, _Result(), 0.0, 0.0, 1))
    assert s.state is SessionState.FINALIZED
    assert (s.end_info.reason, s.end_info.code) == (pb.END_REASON_CLIENT_END, grpc.StatusCode.OK)


def test_ending_waits_for_the_frame_in_flight_before_finalizing():
    s = _session()
    s.offer(_frame(0))
    f0 = s.take()
    assert s.end(pb.END_REASON_CANCELLED, grpc.StatusCode.CANCELLED, "gone")
    assert s.state is SessionState.ENDED and s.stream.closes == 0  # the worker still holds frame 0
    assert not s.end(pb.END_REASON_ERROR, grpc.StatusCode.INTERNAL, "again")  # idempotent
    s.complete(Outcome(f0, _Result(), 0.0, 0.0, 1))
    assert s.state is SessionState.FINALIZED and s.stream.closes == 1
    assert s.end_info.reason == pb.END_REASON_CANCELLED and s.counters.processed == 0


def test_invalid_transitions_raise():
    s = _session()
    s.end(pb.END_REASON_CANCELLED, grpc.StatusCode.CANCELLED, "gone")
    assert s.state is SessionState.FINALIZED
    for state in (SessionState.ACTIVE, SessionState.DRAINING, SessionState.ENDED):
        with pytest.raises(InvalidTransition):
            with s._cond:
                s._to(state)
    s.start_drain()  # events after the end change nothing
    s.finish_input()
    assert s.state is SessionState.FINALIZED


# ---------------------------------------------------------------- bounded drop notices
def test_a_drop_oldest_client_that_never_reads_holds_a_bounded_outbox():
    s = _session(max_pending=2, backpressure=pb.BACKPRESSURE_POLICY_DROP_OLDEST)
    # the worker ran two frames whose results nobody reads: it takes no more (results bounded)
    for seq in (0, 1):
        s.offer(_frame(seq))
        f = s.take()
        s.complete(Outcome(f, _Result(), 0.0, 0.0, 1))
    assert s.take() is None
    n = 10_000
    for seq in range(2, 2 + n):
        assert s.offer(_frame(seq))
    assert len(s.outbox) <= 2 * s.max_pending + 1, f"{len(s.outbox)} messages held for an unread client"
    notices = [m.dropped for m in s.outbox.snapshot() if not isinstance(m, Outcome)]
    covered = [seq for d in notices for seq in range(dropped_range(d)[0], dropped_range(d)[1] + 1)]
    assert covered == list(range(2, 2 + n - 2))  # every dropped frame, in order, exactly once
    assert sum(max(d.count, 1) for d in notices) == s.counters.dropped == n - 2
    assert s.pending == 2  # the two newest wait for the client to read


def test_drops_behind_the_frame_in_flight_are_coalesced_and_reported_after_its_result():
    s = _session(max_pending=1, backpressure=pb.BACKPRESSURE_POLICY_DROP_OLDEST)
    s.offer(_frame(0))
    f0 = s.take()
    for seq in range(1, 6):  # 1..4 pushed out of the one-frame queue while 0 runs
        s.offer(_frame(seq))
    s.complete(Outcome(f0, _Result(), 0.0, 0.0, 1))
    items = s.outbox.snapshot()
    assert isinstance(items[0], Outcome) and items[0].frame.sequence_number == 0
    (notice,) = [m.dropped for m in items[1:]]
    assert dropped_range(notice) == (1, 4) and notice.count == 4 and notice.reason == pb.DROP_REASON_QUEUE_FULL


# ---------------------------------------------------------------- fair rounds
class _Ready:
    def __init__(self, name: str) -> None:
        self.id = name
        self.ready = True
        self.served: list[int] = []
        self.round = -1

    def take(self) -> PendingFrame | None:
        if not self.ready:
            return None
        self.served.append(self.round)
        return _frame(len(self.served))


def _run_rounds(gatherer: RoundRobin, sessions: list[_Ready], rounds: int) -> list[int]:
    sizes = []
    for r in range(rounds):
        for s in sessions:
            s.round = r
        sizes.append(len(gatherer.gather(sessions)))
    return sizes


@pytest.mark.parametrize("n, batch", [(64, 8), (10, 3), (5, 8), (9, 1)])
def test_every_ready_session_gets_a_frame_within_ceil_n_over_batch_rounds(n, batch):
    sessions = [_Ready(f"s{i}") for i in range(n)]
    bound = math.ceil(n / batch)
    sizes = _run_rounds(RoundRobin(batch), sessions, 5 * bound)
    assert all(size == min(n, batch) for size in sizes)  # full batches: nobody is skipped for nothing
    for s in sessions:
        gaps = [b - a for a, b in zip([-1, *s.served], s.served, strict=False)]
        assert s.served and s.served[0] < bound and max(gaps) <= bound, (s.id, s.served)
        assert len(set(s.served)) == len(s.served)  # at most one frame per session per round


def test_fair_rounds_hold_when_some_sessions_are_idle_and_sessions_come_and_go():
    sessions = [_Ready(f"s{i}") for i in range(12)]
    for s in sessions[::3]:
        s.ready = False  # idle sessions take nothing and cost no slot
    gatherer = RoundRobin(4)
    _run_rounds(gatherer, sessions, 2)
    sessions = sessions[2:] + [_Ready("new")]  # two leave, one joins
    for s in sessions:
        s.served.clear()
    ready = [s for s in sessions if s.ready]
    bound = math.ceil(len(ready) / 4)
    _run_rounds(gatherer, sessions, 4 * bound)
    for s in ready:
        gaps = [b - a for a, b in zip([-1, *s.served], s.served, strict=False)]
        assert max(gaps) <= bound + 1, (s.id, s.served)  # one round of slack for the change of the list
    for s in sessions:
        if not s.ready:
            assert not s.served
