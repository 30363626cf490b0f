"""Blocking client: `XStreamClient(target).stream(frames)` yields one `StreamResult` per frame.

gRPC's synchronous bidirectional stream reads its requests from an iterator on its own thread;
`SyncSession` feeds that iterator from a bounded queue, so `send` blocks when the server applies
backpressure, and `stream` sends from a background thread while the caller reads results.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Iterable, Iterator
from typing import Any

import grpc

from xstreamvggt_client.core import (  # noqa: F401  (SessionStats: a public name here)
    ABANDON_WAIT_S,
    ClientBase,
    SessionCore,
    SessionStats,
    sized_config,
)
from xstreamvggt_client.errors import ProtocolError, XStreamError, from_rpc_error, resume_refused
from xstreamvggt_client.v1 import reconstruction_pb2 as pb
from xstreamvggt_client.wire import SessionConfig, StreamResult, frame_message

_END = object()
SEND_QUEUE_FRAMES = 4  # frames buffered on the client before `send` blocks


class XStreamClient(ClientBase):
    """A connection to an XStreamVGGT server (thread-safe; one per process is enough).

    Arguments (keyword-only after `target`): tls, root_certificates, client_certificate,
    client_key, server_name, token, retry (a RetryPolicy), max_message_bytes; see ChannelSettings.
    """

    grpc_module = grpc

    def server_info(self, config: SessionConfig | None = None, timeout: float = 10.0) -> pb.ServerInfo:
        """`GetServerInfo`; with `config` (frame_size set), the budget such a session would reserve."""
        self._check_open()
        req = self._server_info_request(config)
        try:
            return self.stub.GetServerInfo(req, timeout=timeout, metadata=self.settings.metadata())
        except grpc.RpcError as e:
            raise from_rpc_error(e, "GetServerInfo") from None

    def open_session(self, config: SessionConfig, *, timeout: float | None = None) -> SyncSession:
        """Open a session (retrying refusals per `self.retry`); use it as a context manager.

        timeout: deadline in seconds for the whole session (None = no deadline).
        """
        self._check_open()
        return SyncSession(self, config, timeout=timeout)

    def stream(
        self,
        frames: Iterable[Any],
        config: SessionConfig | None = None,
        *,
        timeout: float | None = None,
        session_out: list | None = None,
    ) -> Iterator[StreamResult]:
        """Open a session sized from the first frame, stream `frames`, yield a result per processed frame.

        `session_out`, if given, receives the `SyncSession` (for its info and statistics).
        """
        it = iter(frames)
        first = next(it, _END)
        if first is _END:
            return
        frame_message(first, 0, None)  # a bad first frame raises here, before a session holds server memory
        with self.open_session(sized_config(config, first), timeout=timeout) as session:
            if session_out is not None:
                session_out.append(session)
            yield from session.stream(_prepend(first, it))

    def close(self) -> None:
        self.closed = True
        self._channel.close()

    def __enter__(self) -> XStreamClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _end_requests(requests: queue.Queue) -> None:
    """Let the request thread of a broken call finish (its queued frames are resent elsewhere)."""
    _drop_queued(requests)
    requests.put(_END)


def _read_to_end(call) -> None:
    """Read and drop the rest of a call's messages (its end, whatever it is, is not wanted)."""
    try:
        for _ in call:
            pass
    except grpc.RpcError:
        pass


def _drop_queued(requests: queue.Queue) -> None:
    """Take every message still waiting in `requests` (frames an abandoned session will not need)."""
    while True:
        try:
            requests.get_nowait()
        except queue.Empty:
            return


def _prepend(first, rest) -> Iterator:
    yield first
    yield from rest


