"""Exceptions of the client SDK: one class per thing a caller handles differently.

Every exception carries the gRPC `code` (a `grpc.StatusCode` or None) and the server's message.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import grpc

# DETAILS_KEY and retry_after_seconds are re-exported: the codec is shared with the server.
from xstreamvggt_client.v1.status_details import DETAILS_KEY, decode_status, retry_after_seconds, trailers_of  # noqa: F401

if TYPE_CHECKING:
    from xstreamvggt_client.wire import SessionEnd

class XStreamError(Exception):
    """Base class: a session or call failed."""

    def __init__(self, message: str, code: grpc.StatusCode | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


class AdmissionRefused(XStreamError):
    """RESOURCE_EXHAUSTED: the server had no room for the session (after the allowed retries).

    `retry_after` is the server's last RetryInfo hint in seconds (None if it sent none).
    """

    def __init__(self, message: str, code=grpc.StatusCode.RESOURCE_EXHAUSTED, retry_after: float | None = None):
        super().__init__(message, code)
        self.retry_after = retry_after


class ServerUnavailable(XStreamError):
    """UNAVAILABLE: unreachable, or draining and refusing new sessions (after the allowed retries)."""


class SessionDrained(ServerUnavailable):
    """The server drained (SIGTERM) while the session ran; the results received so far are complete
    and in order. Reconnect (possibly to another replica) to continue with a new session."""


class InvalidRequest(XStreamError):
    """INVALID_ARGUMENT / OUT_OF_RANGE / FAILED_PRECONDITION: the request or a frame was refused."""


class AuthenticationFailed(XStreamError):
    """UNAUTHENTICATED / PERMISSION_DENIED: missing or wrong bearer token, or TLS identity refused."""


class DeadlineExceeded(XStreamError):
    """The call's deadline passed before the session finished."""


class SessionEnded(XStreamError):
    """The server ended the session for another reason (idle timeout, internal error, cancel)."""


class ProtocolError(XStreamError):
    """The server sent something the protocol does not allow here."""


_BY_NUMBER = {c.value[0]: c for c in grpc.StatusCode}
# Codes a proxy may put in place of the server's own when the server ends a stream first
# (HAProxy 2.6 reports such streams as CANCELLED); the server's code then survives in the
# google.rpc.Status trailer and in the in-band SessionStatus.
_MASKING_CODES = (grpc.StatusCode.CANCELLED, grpc.StatusCode.UNKNOWN)
# grpc.aio (1.86 still) puts INTERNAL with these details in place of the server's status when a write
# fails because the server has already ended the stream (grpc/grpc#36066): an asyncio client that is
# still sending frames when the server drains or refuses one. The server's code then survives in the
# in-band SessionStatus (and in the google.rpc.Status trailer, where that came through).
_AIO_FAILED_WRITE_DETAILS = "Internal error from Core"


def _masked(code: grpc.StatusCode | None, details: str) -> bool:
    """Whether the call's code may stand in for the server's own (see above)."""
    return code in _MASKING_CODES or _aio_failed_write(code, details)


def _aio_failed_write(code: grpc.StatusCode | None, details: str) -> bool:
    return code == grpc.StatusCode.INTERNAL and details == _AIO_FAILED_WRITE_DETAILS


def _code_and_details(error: grpc.RpcError) -> tuple[grpc.StatusCode | None, str]:
    """The call's own code and details (an RpcError raised without a call has neither)."""
    code: grpc.StatusCode | None = error.code() if hasattr(error, "code") else None
    details: str = (error.details() or "") if hasattr(error, "details") else str(error)
    return code, details


def is_aio_failed_write(error: grpc.RpcError) -> bool:
    """Whether `error` is grpc.aio's INTERNAL after a failed write (see above): the server may have
    sent messages before it ended the call that `read()` then no longer hands out."""
    return _aio_failed_write(*_code_and_details(error))


def effective_status(error: grpc.RpcError, end: SessionEnd | None = None) -> tuple[grpc.StatusCode | None, str]:
    """The server's (code, message) for a failed call.

    The call's own code, except when it is one that stands in for the server's (CANCELLED or UNKNOWN
    from a proxy, grpc.aio's INTERNAL after a failed write) and the server said otherwise: then the
    code of the google.rpc.Status trailer, else of the in-band final SessionStatus `end` (which may be
    OK: a clean close that a proxy reported as CANCELLED)."""
    code, details = _code_and_details(error)
    if _masked(code, details):
        status = decode_status(trailers_of(error))
        if status is not None and status.code in _BY_NUMBER:
            return _BY_NUMBER[status.code], status.message or details
        if end is not None and end.code in _BY_NUMBER:
            return _BY_NUMBER[end.code], end.message or details
    return code, details


_BY_CODE = {
    grpc.StatusCode.RESOURCE_EXHAUSTED: AdmissionRefused,
    grpc.StatusCode.UNAVAILABLE: ServerUnavailable,
    grpc.StatusCode.INVALID_ARGUMENT: InvalidRequest,
    grpc.StatusCode.OUT_OF_RANGE: InvalidRequest,
    grpc.StatusCode.FAILED_PRECONDITION: InvalidRequest,
    grpc.StatusCode.UNAUTHENTICATED: AuthenticationFailed,
    grpc.StatusCode.PERMISSION_DENIED: AuthenticationFailed,
    grpc.StatusCode.DEADLINE_EXCEEDED: DeadlineExceeded,
}


def from_rpc_error(error: grpc.RpcError, during: str = "", end: SessionEnd | None = None) -> XStreamError:
    """Map a grpc.RpcError (with the session's final in-band status `end`, if one arrived) to the
    matching exception class, by the server's effective code (see `effective_status`)."""
    code, details = effective_status(error, end)
    where = f" ({during})" if during else ""
    message = f"{code.name if code else 'ERROR'}{where}: {details}"
    cls = _BY_CODE.get(code, SessionEnded) if code is not None else SessionEnded
    if code == grpc.StatusCode.RESOURCE_EXHAUSTED and _MESSAGE_TOO_LARGE in details:
        # gRPC's own size limit (either side), not a refusal for lack of room: a retry would fail the same way
        return InvalidRequest(f"{message}: a frame too large for gRPC's message limit; send it encoded (JPEG/PNG) "
                              "or smaller, or raise the limit on both sides (serve --max-message-bytes, the "
                              "client's max_message_bytes=)", code)
    if cls is AdmissionRefused:
        return AdmissionRefused(message, code, retry_after_seconds(error))
    return cls(message, code)


# What gRPC (core, either side) says when a message exceeds its size limit: "Sent/Received message larger than max"
_MESSAGE_TOO_LARGE = "message larger than max"


def resume_refused(broken: grpc.RpcError | None, refusal: grpc.RpcError) -> SessionEnded:
    """The stream broke (`broken`) and the server refused to resume the session (`refusal`:
    NOT_FOUND once it ended or its resume window passed, PERMISSION_DENIED for another identity)."""
    how = f"the stream broke ({broken.code().name})" if broken is not None else "the server drained"
    return SessionEnded(f"{how} and the session could not be resumed: {refusal.code().name}: "
                        f"{refusal.details()}", refusal.code())
