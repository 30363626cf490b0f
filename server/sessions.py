"""Sessions: one per gRPC stream, holding its spec, reservation, library session, frame queue
and the queue of messages going back to the client.

Threads that touch a session: its gRPC handler (drains `outbox`), its reader (decodes frames and
`offer`s them), the worker (`take` / `complete`), the reaper (idle timeouts) and drain. The
session's lock orders them. Its lifecycle is one `SessionState`, changed only by `_to` (an invalid
transition raises): `end()` is idempotent, and the session's resources (library caches, ledger
reservation) are freed exactly once, when it has ended and the worker no longer holds a frame of it.
"""

from __future__ import annotations

import enum
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import grpc

from xstreamvggt import wire
from xstreamvggt.cache.config import CacheConfig
from xstreamvggt.v1 import reconstruction_pb2 as pb

if TYPE_CHECKING:
    import torch

    from xstreamvggt.session import FrameResult, StreamingSession

    from .metrics import Metrics
    from .sizing import Reservation

log = logging.getLogger("xstreamvggt.server")


class SessionState(enum.Enum):
    """Where a server session is in its life.

    ACTIVE -> INPUT_DONE (the client closed its side) -> ENDED -> FINALIZED
    ACTIVE | INPUT_DONE -> DRAINING (the server shuts down; a drain is reported as a drain
    whatever the client's half-close state) -> ENDED
    ACTIVE | INPUT_DONE -> DETACHED (a resumable session's stream broke before its final status:
    queued frames still run, their results wait in the bounded outbox; a closed session does not
    complete while detached) -> the state it left (a new stream resumed it) | DRAINING | ENDED (its
    resume window passed, idle timeout)
    any live state -> ENDED (cancel, error, idle timeout); ENDED -> FINALIZED once the worker holds
    no frame of the session (resources freed, the final status queued).
    """

    ACTIVE = "active"  # taking frames
    INPUT_DONE = "input_done"  # no more frames will come: finish the queued ones, then end CLIENT_END
    DRAINING = "draining"  # the server drains: take no new frames, finish the queued ones, then end DRAIN
    DETACHED = "detached"  # no stream: kept for the resume window, queued frames still run
    ENDED = "ended"  # `end_info` is set; nothing more runs
    FINALIZED = "finalized"  # resources freed, final status in the outbox

    @property
    def live(self) -> bool:
        return self in _LIVE


_LIVE = frozenset({SessionState.ACTIVE, SessionState.INPUT_DONE, SessionState.DRAINING, SessionState.DETACHED})
_TRANSITIONS: dict[SessionState, frozenset[SessionState]] = {
    SessionState.ACTIVE: frozenset({SessionState.INPUT_DONE, SessionState.DRAINING, SessionState.ENDED,
                                    SessionState.DETACHED}),
    SessionState.DETACHED: frozenset({SessionState.ACTIVE, SessionState.INPUT_DONE, SessionState.DRAINING,
                                      SessionState.ENDED}),
    SessionState.INPUT_DONE: frozenset({SessionState.DRAINING, SessionState.ENDED, SessionState.DETACHED}),
    SessionState.DRAINING: frozenset({SessionState.ENDED}),
    SessionState.ENDED: frozenset({SessionState.FINALIZED}),
    SessionState.FINALIZED: frozenset(),
}


class InvalidTransition(RuntimeError):
    """A session was asked to move to a state it cannot reach from its current one (a server bug)."""


@dataclass(frozen=True)
class SessionSpec:
    """A validated `SessionOpen` with the server's defaults filled in."""

    cache: CacheConfig
    max_frames: int  # 0 = unlimited
    outputs: tuple[pb.Output, ...]  # sorted
    precision: pb.Precision  # PRECISION_FLOAT32 or PRECISION_FLOAT16
    label: str
    frame_hw: tuple[int, int]
    input_hw: tuple[int, int]
    resize_mode: str  # crop | pad | none
    target_size: int
    backpressure: pb.BackpressurePolicy  # WAIT or DROP_OLDEST
    wait_for_admission: bool
    admission_timeout_s: float


@dataclass
class PendingFrame:
    """A decoded frame waiting for the model."""

    sequence_number: int
    client_timestamp_us: int
    image: torch.Tensor  # [3, H, W] float32 in [0, 1]
    arrived: float  # time.monotonic()


