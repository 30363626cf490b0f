"""Admission control: the capacity ledger, the session/compute limit, the caps and a bounded FIFO queue.

The ledger is the only thing that touches the capacity number (the device memory left for
sessions once the weights and the batch workspace are placed, see `sizing`). A session is admitted
when its reservation fits in the free bytes AND a session slot is free (`max_sessions`, lowered by
the compute limit `floor(measured_fps / target_fps)`) AND its client is under its quota; otherwise
it is refused with a reason, or, if it asked to wait, it queues (bounded, first come first served,
with a timeout). A reservation above `max_session_bytes` is refused outright.
Invariant: `reserved <= capacity` at every instant.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

# Refusal reasons (the `reason` label of the rejection counter), one per rule that can refuse:
SESSIONS = "sessions"  # --max-sessions reached
COMPUTE = "compute"  # the compute limit (--target-fps) reached, below --max-sessions
MEMORY = "memory"  # the reservation does not fit in the free bytes (or not even in an empty server)
SESSION_BYTES = "session_bytes"  # the reservation is above --max-session-bytes
CLIENT_QUOTA = "client_quota"  # the client already holds --max-sessions-per-client sessions
DRAINING = "draining"
QUEUE_FULL = "queue_full"
QUEUE_TIMEOUT = "queue_timeout"
ADMISSION_REASONS = (SESSIONS, COMPUTE, MEMORY, SESSION_BYTES, CLIENT_QUOTA, DRAINING, QUEUE_FULL, QUEUE_TIMEOUT)


class Refused(Exception):
    """Admission refused. `reason` is one of ADMISSION_REASONS (a metrics label);
    `retry_after_s` is None when retrying the same request cannot help."""

    def __init__(self, reason: str, message: str, retry_after_s: float | None = None) -> None:
        super().__init__(message)
        self.reason = reason
        self.message = message
        self.retry_after_s = retry_after_s


class Cancelled(Exception):
    """The waiting client went away."""


class Ledger:
    """Bytes reserved per session key out of a fixed capacity. Thread-safe."""

    def __init__(self, capacity_bytes: int) -> None:
        if capacity_bytes < 0:
            raise ValueError("capacity must be >= 0")
        self.capacity = int(capacity_bytes)
        self._held: dict[str, int] = {}
        self._lock = threading.Lock()

    @property
    def reserved(self) -> int:
        with self._lock:
            return sum(self._held.values())

    @property
    def free(self) -> int:
        return self.capacity - self.reserved

    def __len__(self) -> int:
        with self._lock:
            return len(self._held)

    def try_reserve(self, key: str, nbytes: int) -> bool:
        """Reserve `nbytes` for `key` if they fit; a key holds at most one reservation."""
        if nbytes < 0:
            raise ValueError("reservation must be >= 0 bytes")
        with self._lock:
            if key in self._held:
                raise KeyError(f"{key} already holds a reservation")
            if sum(self._held.values()) + nbytes > self.capacity:
                return False
            self._held[key] = int(nbytes)
            return True

    def release(self, key: str) -> int:
        """Return `key`'s bytes to the pool (idempotent); returns how many were released."""
        with self._lock:
            return self._held.pop(key, 0)

    def held(self, key: str) -> int:
        with self._lock:
            return self._held.get(key, 0)


@dataclass
class _Waiter:
    key: str
    nbytes: int
    identity: str | None
    granted: bool = False


