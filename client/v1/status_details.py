"""google.rpc.Status details on the wire: the one codec the server and the client both use.

A gRPC call's rich status travels as a serialized `google.rpc.Status` in the
`grpc-status-details-bin` trailer (the convention every gRPC language's status library reads);
this server puts a `google.rpc.RetryInfo` in it when a refused client should wait before retrying.
Hand-written (not generated); needs only protobuf and googleapis-common-protos, not grpcio-status.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

from google.protobuf import any_pb2, duration_pb2
from google.rpc import error_details_pb2, status_pb2

DETAILS_KEY = "grpc-status-details-bin"

Metadata = Iterable[tuple[str, str | bytes]]


def encode_status(code: int, message: str, retry_after_s: float | None = None) -> bytes:
    """A serialized google.rpc.Status (numeric gRPC `code`), with a RetryInfo detail when
    `retry_after_s` (seconds, >= 0) is given."""
    st = status_pb2.Status(code=int(code), message=message)
    if retry_after_s is not None:
        seconds = math.floor(retry_after_s)
        delay = duration_pb2.Duration(seconds=int(seconds), nanos=int(round((retry_after_s - seconds) * 1e9)))
        detail = any_pb2.Any()
        detail.Pack(error_details_pb2.RetryInfo(retry_delay=delay))
        st.details.append(detail)
    return st.SerializeToString()


def decode_status(trailers: Metadata | None) -> status_pb2.Status | None:
    """The google.rpc.Status in a call's trailing metadata, or None (absent or unreadable)."""
    for key, value in trailers or ():
        if key != DETAILS_KEY:
            continue
        try:
            return status_pb2.Status.FromString(value if isinstance(value, bytes) else value.encode("latin-1"))
        except Exception:  # a malformed trailer reads as absent rather than failing the caller
            return None
    return None


def retry_delay_s(status: status_pb2.Status | None) -> float | None:
    """The RetryInfo delay in a google.rpc.Status, in seconds (None if it has none)."""
    for detail in status.details if status is not None else ():
        if detail.Is(error_details_pb2.RetryInfo.DESCRIPTOR):
            info = error_details_pb2.RetryInfo()
            detail.Unpack(info)
            return info.retry_delay.seconds + info.retry_delay.nanos / 1e9
    return None


def trailers_of(error) -> Metadata:
    """A failed call's trailing metadata; empty for errors that carry no call (e.g. a failed connect)."""
    try:
        return error.trailing_metadata() or ()
    except Exception:
        return ()


def retry_after_seconds(error) -> float | None:
    """The RetryInfo delay carried by a failed call (`grpc.RpcError`), in seconds (None if absent)."""
    return retry_delay_s(decode_status(trailers_of(error)))
