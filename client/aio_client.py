"""asyncio client on `grpc.aio`:

    async with AsyncXStreamClient("host:50051") as client:
        async for result in client.stream(frames):   # frames: an iterable or async iterable
            ...
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncGenerator, AsyncIterable, AsyncIterator, Iterable
from typing import Any, cast

import grpc
import grpc.aio

from xstreamvggt_client.core import ABANDON_WAIT_S, ClientBase, SessionCore, sized_config
from xstreamvggt_client.errors import (
    ProtocolError,
    SessionEnded,
    XStreamError,
    from_rpc_error,
    is_aio_failed_write,
    resume_refused,
)
from xstreamvggt_client.v1 import reconstruction_pb2 as pb
from xstreamvggt_client.wire import SessionConfig, SessionInfo, StreamResult, frame_message


class AsyncXStreamClient(ClientBase):
    """asyncio twin of `XStreamClient` (same arguments)."""

    grpc_module = grpc.aio

    async def server_info(self, config: SessionConfig | None = None, timeout: float = 10.0) -> pb.ServerInfo:
        """`GetServerInfo`; with `config` (frame_size set), the budget such a session would reserve."""
        self._check_open()
        req = self._server_info_request(config)
        try:
            return await self.stub.GetServerInfo(req, timeout=timeout, metadata=self.settings.metadata())
        except grpc.RpcError as e:
            raise from_rpc_error(e, "GetServerInfo") from None

    def open_session(self, config: SessionConfig, *, timeout: float | None = None) -> AsyncSession:
        """`async with client.open_session(config) as session:` opens (with retries) on entry."""
        self._check_open()
        return AsyncSession(self, config, timeout)

    async def stream(
        self,
        frames: Iterable[Any] | AsyncIterable[Any],
        config: SessionConfig | None = None,
        *,
        timeout: float | None = None,
        session_out: list | None = None,
    ) -> AsyncIterator[StreamResult]:
        """Open a session sized from the first frame, stream `frames`, yield a result per processed frame."""
        ait = _aiter(frames)
        try:
            first = await ait.__anext__()
        except StopAsyncIteration:
            return
        frame_message(first, 0, None)  # a bad first frame raises here, before a session holds server memory
        async with self.open_session(sized_config(config, first), timeout=timeout) as session:
            if session_out is not None:
                session_out.append(session)
            async with contextlib.aclosing(session.stream(_aprepend(first, ait))) as results:
                async for r in results:  # closed with this generator: its sender stops before the session ends
                    yield r

    async def close(self) -> None:
        self.closed = True
        await self._channel.close()

    async def __aenter__(self) -> AsyncXStreamClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()


async def _aiter(frames) -> AsyncIterator:
    if hasattr(frames, "__aiter__"):
        async for f in frames:
            yield f
    else:
        for f in frames:
            yield f


async def _aprepend(first, rest: AsyncIterator) -> AsyncIterator:
    yield first
    async for f in rest:
        yield f


# Bounds on reading what a call whose write failed still holds (`_unread_messages`): the server's
# last messages are already in the client's receive buffer then, so a read does not wait on the server.
_UNREAD_READ_TIMEOUT_S = 1.0
_UNREAD_MAX_MESSAGES = 10_000


async def _unread_messages(call) -> AsyncIterator[pb.ServerMessage]:
    """The messages the server sent before it ended `call` that grpc.aio will not hand out.

    When a write fails because the server has just ended the stream, grpc.aio marks the call done
    with INTERNAL, and `read()` then raises at once, although gRPC core still holds the server's
    last messages: results and the final in-band SessionStatus (grpc/grpc#36066). They are read
    here through the call's own (private) reader, each read bounded; where grpc.aio has no such
    reader or it fails, nothing is yielded and the caller reports the INTERNAL as before."""
    read = getattr(call, "_read", None)
    if read is None:
        return
    for _ in range(_UNREAD_MAX_MESSAGES):
        try:
            msg = await asyncio.wait_for(read(), _UNREAD_READ_TIMEOUT_S)
        except Exception:  # a timeout, the call's error, or a grpc.aio whose private reader changed
            return
        if msg is grpc.aio.EOF or not isinstance(msg, pb.ServerMessage):
            return
        yield msg


async def _status_error(call) -> grpc.aio.AioRpcError:
    """The AioRpcError for a call that ended with a non-OK status."""
    return grpc.aio.AioRpcError(
        await call.code(), await call.initial_metadata(), await call.trailing_metadata(), await call.details()
    )


def _open_refusal(error: grpc.RpcError) -> grpc.RpcError:
    """The error of a failed open as the open's retry rules judge it. grpc.aio reports a write that the
    server's end overtook as INTERNAL "Internal error from Core", its status lost (grpc/grpc#36066): the
    server ended the stream before it read the SessionOpen, which only a refusal at the stream's start
    does (e.g. RESOURCE_EXHAUSTED: too many streams not yet opened). It is taken as UNAVAILABLE, retried
    per the policy, not as a final INTERNAL."""
    if not is_aio_failed_write(error):
        return error
    return grpc.aio.AioRpcError(grpc.StatusCode.UNAVAILABLE, grpc.aio.Metadata(), grpc.aio.Metadata(),
                                "the server ended the stream before it read the SessionOpen (grpc.aio lost "
                                "its status, grpc/grpc#36066): retrying")


class AsyncSession(SessionCore):
    """One session on the asyncio client: `await send(frame)`, `async for r in results()`, `await close()`."""

    def __init__(self, client: AsyncXStreamClient, config: SessionConfig, timeout: float | None) -> None:
        super().__init__(client, config, timeout)
        self._call: grpc.aio.StreamStreamCall | None = None
        self._write_lock = asyncio.Lock()  # a frame goes to one stream; resent frames go first
        self._cancelled = False
        self._close_sent = False  # SessionClose sent (a resumed stream sends it again)
        self._status_lost = False  # the stream broke after the session ended cleanly on the server

    def _live(self) -> grpc.aio.StreamStreamCall:
        """The call of an opened session."""
        if self._call is None:
            raise XStreamError("the session is not open (await open() first)")
        return self._call

    async def open(self) -> SessionInfo:
        """Send the open and wait for SessionAccepted, retrying refusals per the client's policy."""
        if self._call is not None:  # a second open would open a second session on the server
            raise XStreamError("this session is already open (`async with client.open_session(...)` opens it)")
        open_msg = self._open_message()
        retry = 0
        while True:
            call = self.client.stub.Stream(timeout=self._remaining_s(), metadata=self.client.settings.metadata())
            try:
                try:
                    await call.write(open_msg)
                except asyncio.InvalidStateError:  # the server ended the call first (a refusal): its status
                    raise await _status_error(call) from None
                first = await call.read()
                if first is grpc.aio.EOF:
                    if await call.code() == grpc.StatusCode.OK:
                        raise ProtocolError("the server ended the stream without answering the open")
                    raise await _status_error(call)
            except grpc.RpcError as e:
                await asyncio.sleep(self._retry_delay(_open_refusal(e), retry))
                retry += 1
                continue
            info = self._accept(call, first)
            self._call = call
            return info

    async def send(self, frame: Any, timestamp: float | None = None, sequence_number: int | None = None) -> int:
        """Send one frame; waits while gRPC flow control holds it back. Returns its sequence number."""
        msg = self._frame(frame, timestamp, sequence_number)
        resumable = self.resumable
        while resumable and len(self._unacked) >= self.resume_policy.window_frames and not self._finished:
            await asyncio.sleep(0.005)  # the window is full: wait for results
        if self._finished and resumable:
            raise XStreamError("the session has ended; cannot send more frames")
        async with self._write_lock:
            self._record_sent(msg.frame.sequence_number)
            if resumable:
                self._track(msg)
            try:
                await self._live().write(msg)
            except (grpc.RpcError, asyncio.InvalidStateError) as e:
                if resumable and not self._finished:
                    return msg.frame.sequence_number  # the reader reconnects and resends it
                if isinstance(e, grpc.RpcError):
                    raise from_rpc_error(e, "sending a frame", self.end) from None
                raise XStreamError("the session has ended; cannot send more frames") from None
        return msg.frame.sequence_number

    async def close(self) -> None:
        """No more frames (SessionClose, then half-close)."""
        if self._closed:
            return
        self._closed = True
        self._close_sent = True
        async with self._write_lock:
            try:
                await self._live().write(pb.ClientMessage(close=pb.SessionClose()))
                await self._live().done_writing()
            except (grpc.RpcError, asyncio.InvalidStateError):
                pass  # already ended (results() reports why) or broken (a resume sends it again)

    def cancel(self) -> None:
        """Abort the session at once. The server frees its memory immediately, or, for a resumable
        session, when its resume window passes."""
        self._closed = self._finished = self._cancelled = True
        if self._call is not None:
            self._call.cancel()

    async def _abandon(self, reader_active: bool = False) -> None:
        """Give the session up for good (an exception in the caller's `async with` block or frame source, a
        loop over `stream` it left): SessionClose(abandon) ends it on the server at once, where a cancel
        would leave a resumable session detached for its resume window. See `SyncSession._abandon`."""
        call = self._call
        if self._cancelled or call is None or call.done():
            return
        self._closed = self._finished = self._cancelled = True
        try:
            async with asyncio.timeout(ABANDON_WAIT_S):
                async with self._write_lock:
                    if not self._close_sent:
                        self._close_sent = True
                        await call.write(pb.ClientMessage(close=pb.SessionClose(abandon=True)))
                        await call.done_writing()
                if not reader_active:  # read to the server's end, so that the cancel below cannot overtake it
                    while await call.read() is not grpc.aio.EOF:
                        pass
        except (TimeoutError, grpc.RpcError, asyncio.InvalidStateError):
            pass
        if not reader_active:
            call.cancel()

    async def results(self) -> AsyncIterator[StreamResult]:
        """Yield results in order until the session ends (drops go to `stats.dropped`).

        Raises SessionDrained if the server drained, or the matching XStreamError on failure.
        """
        if self._results_read:  # a second reader would get nothing, silently
            raise XStreamError("results() of this session were already read (a session's results are read once)")
        self._results_read = True
        try:
            while True:
                try:
                    while True:
                        msg = await self._live().read()
                        if msg is grpc.aio.EOF:
                            break
                        r = self._on_message(cast(pb.ServerMessage, msg))  # read() is typed as returning object
                        if r is not None:
                            yield r
                    if await self._live().code() != grpc.StatusCode.OK:
                        raise await _status_error(self._live())
                    break
                except grpc.RpcError as e:
                    if is_aio_failed_write(e):  # a frame was still being sent when the server ended
                        async for unread in _unread_messages(self._live()):
                            r = self._on_message(unread)
                            if r is not None:
                                yield r
                    if await self._reconnect(e):
                        continue
                    if self._status_lost:
                        break
                    raise
        except ProtocolError:
            self.cancel()  # the server is not speaking the protocol: end the call, free its session
            raise
        except grpc.RpcError as e:
            error = self._stream_error(e)
            if error is not None:
                raise error from None
        except asyncio.CancelledError:
            task = asyncio.current_task()
            if self._cancelled and task is not None and not task.cancelling():
                # our cancel() ended the call (grpc.aio reads then raise CancelledError): the caller's task
                # was not cancelled, and must not take it as if it had been
                raise SessionEnded("the session was cancelled (cancel())", grpc.StatusCode.CANCELLED) from None
            raise
        finally:
            self._finished = True
        self._raise_if_drained()

    async def _reconnect(self, error: grpc.RpcError) -> bool:
        """Resume the session on a new stream after `error` (see `ResumePolicy` and the blocking
        twin `SyncSession._reconnect`)."""
        if not self._should_reconnect(error, self._cancelled):
            return False
        attempt, last = 0, error
        while True:
            delay = self._reconnect_delay(last, attempt)
            if delay is None:
                return False
            await asyncio.sleep(delay)
            attempt += 1
            async with self._write_lock:
                call = self.client.stub.Stream(timeout=self._remaining_s(), metadata=self.client.settings.metadata())
                try:
                    await call.write(self._resume_message())
                    first = await call.read()
                    if first is grpc.aio.EOF:
                        raise await _status_error(call)
                except grpc.RpcError as e:
                    code = e.code()
                    if code == grpc.StatusCode.NOT_FOUND and self._close_sent and not self._unacked:
                        self._status_lost = True
                        return False
                    if code in (grpc.StatusCode.NOT_FOUND, grpc.StatusCode.PERMISSION_DENIED):
                        raise resume_refused(error, e) from None
                    last = e
                    continue
                if first.WhichOneof("kind") != "accepted":
                    call.cancel()
                    raise ProtocolError(f"expected SessionAccepted, got {first.WhichOneof('kind')}")
                old, self._call = self._call, call
                if old is not None:
                    old.cancel()
                try:
                    for m in self._resend_after(first.accepted):
                        await call.write(m)
                    if self._close_sent:
                        await call.write(pb.ClientMessage(close=pb.SessionClose()))
                        await call.done_writing()
                except (grpc.RpcError, asyncio.InvalidStateError):
                    pass  # broke again: the reader sees it and reconnects once more
                return True

    async def stream(self, frames: Iterable[Any] | AsyncIterable[Any]) -> AsyncGenerator[StreamResult, None]:
        """Send `frames` in a task, close, and yield every result."""
        failure: list[BaseException] = []

        async def sender() -> None:
            try:
                async for f in _aiter(frames):
                    await self.send(f)
            except XStreamError:
                return  # the session ended; results() reports why
            except Exception as e:  # e.g. a source error: end the session, re-raise to the reader
                failure.append(e)
                await self._abandon(reader_active=True)
                return
            await self.close()

        task = asyncio.create_task(sender())
        try:
            async for r in self.results():
                yield r
        except XStreamError:
            if failure:
                raise failure[0] from None
            raise
        finally:
            left = not task.done()  # the caller stopped reading (break, an exception)
            if left:
                task.cancel()
            try:
                await task
            except asyncio.CancelledError:
                pass
            if left:
                await self._abandon()
        if failure:
            raise failure[0]

    async def __aenter__(self) -> AsyncSession:
        await self.open()
        return self

    async def __aexit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None or self._finished:  # an error, or results() ended (or was left early)
            await self._abandon()  # nothing to do once the call is over
            return
        await self.close()
        async for _ in self.results():  # finish: results the caller did not read are discarded
            pass