@dataclass
class Outcome:
    """A library `FrameResult` with the server-side timings, queued for the handler to encode."""

    frame: PendingFrame
    result: FrameResult
    queue_seconds: float
    compute_seconds: float
    batch_size: int


@dataclass(frozen=True)
class ResumeTicket:
    """What a resumable session keeps to recognise its resume token: a hash of the token (never
    the token), the identity that opened it (`auth.client_identity`) and its resume window."""

    token_hash: str
    identity: str
    window_s: float


@dataclass
class EndInfo:
    reason: pb.EndReason
    code: grpc.StatusCode
    message: str
    resumable: bool = False  # a drained session saved to the snapshot store


@dataclass
class Counters:
    received: int = 0
    processed: int = 0
    dropped: int = 0


OutboxItem = Outcome | pb.ServerMessage


def _coalesce(tail: OutboxItem | None, notice: pb.FrameDropped) -> bool:
    """Merge `notice` into `tail` if that is a drop notice of the same reason; True if merged.

    Consecutive drops with no result between them are consecutive frames of the session, so one
    notice [first_sequence_number, sequence_number] with a count says the same as one per frame."""
    if not isinstance(tail, pb.ServerMessage) or tail.WhichOneof("kind") != "dropped":
        return False
    held = tail.dropped
    if held.reason != notice.reason:
        return False
    if held.count <= 1:
        held.first_sequence_number = held.sequence_number
        held.count = 1
    held.count += max(notice.count, 1)
    held.sequence_number = notice.sequence_number
    held.message = f"{held.count} frames dropped: {notice.message}"
    return True


