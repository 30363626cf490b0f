"""Server session lifecycle races without a model: every way a session ends frees it exactly once, and a
session that joins the registry while the server drains is drained too."""

from __future__ import annotations

import random
import threading
import time

import grpc
import torch

from xstreamvggt.v1 import reconstruction_pb2 as pb
from xstreamvggt_client.wire import dropped_range
from xstreamvggt_server.admission import AdmissionController, Ledger
from xstreamvggt_server.metrics import Metrics
from xstreamvggt_server.sessions import Outcome, PendingFrame, ServerSession, SessionRegistry, SessionSpec


class _Stream:
    def __init__(self) -> None:
        self.closes = 0

    def close(self) -> None:
        self.closes += 1


class _Result:
    cache_bytes = 123


def _spec(backpressure=pb.BACKPRESSURE_POLICY_WAIT) -> SessionSpec:
    return SessionSpec(cache=None, max_frames=0, outputs=(), precision=pb.PRECISION_FLOAT32, label="",
                       frame_hw=(14, 14), input_hw=(14, 14), resize_mode="none", target_size=14,
                       backpressure=backpressure, wait_for_admission=False, admission_timeout_s=0)


def _frame(seq: int) -> PendingFrame:
    return PendingFrame(seq, 0, torch.zeros(3, 14, 14), time.monotonic())


def _statuses(session: ServerSession) -> list:
    out = []
    while not session.outbox.empty():
        item = session.outbox.get()
        if not isinstance(item, Outcome) and item.WhichOneof("kind") == "status":
            out.append(item.status)
    return out


def test_a_session_added_after_drain_started_is_drained():
    registry, metrics = SessionRegistry(), Metrics()
    registry.drain()  # SIGTERM lands between this session's admission and its registration
    ended = []
    s = ServerSession("late", _spec(), None, _Stream(), 4, metrics, on_finalize=ended.append, wake_worker=lambda: None)
    registry.add(s)
    # nothing queued: it ends with DRAIN at once, frees itself, and takes no frame
    assert s.ended and s.end_info.reason == pb.END_REASON_DRAIN and ended == [s]
    assert not s.offer(_frame(0)) and s.take() is None
    assert [st.reason for st in _statuses(s)] == [pb.END_REASON_DRAIN]


