"""Retrying session opens: RESOURCE_EXHAUSTED (with the server's RetryInfo hint) and UNAVAILABLE."""

from __future__ import annotations

import random
from dataclasses import dataclass, field

import grpc

from xstreamvggt_client.errors import (
    AdmissionRefused,
    ServerUnavailable,
    effective_status,
    from_rpc_error,
)
from xstreamvggt_client.v1.status_details import retry_after_seconds

RETRYABLE = (grpc.StatusCode.RESOURCE_EXHAUSTED, grpc.StatusCode.UNAVAILABLE)


@dataclass(frozen=True)
class RetryPolicy:
    """Bounded retries of a session open.

    A refused open (RESOURCE_EXHAUSTED) waits the server's RetryInfo delay when it sent one, else
    exponential backoff (initial_backoff_s * multiplier**k); UNAVAILABLE (draining, restarting) uses
    the backoff. Every wait is capped at max_backoff_s and jittered by +-jitter (a fraction), and
    at most max_attempts opens are tried in all (1 = no retry).
    """

    max_attempts: int = 5
    initial_backoff_s: float = 0.5
    max_backoff_s: float = 10.0
    multiplier: float = 2.0
    jitter: float = 0.1
    retry_unavailable: bool = True

    def __post_init__(self) -> None:
        if self.max_attempts < 1:
            raise ValueError("max_attempts must be >= 1")
        if self.initial_backoff_s < 0 or self.max_backoff_s < 0 or self.multiplier < 1 or not 0 <= self.jitter < 1:
            raise ValueError(f"invalid retry policy {self}")

    def delay(self, retry: int, hint_s: float | None, rng: random.Random | None = None) -> float:
        """Seconds to wait before retry number `retry` (0 = the first retry)."""
        base = hint_s if hint_s is not None else self.initial_backoff_s * self.multiplier**retry
        base = min(max(base, 0.0), self.max_backoff_s)
        r = (rng or random).uniform(-self.jitter, self.jitter)
        return base * (1.0 + r)


NO_RETRY = RetryPolicy(max_attempts=1)


@dataclass
class OpenStats:
    """What happened while opening: refusals (RESOURCE_EXHAUSTED), unavailable answers, retries, waits."""

    refusals: int = 0
    unavailable: int = 0
    retries: int = 0
    waited_s: float = 0.0
    retry_hints_s: list[float] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {
            "refusals": self.refusals,
            "unavailable": self.unavailable,
            "retries": self.retries,
            "retry_wait_seconds": round(self.waited_s, 3),
            "retry_hints_seconds": [round(h, 3) for h in self.retry_hints_s],
        }


def classify_open_failure(error: grpc.RpcError, policy: RetryPolicy, stats: OpenStats, retry: int):
    """Record a failed open; return (delay_s, None) to retry, or (None, exception) to give up.

    Judged by the server's effective code, so a refusal a proxy reports as CANCELLED is retried."""
    code, _ = effective_status(error)
    if code == grpc.StatusCode.RESOURCE_EXHAUSTED:
        stats.refusals += 1
        hint = retry_after_seconds(error)
        if hint is not None:
            stats.retry_hints_s.append(hint)
    elif code == grpc.StatusCode.UNAVAILABLE:
        stats.unavailable += 1
        hint = None
    else:
        return None, from_rpc_error(error, "opening the session")
    retryable = code == grpc.StatusCode.RESOURCE_EXHAUSTED or policy.retry_unavailable
    if not retryable or retry + 1 >= policy.max_attempts:
        exc = from_rpc_error(error, f"opening the session, after {retry + 1} attempt(s)")
        assert isinstance(exc, (AdmissionRefused, ServerUnavailable))
        return None, exc
    return policy.delay(retry, hint), None


# Transport failures a resumable session reconnects after: the link or a proxy broke (UNAVAILABLE,
# or a reset gRPC reports as INTERNAL / UNKNOWN), or a CANCELLED this client did not ask for.
RESUMABLE = (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.INTERNAL, grpc.StatusCode.UNKNOWN,
             grpc.StatusCode.CANCELLED)


@dataclass(frozen=True)
class ResumePolicy:
    """Reconnecting a session whose stream broke (see docs/client.md, Reconnects).

    The session asks the server to keep it (`SessionOpen.resumable`); when its stream fails with
    a transport error (RESUMABLE) or the server drains it, it opens a new stream with the resume
    token, resends the frames the server did not receive and skips results it already has. At most
    `max_attempts` reconnects per break (0 = never reconnect: the session is not resumable), waiting
    `backoff` between them (its RetryInfo hint first). `window_frames` bounds the frames sent but
    not yet answered that the client keeps for resending: `send` waits while that many are out.
    """

    max_attempts: int = 5
    backoff: RetryPolicy = field(default_factory=lambda: RetryPolicy(initial_backoff_s=0.2, max_backoff_s=5.0))
    window_frames: int = 32

    def __post_init__(self) -> None:
        if self.max_attempts < 0:
            raise ValueError(f"ResumePolicy.max_attempts must be >= 0, got {self.max_attempts}")
        if self.window_frames < 1:
            raise ValueError(f"ResumePolicy.window_frames must be >= 1, got {self.window_frames}")

    @property
    def enabled(self) -> bool:
        return self.max_attempts > 0


NO_RESUME = ResumePolicy(max_attempts=0)


def resume_delay(error: grpc.RpcError | None, policy: ResumePolicy, attempt: int) -> float | None:
    """Seconds to wait before reconnect number `attempt` (0-based) after `error`; None: give up."""
    if attempt >= policy.max_attempts:
        return None
    hint = retry_after_seconds(error) if error is not None else None
    return policy.backoff.delay(attempt, hint)