class Outbox:
    """The messages going back to the client, in order: results (at most `max_pending` unread, see
    `ServerSession.take`), drop notices (coalesced while unread, so a client that never reads
    holds a bounded number of them) and the final status."""

    def __init__(self) -> None:
        self._items: deque[OutboxItem] = deque()
        self._cond = threading.Condition()

    def put(self, item: OutboxItem) -> None:
        with self._cond:
            self._items.append(item)
            self._cond.notify()

    def put_drop(self, notice: pb.FrameDropped) -> None:
        with self._cond:
            if not _coalesce(self._items[-1] if self._items else None, notice):
                self._items.append(pb.ServerMessage(dropped=notice))
            self._cond.notify()

    def get(self, timeout: float | None = None, stop: Callable[[], bool] | None = None) -> OutboxItem | None:
        """The oldest message, waiting for one (raises TimeoutError after `timeout` seconds).
        With `stop`: None as soon as stop() is true (checked before taking a message; `wake`
        re-checks it), so a stream that lost its session takes nothing more."""
        with self._cond:
            if not self._cond.wait_for(lambda: bool(self._items) or (stop is not None and stop()), timeout):
                raise TimeoutError("no message")
            if stop is not None and stop():
                return None
            return self._items.popleft()

    def put_front(self, items: list[OutboxItem]) -> None:
        """Put `items` (oldest first) before every waiting message (results replayed on resume)."""
        with self._cond:
            self._items.extendleft(reversed(items))
            self._cond.notify_all()

    def wake(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def empty(self) -> bool:
        with self._cond:
            return not self._items

    def snapshot(self) -> list[OutboxItem]:
        """The messages waiting, oldest first (for gauges and tests)."""
        with self._cond:
            return list(self._items)

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


class ServerSession:
    """One admitted stream: its state, frame queue and outbox."""

    def __init__(self, session_id: str, spec: SessionSpec, reservation: Reservation | None,
                 stream: StreamingSession, max_pending: int, metrics: Metrics,
                 on_finalize: Callable[[ServerSession], None], wake_worker: Callable[[], None]) -> None:
        self.id = session_id
        self.spec = spec
        self.reservation = reservation
        self.stream = stream
        self.max_pending = max_pending
        self.metrics = metrics
        self.counters = Counters()
        self.outbox = Outbox()
        self.started = time.monotonic()
        self.last_activity = self.started
        self.last_sequence: int | None = None
        self.cache_bytes = 0  # after the last step (for the in-use gauge)
        self.end_info: EndInfo | None = None
        self._state = SessionState.ACTIVE
        self._frames: deque[PendingFrame] = deque()
        self._cond = threading.Condition()
        self._in_flight: PendingFrame | None = None  # the frame the worker holds
        self._decoding = False  # the reader holds a frame it is decoding (or waiting to decode)
        self._held_drops: list[pb.ServerMessage] = []  # drop notices waiting for the frame in flight (order)
        self._undelivered = 0  # results in `outbox` not yet handed to gRPC (bounded by max_pending)
        self._dropped_at_end = 0
        self._on_finalize = on_finalize
        self._wake_worker = wake_worker
        # resume (see server/resume.py): which stream the session is attached to now, the results
        # that stream took from the outbox (replayed on resume if the client did not get them)
        self.resume: ResumeTicket | None = None
        self.attachment = 0  # bumped on every detach and resume: an older stream's pump and reader stop
        self.reader: threading.Thread | None = None  # the attached stream's reader thread
        self.detached_at: float | None = None  # time.monotonic() of the detach
        self._resume_to = SessionState.ACTIVE  # the state a resume returns to (ACTIVE or INPUT_DONE)
        self._sent: deque[Outcome] = deque()  # the last results taken by a stream, oldest first
        self._evicted: tuple[int, int] | None = None  # (frame_index, sequence_number) of the last one let go
        # rolling restarts: the SessionOpen this session was opened with, the last result made, and
        # the hook that saves the session to the snapshot store when a drain finishes it (True: saved)
        self.open_request = b""
        self.last_result: tuple[int, int] | None = None  # (frame_index, sequence_number)
        self.on_drained: Callable[[ServerSession], bool] | None = None
        self._last_kept_seq: int | None = None  # sequence number of the last frame queued or dropped

    # ---- state ----
    @property
    def state(self) -> SessionState:
        return self._state

    def _to(self, new: SessionState) -> None:
        # lock held: the one place the state changes
        if new not in _TRANSITIONS[self._state]:
            raise InvalidTransition(f"session {self.id}: {self._state.value} -> {new.value}")
        self._state = new

    @property
    def ended(self) -> bool:
        return not self._state.live

    @property
    def pending(self) -> int:
        return len(self._frames)

    @property
    def frames_dropped(self) -> int:
        """Frames that got no result: reported drops plus the queue discarded when it ended."""
        return self.counters.dropped + self._dropped_at_end

    # ---- reader side ----
    def offer(self, frame: PendingFrame) -> bool:
        """Queue a frame, applying the backpressure policy. Returns False if the session ended."""
        with self._cond:
            self.last_activity = time.monotonic()
            if self.ended:
                return False
            if self._state is SessionState.DRAINING:
                self._refuse_in_drain(frame)
                return True
            if self.spec.backpressure == pb.BACKPRESSURE_POLICY_DROP_OLDEST:
                while len(self._frames) >= self.max_pending:
                    oldest = self._frames.popleft()
                    self._drop(oldest, pb.DROP_REASON_QUEUE_FULL,
                               f"frame queue full ({self.max_pending}); oldest frame dropped")
            else:  # WAIT: block the reader, so gRPC flow control slows the client
                while len(self._frames) >= self.max_pending and self._state in (SessionState.ACTIVE,
                                                                                SessionState.INPUT_DONE):
                    self._cond.wait(0.5)
                if self.ended:
                    return False
                if self.state is SessionState.DRAINING:  # re-read: a drain may have come while waiting
                    self._refuse_in_drain(frame)
                    return True
            self._last_kept_seq = frame.sequence_number
            self._frames.append(frame)
        self._wake_worker()
        return True

    def begin_decode(self) -> None:
        """The reader took a frame and decodes it (or waits for a decode slot): the session is
        not idle until `end_decode`, however long that takes (the server's time, not the client's)."""
        with self._cond:
            self._decoding = True
            self.last_activity = time.monotonic()

    def end_decode(self) -> None:
        with self._cond:
            self._decoding = False
            self.last_activity = time.monotonic()

    def _refuse_in_drain(self, frame: PendingFrame) -> None:
        # lock held. A session the drain will save forgets the frame (it was not received: the client
        # resends it after resuming elsewhere); any other reports it dropped.
        if self.resume is not None and self.on_drained is not None:
            self.counters.received -= 1
            self.last_sequence = self._last_kept_seq
            return
        self._last_kept_seq = frame.sequence_number
        self._drop(frame, pb.DROP_REASON_DRAINING, "the server is draining; frame not processed")

    def _drop(self, frame: PendingFrame, reason: pb.DropReason, message: str) -> None:
        # lock held
        self.counters.dropped += 1
        self.metrics.frames_dropped.inc()
        notice = pb.FrameDropped(sequence_number=frame.sequence_number, reason=reason, message=message)
        if self._in_flight is not None:  # an earlier frame is in the model: report this one after its result
            if not _coalesce(self._held_drops[-1] if self._held_drops else None, notice):
                self._held_drops.append(pb.ServerMessage(dropped=notice))
        else:
            self.outbox.put_drop(notice)

    def _release_drops(self) -> None:
        # lock held; the frame in flight is done (its result, if any, is in the outbox). Not merged
        # with the outbox's tail: the frame in flight lies between (one notice per frame in flight).
        for held in self._held_drops:
            self.outbox.put(held)
        self._held_drops.clear()

    def finish_input(self) -> None:
        """The client sent SessionClose or half-closed: end once the queued frames are done (a
        drain under way stays a drain)."""
        with self._cond:
            if self._state is SessionState.ACTIVE:
                self._to(SessionState.INPUT_DONE)
                self._maybe_complete()

    def start_drain(self) -> None:
        """Server shutdown: take no new frames, finish the queued ones, then end with DRAIN."""
        with self._cond:
            if self._state in (SessionState.ACTIVE, SessionState.INPUT_DONE, SessionState.DETACHED):
                if self._state is SessionState.DETACHED:
                    self._set_detached(False)
                self._to(SessionState.DRAINING)
                self._cond.notify_all()
                self._maybe_complete()

    def _maybe_complete(self) -> None:
        # lock held: a closing session whose last frame is done ends
        if self._in_flight is not None or self._frames:
            return
        if self._state is SessionState.INPUT_DONE:
            self._end_locked(pb.END_REASON_CLIENT_END, grpc.StatusCode.OK, "session closed by the client")
        elif self._state is SessionState.DRAINING:
            saved = False
            if self.resume is not None and self.on_drained is not None:
                try:
                    saved = self.on_drained(self)
                except Exception:  # a store that fails must not keep the session from ending
                    log.exception("saving session %s to the snapshot store failed", self.id)
            self._end_locked(pb.END_REASON_DRAIN, grpc.StatusCode.UNAVAILABLE,
                             "the server is shutting down; the session was saved to the snapshot store: a reconnect "
                             "with its resume token to any replica sharing the store continues it"
                             if saved else "the server is shutting down; reconnect to continue", resumable=saved)

    # ---- worker side ----
    def take(self) -> PendingFrame | None:
        """The oldest queued frame, now in flight; None if nothing to do, or if `max_pending`
        results still wait for a client that is not reading them (so an unread stream backs up
        into its bounded frame queue, not into unbounded result arrays)."""
        with self._cond:
            if (self.ended or self._in_flight is not None or not self._frames
                    or self._undelivered >= self.max_pending):
                return None
            self._in_flight = self._frames.popleft()
            self._cond.notify_all()  # room for a waiting reader
            return self._in_flight

    def complete(self, outcome: Outcome | None) -> None:
        """The worker is done with the frame from `take` (outcome None: it failed)."""
        with self._cond:
            self._in_flight = None
            if outcome is not None and not self.ended:
                self.counters.processed += 1
                self.last_result = (self.counters.processed - 1, outcome.frame.sequence_number)  # frame_index
                self.cache_bytes = int(outcome.result.cache_bytes)
                self._undelivered += 1
                self.outbox.put(outcome)
            self._release_drops()
            if not self.ended:
                self._maybe_complete()
            self._maybe_finalize()

    # ---- handler side ----
    def delivered(self) -> None:
        """The handler handed one result from `outbox` to gRPC: the worker may run another frame."""
        with self._cond:
            self._undelivered -= 1
            self.last_activity = time.monotonic()
        self._wake_worker()

    # ---- detach and resume ----
    def attached_to(self, attachment: int) -> bool:
        """Whether the stream that attached as `attachment` still owns the session."""
        return self.attachment == attachment

    def took(self, outcome: Outcome, replay_frames: int) -> None:
        """The pump took `outcome` from the outbox: keep it (the last `replay_frames`) for a resume."""
        with self._cond:
            if self._sent and outcome.result.frame_index <= self._sent[-1].result.frame_index:
                return  # a replayed result: kept already
            self._sent.append(outcome)
            while len(self._sent) > replay_frames:
                old = self._sent.popleft()
                self._evicted = (int(old.result.frame_index), old.frame.sequence_number)

    def _set_detached(self, detached: bool) -> None:
        # lock held: the one place the detached gauge moves
        if detached:
            self.detached_at = time.monotonic()
            self.metrics.sessions_detached.inc()
        else:
            self.detached_at = None
            self.metrics.sessions_detached.dec()

    def stream_broke(self, attachment: int) -> None:
        """The stream `attachment` broke (or was cancelled) before the session's final status: a
        resumable session detaches for its window, any other ends with CANCELLED."""
        with self._cond:
            if attachment != self.attachment or self.ended or self._state is SessionState.DETACHED:
                return
            if self.resume is not None and self._state in (SessionState.ACTIVE, SessionState.INPUT_DONE):
                self._resume_to = self._state
                self._to(SessionState.DETACHED)
                self._set_detached(True)
                self.attachment += 1
                self._cond.notify_all()
                self.outbox.wake()
                return
            self._end_locked(pb.END_REASON_CANCELLED, grpc.StatusCode.CANCELLED,
                             "the client cancelled or disconnected")

    def restored(self, counters: Counters, last_sequence: int | None, last_result: tuple[int, int] | None,
                 next_frame_index: int) -> None:
        """A session rebuilt from the snapshot store goes on where its drained replica stopped; the
        results the client lacks were sent (or lost) there: report them as RESULT_LOST."""
        with self._cond:
            self.counters = counters
            self.last_sequence = self._last_kept_seq = last_sequence
            self.last_result = last_result
            if last_result is not None and next_frame_index <= last_result[0]:
                lost = last_result[0] - next_frame_index + 1
                self.outbox.put(pb.ServerMessage(dropped=pb.FrameDropped(
                    sequence_number=last_result[1], first_sequence_number=0, count=lost,
                    reason=pb.DROP_REASON_RESULT_LOST,
                    message=f"{lost} results were lost with the drained server's stream")))

    def end_if_expired(self) -> bool:
        """End a detached session whose resume window has passed."""
        with self._cond:
            if (self._state is not SessionState.DETACHED or self.resume is None or self.detached_at is None
                    or time.monotonic() - self.detached_at <= self.resume.window_s):
                return False
            return self._end_locked(pb.END_REASON_CANCELLED, grpc.StatusCode.CANCELLED,
                                    f"the stream broke and no client resumed the session within "
                                    f"{self.resume.window_s:g} s (resume window)")

    def reattach(self, next_frame_index: int) -> int:
        """A new stream resumes the DETACHED session (see `ResumeTicket`): it becomes ACTIVE under
        a new attachment number (returned). The results the old stream took from the outbox with
        frame_index >= `next_frame_index` go out again first; those the session no longer keeps
        are reported as one FrameDropped (RESULT_LOST). Raises InvalidTransition if not detached."""
        with self._cond:
            if self._state is not SessionState.DETACHED:
                raise InvalidTransition(f"session {self.id}: {self._state.value} cannot be resumed")
            self._to(self._resume_to)
            self._set_detached(False)
            self.attachment += 1
            self.last_activity = time.monotonic()
            replay: list[OutboxItem] = [o for o in self._sent if o.result.frame_index >= next_frame_index]
            if self._evicted is not None and next_frame_index <= self._evicted[0]:
                lost = self._evicted[0] - next_frame_index + 1
                # every frame the client sent up to the last lost one and holds no answer for
                replay.insert(0, pb.ServerMessage(dropped=pb.FrameDropped(
                    sequence_number=self._evicted[1], first_sequence_number=0, count=lost,
                    reason=pb.DROP_REASON_RESULT_LOST,
                    message=f"{lost} results were lost with the broken stream and are no longer kept")))
            self._undelivered += sum(isinstance(o, Outcome) for o in replay)
            self.outbox.put_front(replay)
            self._cond.notify_all()
            self._maybe_complete()  # a closed session whose frames finished while detached ends now
            return self.attachment

    # ---- ending ----
    def end(self, reason: pb.EndReason, code: grpc.StatusCode, message: str) -> bool:
        """End the session (idempotent). Returns True if this call ended it."""
        with self._cond:
            return self._end_locked(reason, code, message)

    def end_if_idle(self, idle_timeout_s: float) -> bool:
        """End with IDLE_TIMEOUT if the client made no progress (sent no frame, read no result)
        for `idle_timeout_s` while the session waits on it: nothing queued, or its queue held
        back by unread results. Frames waiting for a busy worker, or being decoded, are not the
        client's fault."""
        with self._cond:
            waits_on_client = not self._frames or self._undelivered >= self.max_pending
            if (self._in_flight is not None or self._decoding or not waits_on_client
                    or time.monotonic() - self.last_activity <= idle_timeout_s):
                return False
            return self._end_locked(pb.END_REASON_IDLE_TIMEOUT, grpc.StatusCode.DEADLINE_EXCEEDED,
                                    f"no frame sent or result read for {idle_timeout_s:g} s (idle timeout)")

    def _end_locked(self, reason: pb.EndReason, code: grpc.StatusCode, message: str,
                    resumable: bool = False) -> bool:
        if self.ended:
            return False
        if self._state is SessionState.DETACHED:
            self._set_detached(False)
        self._to(SessionState.ENDED)
        self.end_info = EndInfo(reason, code, message, resumable)
        self._dropped_at_end = len(self._frames)
        self._frames.clear()  # frames of a failed or cancelled session are never run
        self._cond.notify_all()
        self.metrics.ended(wire.END_REASONS.label(reason))
        self._maybe_finalize()
        return True

    def _maybe_finalize(self) -> None:
        # lock held: free resources once ended and not in use by the worker; the final status
        # goes out only after that, so a client that saw it can count on the memory being back
        if self._state is not SessionState.ENDED or self._in_flight is not None:
            return
        self._to(SessionState.FINALIZED)
        self._release_drops()
        try:
            self.stream.close()
        except Exception:  # a broken cache must not keep the reservation
            log.exception("closing session %s failed", self.id)
        self.cache_bytes = 0
        self._sent.clear()
        self._on_finalize(self)
        info = self.end_info
        assert info is not None
        self.outbox.put(pb.ServerMessage(status=pb.SessionStatus(
            reason=info.reason, code=info.code.value[0], message=info.message,
            frames_received=self.counters.received, frames_processed=self.counters.processed,
            frames_dropped=self.frames_dropped, resumable=info.resumable)))


class SessionRegistry:
    """The admitted sessions in admission order, and the worker's wake-up signal."""

    def __init__(self) -> None:
        self._sessions: dict[str, ServerSession] = {}
        self._lock = threading.Lock()
        self._work = threading.Condition()
        self._work_flag = False
        self._draining = False

    def add(self, session: ServerSession) -> None:
        with self._lock:
            self._sessions[session.id] = session
            draining = self._draining
        if draining:  # admitted just before the drain began, registered just after
            session.start_drain()

    def remove(self, session: ServerSession) -> None:
        with self._lock:
            self._sessions.pop(session.id, None)
        self.wake()

    def snapshot(self) -> list[ServerSession]:
        with self._lock:
            return list(self._sessions.values())

    def __len__(self) -> int:
        with self._lock:
            return len(self._sessions)

    def pending_frames(self) -> int:
        return sum(s.pending for s in self.snapshot())

    def cache_bytes_in_use(self) -> int:
        return sum(s.cache_bytes for s in self.snapshot())

    def wake(self) -> None:
        with self._work:
            self._work_flag = True
            self._work.notify_all()

    def wait_for_work(self, timeout: float) -> None:
        with self._work:
            if not self._work_flag:
                self._work.wait(timeout)
            self._work_flag = False

    def reap_idle(self, idle_timeout_s: float) -> int:
        """End sessions that got no frame for `idle_timeout_s` and have nothing in flight, and
        detached ones whose resume window has passed."""
        ended = sum(s.end_if_expired() for s in self.snapshot())
        if idle_timeout_s <= 0:
            return ended
        return ended + sum(s.end_if_idle(idle_timeout_s) for s in self.snapshot())

    def find(self, session_id: str) -> ServerSession | None:
        with self._lock:
            return self._sessions.get(session_id)

    def drain(self) -> None:
        with self._lock:
            self._draining = True
        for s in self.snapshot():
            s.start_drain()