def test_every_ending_path_frees_the_session_exactly_once_under_races():
    rng = random.Random(7)
    metrics = Metrics()
    ledger = Ledger(10_000)
    admission = AdmissionController(ledger, max_sessions=64, queue_size=0)
    for trial in range(60):
        key = f"s{trial}"
        admission.admit(key, 100)
        freed = []
        stream = _Stream()

        def finalize(session, key=key):
            freed.append(admission.release(key))

        s = ServerSession(key, _spec(rng.choice([pb.BACKPRESSURE_POLICY_WAIT, pb.BACKPRESSURE_POLICY_DROP_OLDEST])),
                    None, stream, 2, metrics, on_finalize=finalize, wake_worker=lambda: None)
        for i in range(rng.randrange(3)):
            s.offer(_frame(i))

        def worker():
            f = s.take()
            if f is not None:
                time.sleep(rng.random() * 0.002)
                s.complete(Outcome(f, _Result(), 0.0, 0.0, 1) if rng.random() < 0.7 else None)

        enders = [
            worker,
            lambda: s.end(pb.END_REASON_CANCELLED, grpc.StatusCode.CANCELLED, "cancel"),
            lambda: s.end(pb.END_REASON_ERROR, grpc.StatusCode.INVALID_ARGUMENT, "bad frame"),
            lambda: s.end_if_idle(0.0),
            s.start_drain,
            s.finish_input,
        ]
        threads = [threading.Thread(target=rng.choice(enders)) for _ in range(6)] + [threading.Thread(target=worker)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(5)
        if not s.ended:  # nothing ended it in this draw: a cancel always does
            s.end(pb.END_REASON_CANCELLED, grpc.StatusCode.CANCELLED, "cancel")
        worker()
        assert freed == [100], f"trial {trial}: released {freed}"
        assert stream.closes == 1 and s.cache_bytes == 0
        assert len(_statuses(s)) == 1, f"trial {trial}: not exactly one final status"
    assert ledger.reserved == 0 and admission.active == 0


class _StepStream(_Stream):
    """A library session stand-in whose `step` fails for the frames in `bad`."""

    def __init__(self, bad=()) -> None:
        super().__init__()
        self.bad = set(bad)
        self.steps = 0

    def step(self, image):
        self.steps += 1
        if self.steps in self.bad:
            raise RuntimeError("CUDA error: an illegal memory access")
        return _Result()


def test_a_failed_forward_pass_ends_its_sessions_once_and_the_worker_carries_on():
    from xstreamvggt_server.worker import BatchingWorker

    registry, metrics = SessionRegistry(), Metrics()
    admission = AdmissionController(Ledger(10_000), max_sessions=8, queue_size=0)
    released: dict[str, list] = {}

    def make(key, stream, queued=0):
        admission.admit(key, 1000)
        released[key] = []
        s = ServerSession(key, _spec(), None, stream, 4, metrics,
                    on_finalize=lambda s: (released[s.id].append(admission.release(s.id)), registry.remove(s)),
                    wake_worker=registry.wake)
        for i in range(queued):  # queued before the worker can see the session
            s._frames.append(_frame(i))
        registry.add(s)
        return s

    calls = []

    def step_many(streams, images):
        calls.append(len(streams))
        raise RuntimeError("batched step failed")

    # both sessions are there when the worker starts: one batch of two, which fails
    a, b = make("a", _StepStream(), queued=1), make("b", _StepStream(), queued=1)
    worker = BatchingWorker(None, registry, metrics, batching=True, max_batch_size=8, step_many=step_many)
    worker.start()
    try:
        deadline = time.monotonic() + 5
        while not (a.ended and b.ended and not registry.snapshot()):
            assert time.monotonic() < deadline
            time.sleep(0.01)
        for s in (a, b):
            assert s.end_info.reason == pb.END_REASON_ERROR and s.end_info.code == grpc.StatusCode.INTERNAL
            assert "batched step failed" in s.end_info.message
            assert [st.reason for st in _statuses(s)] == [pb.END_REASON_ERROR]
        # a single-session step that fails ends only that session; the next session is served
        c = make("c", _StepStream(bad={1}))
        c.offer(_frame(0))
        d = make("d", _StepStream())
        deadline = time.monotonic() + 5
        while not c.ended:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        for i in range(3):
            d.offer(_frame(i))
        while d.counters.processed < 3:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        assert worker.alive and not d.ended
        d.end(pb.END_REASON_CLIENT_END, grpc.StatusCode.OK, "done")
    finally:
        worker.stop()
    assert calls and all(n == 2 for n in calls)
    assert {k: v for k, v in released.items()} == {"a": [1000], "b": [1000], "c": [1000], "d": [1000]}
    assert admission.ledger.reserved == 0
    assert metrics.sessions_ended.labels(reason="error")._value.get() == 3


def _outbox_sequence(session: ServerSession) -> list[tuple[str, int]]:
    out = []
    while not session.outbox.empty():
        item = session.outbox.get()
        if isinstance(item, Outcome):
            out.append(("result", item.frame.sequence_number))
        elif item.WhichOneof("kind") == "dropped":
            first, last = dropped_range(item.dropped)  # a coalesced notice stands for consecutive frames
            out.extend(("dropped", seq) for seq in range(first, last + 1))
    return out


def test_drop_oldest_reports_drops_in_sequence_order_after_the_frame_in_flight():
    s = ServerSession("s", _spec(pb.BACKPRESSURE_POLICY_DROP_OLDEST), None, _Stream(), 1, Metrics(),
                on_finalize=lambda s: None, wake_worker=lambda: None)
    s.offer(_frame(0))
    f0 = s.take()  # frame 0 is in the model
    for seq in (1, 2, 3):  # 1 and 2 are pushed out of the one-frame queue
        s.offer(_frame(seq))
    s.complete(Outcome(f0, _Result(), 0.0, 0.0, 1))
    s.delivered()  # the handler sent result 0
    f3 = s.take()
    s.offer(_frame(4))
    s.offer(_frame(5))  # pushes 4 out while 3 is in flight
    s.complete(Outcome(f3, _Result(), 0.0, 0.0, 1))
    got = _outbox_sequence(s)
    assert got == [("result", 0), ("dropped", 1), ("dropped", 2), ("result", 3), ("dropped", 4)]
    s.end(pb.END_REASON_CANCELLED, grpc.StatusCode.CANCELLED, "cancel")  # 5 was queued: counted at the end
    assert _statuses(s)[0].frames_dropped == 4 == s.frames_dropped  # the session_end log uses the same count
