"""xstreamvggt_client: Python client SDK, sources, sinks and the load generator.

    from xstreamvggt_client import XStreamClient, SessionConfig
    with XStreamClient("localhost:50051") as client:
        for r in client.stream(frames, SessionConfig(precision="float16")):
            r.depth, r.world_points, r.extrinsic, r.intrinsic   # numpy arrays

Heavy parts (sinks, sources, the asyncio client) import on first use.
"""

from __future__ import annotations

__version__ = "0.1.0"  # the distribution's version (client/pyproject.toml reads it)

from xstreamvggt_client.errors import (
    AdmissionRefused,
    AuthenticationFailed,
    DeadlineExceeded,
    InvalidRequest,
    ProtocolError,
    ServerUnavailable,
    SessionDrained,
    SessionEnded,
    XStreamError,
)
from xstreamvggt_client.retry import NO_RESUME, ResumePolicy, RetryPolicy
from xstreamvggt_client.wire import CacheRequest, DroppedFrame, SessionConfig, SessionEnd, SessionInfo, StreamResult

__all__ = [
    "__version__",
    "AdmissionRefused",
    "AsyncXStreamClient",
    "AuthenticationFailed",
    "CacheRequest",
    "DeadlineExceeded",
    "DroppedFrame",
    "InvalidRequest",
    "ProtocolError",
    "NO_RESUME",
    "ResumePolicy",
    "RetryPolicy",
    "ServerUnavailable",
    "SessionConfig",
    "SessionDrained",
    "SessionEnd",
    "SessionEnded",
    "SessionInfo",
    "StreamResult",
    "XStreamClient",
    "XStreamError",
]


def __getattr__(name: str):
    if name == "XStreamClient":
        from xstreamvggt_client.sync_client import XStreamClient

        return XStreamClient
    if name == "AsyncXStreamClient":
        from xstreamvggt_client.aio_client import AsyncXStreamClient

        return AsyncXStreamClient
    raise AttributeError(name)