class SyncSession(SessionCore):
    """One streaming session. Frames go in with `send`, results come out of `results()`.

    Read results while sending (or use `stream`), since the server answers as it goes.
    """

    def __init__(self, client: XStreamClient, config: SessionConfig, timeout: float | None = None) -> None:
        super().__init__(client, config, timeout)
        self._sender_error: BaseException | None = None
        # Sending and reconnecting exclude each other: a frame is queued on exactly one stream,
        # and a resumed stream gets the resent frames before any new one.
        self._send_lock = threading.Lock()
        self._cancelled = False
        self._close_sent = False  # SessionClose queued
        self._status_lost = False  # the stream broke after the session ended cleanly on the server
        self.info = self._open()

    # ---- opening ----
    def _open(self):
        open_msg = self._open_message()
        retry = 0
        while True:
            requests: queue.Queue = queue.Queue(maxsize=SEND_QUEUE_FRAMES)
            requests.put(open_msg)
            call = self.client.stub.Stream(
                self._request_iter(requests), timeout=self._remaining_s(), metadata=self.client.settings.metadata()
            )
            try:
                first = next(call)
            except grpc.RpcError as e:
                requests.put(_END)  # let gRPC's request thread finish
                time.sleep(self._retry_delay(e, retry))
                retry += 1
                continue
            except StopIteration:
                raise ProtocolError("the server ended the stream without answering the open") from None
            info = self._accept(call, first)
            self._requests, self._call = requests, call
            return info

    def _request_iter(self, requests: queue.Queue) -> Iterator[pb.ClientMessage]:
        while True:
            item = requests.get()
            if item is _END:
                return
            if item.WhichOneof("kind") == "frame":
                self._record_sent(item.frame.sequence_number)
            yield item

    # ---- frames ----
    def send(self, frame: Any, timestamp: float | None = None, sequence_number: int | None = None) -> int:
        """Queue one frame (see `wire.frame_message` for accepted types); returns its sequence number.

        Blocks while the client's small send buffer is full (the server's backpressure), and on a
        resumable session while `ResumePolicy.window_frames` frames wait for their results.
        """
        msg = self._frame(frame, timestamp, sequence_number)
        if self.resumable:
            self._wait_for_window(lambda: self._finished)
        self._put(msg, track=self.resumable)
        return msg.frame.sequence_number

    def _put(self, item, track: bool = False) -> None:
        while True:
            # done(): the call ended (server error, deadline) even if nobody reads results yet; a
            # resumable session's reader may be reconnecting it: wait for the new stream
            if self._finished or (self._call.done() and not self.resumable):
                raise XStreamError("the session has ended; cannot send more frames (read results() for why)")
            with self._send_lock:
                try:
                    self._requests.put(item, timeout=0.1)
                except queue.Full:
                    continue
                if track:
                    self._track(item)
                return

    def close(self) -> None:
        """No more frames: the server finishes the queued ones and ends the session (a resumable
        session's stream that breaks now is resumed, and the close sent again)."""
        if not self._closed:
            self._closed = True
            self._close_sent = True
            try:
                self._put(pb.ClientMessage(close=pb.SessionClose()))
                self._put(_END)
            except XStreamError:
                pass

    def cancel(self) -> None:
        """Abort the session at once. The server frees its memory immediately, or, for a resumable
        session, when its resume window passes (`--resume-window`)."""
        self._closed = True
        self._finished = True
        self._cancelled = True
        self._call.cancel()

    def _abandon(self, reader_active: bool = False) -> None:
        """Give the session up for good: the paths where the caller did not ask for a cancel (an exception
        in its `with` block or its frame source, a loop over `stream` it left). Unlike `cancel`, a
        resumable session is not left detached on the server for its resume window, holding a session
        slot and its memory: SessionClose(abandon) ends it there at once, queued frames dropped.

        reader_active: another thread reads `results()`, and takes the server's final status; else the rest
        of the call is read here (at most ABANDON_WAIT_S) so that the server's end is seen before the call
        is cancelled (a cancel that overtook the SessionClose would leave the session detached)."""
        if self._cancelled or self._call.done():
            return
        self._closed = self._finished = True
        with self._send_lock:
            if not self._close_sent:  # else the request stream has ended: the server finishes on its own
                _drop_queued(self._requests)
                self._requests.put(pb.ClientMessage(close=pb.SessionClose(abandon=True)))
                self._requests.put(_END)
                self._close_sent = True
        self._cancelled = True  # whatever ends the call now, no reconnect
        if reader_active:
            return
        drain = threading.Thread(target=_read_to_end, args=(self._call,), name="xstreamvggt-abandon", daemon=True)
        drain.start()
        drain.join(ABANDON_WAIT_S)
        self._call.cancel()

    # ---- reconnecting ----
    def _reconnect(self, error: grpc.RpcError) -> bool:
        """Resume the session on a new stream after `error` broke the current one (see
        `ResumePolicy`). True: go on reading the new stream; False: the session cannot go on
        (the caller reports `error`); raises SessionEnded when the server no longer has it."""
        if not self._should_reconnect(error, self._cancelled):
            return False
        attempt, last = 0, error
        while True:
            delay = self._reconnect_delay(last, attempt)
            if delay is None:
                return False
            time.sleep(delay)
            attempt += 1
            with self._send_lock:
                requests: queue.Queue = queue.Queue(maxsize=SEND_QUEUE_FRAMES + self.resume_policy.window_frames + 3)
                requests.put(self._resume_message())
                call = self.client.stub.Stream(self._request_iter(requests), timeout=self._remaining_s(),
                                               metadata=self.client.settings.metadata())
                try:
                    first = next(call)
                except grpc.RpcError as e:
                    requests.put(_END)
                    if e.code() == grpc.StatusCode.NOT_FOUND and self._close_sent and not self._unacked:
                        self._status_lost = True  # every frame answered, closed: it ended cleanly
                        return False
                    if e.code() in (grpc.StatusCode.NOT_FOUND, grpc.StatusCode.PERMISSION_DENIED):
                        raise resume_refused(error, e) from None
                    last = e
                    continue
                except StopIteration:
                    raise ProtocolError("the server ended the stream without answering the resume") from None
                if first.WhichOneof("kind") != "accepted":
                    call.cancel()
                    raise ProtocolError(f"expected SessionAccepted, got {first.WhichOneof('kind')}")
                for m in self._resend_after(first.accepted):
                    requests.put(m)
                if self._close_sent:
                    requests.put(pb.ClientMessage(close=pb.SessionClose()))
                    requests.put(_END)
                _end_requests(self._requests)
                self._requests, self._call = requests, call
                return True

    # ---- results ----
    def results(self) -> Iterator[StreamResult]:
        """Yield each `StreamResult` in order until the session ends; dropped frames go to `stats.dropped`.

        Raises SessionDrained if the server drained, or the matching XStreamError on failure.
        """
        if self._results_read:  # a second reader would get nothing, silently
            raise XStreamError("results() of this session were already read (a session's results are read once)")
        self._results_read = True
        try:
            while True:
                try:
                    for msg in self._call:
                        r = self._on_message(msg)
                        if r is not None:
                            yield r
                    break
                except grpc.RpcError as e:
                    if self._sender_error is None and self._reconnect(e):
                        continue
                    if self._status_lost:
                        break
                    raise
        except ProtocolError:
            self.cancel()  # the server is not speaking the protocol: end the call, free its session
            raise
        except grpc.RpcError as e:
            self._finished = True
            if self._sender_error is not None:
                raise self._sender_error from None
            error = self._stream_error(e)
            if error is not None:
                raise error from None
        finally:
            self._finished = True
        if self._sender_error is not None:
            raise self._sender_error
        self._raise_if_drained()

    def stream(self, frames: Iterable[Any]) -> Iterator[StreamResult]:
        """Send `frames` from a background thread, close, and yield every result."""

        def sender() -> None:
            try:
                for f in frames:
                    self.send(f)
            except XStreamError:
                pass  # the session ended; results() reports why
            except BaseException as e:  # a source error: abandon the session and re-raise to the reader
                self._sender_error = e
                self._abandon(reader_active=True)
                return
            self.close()

        thread = threading.Thread(target=sender, name="xstreamvggt-sender", daemon=True)
        thread.start()
        try:
            yield from self.results()
        finally:
            if thread.is_alive():  # the caller stopped reading (break, an exception): nobody wants the rest
                self._abandon()
            thread.join(timeout=5)

    def __enter__(self) -> SyncSession:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None or self._finished:  # an error, or results() ended (or was left early)
            self._abandon()  # nothing to do once the call is over
            return
        self.close()
        for _ in self.results():  # finish: results the caller did not read are discarded
            pass


Session = SyncSession  # the earlier name, kept for callers that import it
