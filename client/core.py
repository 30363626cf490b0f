"""What the blocking and the asyncio client share: construction, session state, message handling.

`XStreamClient` / `AsyncXStreamClient` differ only in how they wait (threads and a queue vs
`await`); everything that decides what a message or an error means lives here, once.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from dataclasses import replace
from typing import Any

import grpc

from xstreamvggt_client.channel import ChannelSettings
from xstreamvggt_client.errors import (
    ProtocolError,
    SessionDrained,
    SessionEnded,
    XStreamError,
    effective_status,
    from_rpc_error,
)
from xstreamvggt_client.retry import (
    RESUMABLE,
    OpenStats,
    ResumePolicy,
    RetryPolicy,
    classify_open_failure,
    resume_delay,
)
from xstreamvggt_client.v1 import reconstruction_pb2 as pb, reconstruction_pb2_grpc as pb_grpc
from xstreamvggt_client.wire import (
    DroppedFrame,
    SessionConfig,
    SessionEnd,
    SessionInfo,
    StreamResult,
    dropped_range,
    frame_message,
    frame_size_of,
)

log = logging.getLogger("xstreamvggt_client")

# Most seconds a session's `_abandon` (both clients) reads an abandoned call to its end before it cancels it
# (a server that reads nothing more then keeps a resumable session for its resume window, as after a cancel).
ABANDON_WAIT_S = 2.0


class ClientBase:
    """Channel, stub and retry policy of a client; `grpc_module` is `grpc` or `grpc.aio`."""

    grpc_module: Any = grpc

    def __init__(
        self,
        target: str,
        *,
        tls: bool = False,
        root_certificates=None,
        client_certificate=None,
        client_key=None,
        server_name: str | None = None,
        token: str | None = None,
        retry: RetryPolicy | None = None,
        max_message_bytes: int | None = None,
        resume: ResumePolicy | None = None,
    ) -> None:
        kw = {} if max_message_bytes is None else {"max_message_bytes": max_message_bytes}
        self.settings = ChannelSettings(
            target, tls, root_certificates, client_certificate, client_key, server_name, token, **kw
        )
        self.settings.validate()
        self.retry = retry or RetryPolicy()
        self.resume = resume or ResumePolicy()
        self._channel = self.settings.open_channel(self.grpc_module)
        self.stub = pb_grpc.ReconstructionStub(self._channel)
        self.closed = False  # close() was called: every call raises XStreamError (not grpc's ValueError)

    def _check_open(self) -> None:
        if self.closed:
            raise XStreamError("this client is closed (close() was called, or its `with` block ended): "
                               "make a new client to talk to the server")

    @staticmethod
    def _server_info_request(config: SessionConfig | None) -> pb.GetServerInfoRequest:
        return pb.GetServerInfoRequest(session=config.to_proto()) if config is not None else pb.GetServerInfoRequest()


def sized_config(config: SessionConfig | None, first_frame: Any) -> SessionConfig:
    """`config` (default: the server's defaults) with frame_size taken from the first frame when unset."""
    config = config or SessionConfig()
    return config if config.frame_size is not None else replace(config, frame_size=frame_size_of(first_frame))


class SessionStats:
    """Client-side counts and timings of one session (times from `time.monotonic()`, seconds)."""

    def __init__(self) -> None:
        self.open = OpenStats()
        self.sent = 0
        self.received = 0
        self.dropped: list[DroppedFrame] = []
        self.latencies_s: list[float] = []
        self.opened_at = float("nan")
        self.first_sent_at = float("nan")
        self.last_result_at = float("nan")
        self.reconnects = 0  # streams reopened with the resume token
        self.resent = 0  # frames sent again after a reconnect
        self.duplicates = 0  # results received twice (skipped)


class SessionCore:
    """State of one session and what each server message or call error means for it."""

    def __init__(self, client: ClientBase, config: SessionConfig, timeout: float | None) -> None:
        self.client = client
        self.config = config
        self.stats = SessionStats()
        self.end: SessionEnd | None = None
        self.info: SessionInfo | None = None
        if timeout is not None and not timeout > 0:
            raise ValueError(f"timeout must be > 0 seconds (None: no deadline), got {timeout}")
        self._deadline = None if timeout is None else time.monotonic() + timeout
        self._next_seq = 0
        self._sent_at: dict[int, float] = {}
        self._closed: bool = False
        self._finished: bool = False
        self._results_read = False  # results() started: a second call would find the stream consumed
        # resume: the token, the frames sent and not yet answered (oldest first, at most
        # `ResumePolicy.window_frames`), and the frame_index of the next result expected
        self.resume_policy: ResumePolicy = client.resume
        self.resume_token = ""
        self._unacked: OrderedDict[int, pb.ClientMessage] = OrderedDict()
        self._next_index = 0
        self._window = threading.Condition()

    # ---- opening ----
    def _open_message(self) -> pb.ClientMessage:
        m = self.config.to_proto()
        m.resumable = self.resume_policy.enabled
        return pb.ClientMessage(open=m)

    @property
    def resumable(self) -> bool:
        """Whether the server gave this session a resume token (and the policy allows reconnects)."""
        return bool(self.resume_token) and self.resume_policy.enabled

    def _resume_message(self) -> pb.ClientMessage:
        return pb.ClientMessage(open=pb.SessionOpen(resume_token=self.resume_token,
                                                    next_frame_index=self._next_index))

    def _resend_after(self, accepted: pb.SessionAccepted) -> list[pb.ClientMessage]:
        """The frames to send again on a resumed stream: those the server says it never received."""
        if not accepted.resumed:
            raise ProtocolError("expected a resumed SessionAccepted")
        last = accepted.last_sequence_number_received if accepted.frames_received else -1
        with self._window:
            frames = [m for seq, m in self._unacked.items() if seq > last]
        self.stats.reconnects += 1
        self.stats.resent += len(frames)
        self.end = None  # a drained session resumed on another replica goes on
        return frames

    def _should_reconnect(self, error: grpc.RpcError | None, cancelled_by_us: bool) -> bool:
        """Whether a broken stream is worth resuming: a transport error (not one we caused) before
        the server ended the session, or a drain (a server with a snapshot store keeps it)."""
        if not self.resumable or cancelled_by_us:
            return False
        if self.end is not None:  # the server ended it: only a drain that saved it goes on elsewhere
            return self.end.reason == "drain" and self.end.resumable
        code = error.code() if error is not None else None
        return code in RESUMABLE

    def _reconnect_delay(self, error: grpc.RpcError | None, attempt: int) -> float | None:
        """Seconds before reconnect `attempt` (0-based), None to give up (policy or deadline). Each wait
        is a warning on the `xstreamvggt_client` logger: without it a reconnecting session is silent."""
        delay = resume_delay(error, self.resume_policy, attempt)
        if delay is None or (self._deadline is not None and time.monotonic() + delay > self._deadline):
            return None
        # grpc.aio's AioRpcError is no grpc.Call, but has code() and details() as well
        code, details = getattr(error, "code", None), getattr(error, "details", None)
        why = f"{code().name}: {details()}" if callable(code) and callable(details) else "the stream broke"
        log.warning("session %s: %s; reconnecting in %.1f s (attempt %d of %d)",
                    self.info.session_id if self.info else "?", why, delay, attempt + 1,
                    self.resume_policy.max_attempts)
        return delay

    def _wait_for_window(self, finished) -> None:
        """Block until fewer than `window_frames` frames wait for an answer (or `finished()`)."""
        with self._window:
            while len(self._unacked) >= self.resume_policy.window_frames and not finished():
                self._window.wait(0.1)

    def _track(self, msg: pb.ClientMessage) -> None:
        """Keep a frame sent on a resumable session until its result or drop notice arrives."""
        with self._window:
            self._unacked[msg.frame.sequence_number] = msg

    def _answered(self, sequence_number: int) -> None:
        with self._window:
            if self._unacked.pop(sequence_number, None) is not None:
                self._window.notify_all()

    def _remaining_s(self) -> float | None:
        """Seconds left of the session's deadline (None = no deadline)."""
        return None if self._deadline is None else max(0.0, self._deadline - time.monotonic())

    def _retry_delay(self, error: grpc.RpcError, retry: int) -> float:
        """Seconds to wait before opening again after the failed open number `retry` (0-based);
        raises the matching XStreamError when the policy or the deadline says give up."""
        delay, exc = classify_open_failure(error, self.client.retry, self.stats.open, retry)
        if exc is not None:
            raise exc from None
        if self._deadline is not None and time.monotonic() + delay > self._deadline:
            raise from_rpc_error(error, "opening the session; the deadline leaves no time to retry") from None
        self.stats.open.retries += 1
        self.stats.open.waited_s += delay
        return delay

    def _accept(self, call, first: pb.ServerMessage) -> SessionInfo:
        """Check the server's first answer is SessionAccepted; cancel `call` otherwise."""
        if first.WhichOneof("kind") != "accepted":
            call.cancel()
            raise ProtocolError(f"expected SessionAccepted, got {first.WhichOneof('kind')}")
        self.stats.opened_at = time.monotonic()
        self.info = SessionInfo.from_proto(first.accepted)
        self.resume_token = first.accepted.resume_token
        return self.info

    # ---- frames ----
    def _frame(self, frame: Any, timestamp: float | None, sequence_number: int | None) -> pb.ClientMessage:
        """The next frame message; advances the sequence number."""
        if self._closed:
            raise XStreamError("session already closed for sending")
        seq = self._next_seq if sequence_number is None else int(sequence_number)
        msg = frame_message(frame, seq, timestamp)
        self._next_seq = seq + 1
        return msg

    def _record_sent(self, sequence_number: int) -> None:
        if sequence_number in self._sent_at:  # sent again after a reconnect: latency from the first send
            return
        now = time.monotonic()
        self._sent_at[sequence_number] = now
        if self.stats.sent == 0:
            self.stats.first_sent_at = now
        self.stats.sent += 1

    # ---- results ----
    def _on_message(self, msg: pb.ServerMessage) -> StreamResult | None:
        """Account for one server message; return it as a StreamResult when it is one."""
        kind = msg.WhichOneof("kind")
        if kind == "result":
            try:
                r = StreamResult.from_proto(msg.result)
            except ValueError as e:  # a Tensor whose bytes, shape and dtype disagree
                raise ProtocolError(f"malformed result for frame {msg.result.sequence_number}: {e}") from None
            if r.frame_index < self._next_index:  # replayed after a reconnect: we have it already
                self.stats.duplicates += 1
                return None
            self._next_index = r.frame_index + 1
            self._answered(r.sequence_number)
            now = time.monotonic()
            sent = self._sent_at.pop(r.sequence_number, None)
            r.latency_s = now - sent if sent is not None else float("nan")
            self.stats.received += 1
            self.stats.latencies_s.append(r.latency_s)
            self.stats.last_result_at = now
            return r
        if kind == "dropped":
            self._on_dropped(msg.dropped)
        elif kind == "status":
            self.end = SessionEnd.from_proto(msg.status)
        else:
            raise ProtocolError(f"unexpected {kind} message in the middle of a session")
        return None

    def _on_dropped(self, m: pb.FrameDropped) -> None:
        """One `DroppedFrame` per frame the notice covers (a coalesced notice covers every frame
        sent with a sequence number in its range, see `dropped_range`)."""
        first, last = dropped_range(m)
        if first == last:
            seqs = [last]
        else:
            with self._window:
                pending = set(self._sent_at) | set(self._unacked)
            seqs = sorted(seq for seq in pending if first <= seq <= last)
        for seq in seqs:
            self._answered(seq)
            self._sent_at.pop(seq, None)
            self.stats.dropped.append(replace(DroppedFrame.from_proto(m), sequence_number=seq))

    def _stream_error(self, error: grpc.RpcError) -> XStreamError | None:
        """What a call that ended with `error` means: the exception to raise, or None when the
        server in fact ended the session cleanly (a proxy reported its OK as CANCELLED)."""
        code, _ = effective_status(error, self.end)
        if code == grpc.StatusCode.OK:
            return None
        if code == grpc.StatusCode.UNAVAILABLE and self.end is not None and self.end.reason == "drain":
            if self.end.resumable and self.resumable:  # saved, but the reconnects found no replica to take it
                return SessionDrained(f"server drained: {self.end.message}; no server resumed it within "
                                      f"{self.resume_policy.max_attempts} reconnect attempts", code)
            return SessionDrained(f"server drained: {self.end.message}", code)
        if self.end is not None and self.end.reason == "idle_timeout":  # the server's, not our deadline
            return SessionEnded(f"{code.name if code else 'ERROR'} (streaming): the server ended the idle "
                                f"session: {self.end.message}", code)
        return from_rpc_error(error, "streaming", self.end)

    def _raise_if_drained(self) -> None:
        if self.end is not None and self.end.reason == "drain":
            raise SessionDrained(f"server drained: {self.end.message}", grpc.StatusCode.UNAVAILABLE)