class AdmissionController:
    """Admits sessions against the ledger, the session limit and the caps.

    `compute_limit` returns the current compute-derived session limit (math.inf when off).
    `max_session_bytes`: largest single reservation (None: the whole capacity).
    `max_per_client`: sessions one identity may hold at once (0: no quota).
    `on_change` is called (outside the lock) after every admit/release, for the metrics.
    """

    def __init__(self, ledger: Ledger, max_sessions: int, queue_size: int,
                 retry_after_s: float = 1.0,
                 compute_limit: Callable[[], float] = lambda: math.inf,
                 on_change: Callable[[], None] = lambda: None,
                 max_session_bytes: int | None = None, max_per_client: int = 0) -> None:
        self.ledger = ledger
        self.max_sessions = max_sessions
        self.queue_size = queue_size
        self.retry_after_s = retry_after_s
        self.compute_limit = compute_limit
        self.max_session_bytes = ledger.capacity if max_session_bytes is None else int(max_session_bytes)
        self.max_per_client = max_per_client
        self._on_change = on_change
        self._cond = threading.Condition()
        self._queue: deque[_Waiter] = deque()
        self._identity_of: dict[str, str] = {}  # session key -> identity (quota bookkeeping)
        self._per_identity: dict[str, int] = {}
        self._draining = False

    # ---- state ----
    @property
    def session_limit(self) -> int:
        limit = min(float(self.max_sessions), self.compute_limit())
        return max(0, int(limit)) if math.isfinite(limit) else self.max_sessions

    @property
    def active(self) -> int:
        return len(self.ledger)

    @property
    def queue_length(self) -> int:
        with self._cond:
            return len(self._queue)

    @property
    def draining(self) -> bool:
        return self._draining

    def sessions_free(self, nbytes: int | None = None) -> int:
        """How many more sessions (of `nbytes` each, if given) fit right now."""
        slots = max(0, self.session_limit - self.active)
        if nbytes is None or nbytes <= 0:
            return slots
        return min(slots, max(0, self.ledger.free) // nbytes)

    def sessions_fit(self, nbytes: int) -> int:
        """How many sessions of `nbytes` each an empty server admits (memory, session limit and
        the per-session cap): 0 if one is above --max-session-bytes."""
        if nbytes > self.max_session_bytes:
            return 0
        return min(self.session_limit, self.ledger.capacity // max(1, nbytes))

    # ---- admission ----
    def _blocker(self, nbytes: int, identity: str | None) -> str | None:
        """Why `nbytes` for `identity` cannot be admitted now (a reason label), or None."""
        if self.active >= self.session_limit:
            return SESSIONS if self.session_limit >= self.max_sessions else COMPUTE
        if self.max_per_client and identity is not None and \
                self._per_identity.get(identity, 0) >= self.max_per_client:
            return CLIENT_QUOTA
        if nbytes > self.ledger.free:
            return MEMORY
        return None

    def _refusal(self, reason: str, nbytes: int) -> Refused:
        if reason == MEMORY:
            msg = (f"not enough device memory: the session needs {nbytes} bytes, "
                   f"{max(0, self.ledger.free)} of {self.ledger.capacity} are free")
        elif reason == CLIENT_QUOTA:
            held = f"{self.max_per_client} session" + "s" * (self.max_per_client != 1)
            msg = f"this client already holds {held}, its quota (--max-sessions-per-client); end one first"
        elif reason == SESSIONS:
            msg = f"session limit reached: {self.active} of {self.max_sessions} sessions active (--max-sessions)"
        else:
            msg = (f"session limit reached: {self.active} of {self.session_limit} sessions active, the compute "
                   f"limit (measured throughput / --target-fps)")
        return Refused(reason, msg, self.retry_after_s)

    def admit(self, key: str, nbytes: int, wait: bool = False, timeout_s: float = 0.0,
              cancelled: threading.Event | None = None, identity: str | None = None) -> float:
        """Reserve `nbytes` for `key` of client `identity` (for the quota; None: not counted)
        or raise Refused / Cancelled. Returns seconds waited."""
        if nbytes > self.ledger.capacity:
            raise Refused(MEMORY, f"the session needs {nbytes} bytes, more than the server's whole "
                                  f"capacity of {self.ledger.capacity} bytes; ask for a smaller cache "
                                  f"or input size", None)
        if nbytes > self.max_session_bytes:
            raise Refused(SESSION_BYTES, f"the session needs {nbytes} bytes, more than the largest session "
                                         f"this server admits ({self.max_session_bytes} bytes, "
                                         f"--max-session-bytes); ask for a smaller cache or input size", None)
        start = time.monotonic()
        with self._cond:
            if self._draining:
                raise Refused(DRAINING, "the server is draining; connect to another replica", None)
            blocker = self._blocker(nbytes, identity)
            if blocker is None and not self._queue:
                self._grant(key, nbytes, identity)
                admitted = True
            else:
                admitted = False
                if not wait:
                    # a session that fits still queues behind earlier waiters (FIFO)
                    head = self._queue[0] if self._queue else None
                    raise self._refusal(blocker or (head and self._blocker(head.nbytes, head.identity))
                                        or MEMORY, nbytes)
                if len(self._queue) >= self.queue_size:
                    raise Refused(QUEUE_FULL, f"the admission queue is full ({self.queue_size} waiting)",
                                  self.retry_after_s)
                waiter = _Waiter(key, nbytes, identity)
                self._queue.append(waiter)
                deadline = start + timeout_s
                try:
                    while not waiter.granted:
                        if self._draining:
                            raise Refused(DRAINING, "the server is draining; connect to another replica")
                        if cancelled is not None and cancelled.is_set():
                            raise Cancelled()
                        remaining = deadline - time.monotonic()
                        if remaining <= 0:
                            raise Refused(QUEUE_TIMEOUT,
                                          f"no capacity freed within {timeout_s:.3g} s in the admission queue",
                                          self.retry_after_s)
                        self._cond.wait(min(remaining, 0.1))
                except BaseException:
                    if waiter in self._queue:
                        self._queue.remove(waiter)
                    self._cond.notify_all()  # the next waiter may fit now
                    raise
                admitted = True
        if admitted:
            self._on_change()
        return time.monotonic() - start

    def _grant(self, key: str, nbytes: int, identity: str | None) -> None:
        if not self.ledger.try_reserve(key, nbytes):  # checked under the same lock: cannot happen
            raise RuntimeError("ledger refused a checked reservation")
        if identity is not None:
            self._identity_of[key] = identity
            self._per_identity[identity] = self._per_identity.get(identity, 0) + 1

    def _serve_queue(self) -> None:
        """Grant waiters in FIFO order while the head fits (call with the lock held)."""
        while self._queue and self._blocker(self._queue[0].nbytes, self._queue[0].identity) is None:
            waiter = self._queue.popleft()
            self._grant(waiter.key, waiter.nbytes, waiter.identity)
            waiter.granted = True
        self._cond.notify_all()

    def release(self, key: str) -> int:
        """Give `key`'s reservation back and admit waiters that now fit."""
        with self._cond:
            freed = self.ledger.release(key)
            identity = self._identity_of.pop(key, None)
            if identity is not None:
                left = self._per_identity[identity] - 1
                if left:
                    self._per_identity[identity] = left
                else:
                    del self._per_identity[identity]
            self._serve_queue()
        self._on_change()
        return freed

    def sessions_of(self, identity: str) -> int:
        """Sessions `identity` holds now."""
        with self._cond:
            return self._per_identity.get(identity, 0)

    def start_drain(self) -> None:
        """Refuse every new and waiting session from now on."""
        with self._cond:
            self._draining = True
            self._cond.notify_all()
