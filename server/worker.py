"""The batching worker: one thread per device that owns every forward pass.

Each round `RoundRobin` visits the sessions in admission order, starting after the last session the
previous round visited, and takes at most one frame from each until the batch is full: with N
ready sessions and batches of B every session gets a frame within ceil(N / B) rounds. The frames
are grouped by input size and each group runs through one batched `step_sessions` call (or one
`step` per session when batching is off or a group has one frame). Order within a session holds
because a session has at most one frame in flight and its queue is FIFO.

Batch delay (`max_batch_delay_s`): a round that is not full while other live sessions have no frame
ready waits up to that long for them and tops up. Without it, lock-step clients (each sends its next
frame when its result is back) stay out of phase and every pass carries one frame. The wait counts
from the round, not from its oldest frame: out-of-phase lock-step sessions hold frames that already
waited a whole pass, and only a round that waits a client round trip lets the others join (once
joined they stay together). The cost is bounded by the delay per pass.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Protocol, TypeVar

import grpc

from xstreamvggt.v1 import reconstruction_pb2 as pb

from .sessions import Outcome, PendingFrame, ServerSession, SessionRegistry, SessionState

if TYPE_CHECKING:
    import torch

    from xstreamvggt.session import FrameResult, StreamingSession

    from .metrics import Metrics

log = logging.getLogger("xstreamvggt.server")

StepMany = Callable[[Sequence["StreamingSession"], Sequence["torch.Tensor"]], Sequence["FrameResult"]]


class _Ready(Protocol):
    id: str

    def take(self) -> PendingFrame | None: ...


S = TypeVar("S", bound=_Ready)


class RoundRobin:
    """Gathers one round: at most one frame from each session, at most `max_batch_size` frames.

    The next round starts at the session after the last one this round visited (found again by
    id when sessions come and go), so no ready session waits more than ceil(N / batch) rounds."""

    def __init__(self, max_batch_size: int) -> None:
        if max_batch_size < 1:
            raise ValueError(f"max_batch_size must be >= 1, got {max_batch_size}")
        self.max_batch_size = max_batch_size
        self._next_id: str | None = None  # the session the next round starts with
        self._next_index = 0  # its position, for when it has left

    def gather(self, sessions: Sequence[S], limit: int | None = None) -> list[tuple[S, PendingFrame]]:
        """One frame from each ready session, at most `limit` (default `max_batch_size`) frames."""
        n = len(sessions)
        if n == 0:
            return []
        limit = self.max_batch_size if limit is None else limit
        ids = [s.id for s in sessions]
        start = ids.index(self._next_id) if self._next_id in ids else self._next_index % n
        batch: list[tuple[S, PendingFrame]] = []
        visited = 0
        while visited < n and len(batch) < limit:
            session = sessions[(start + visited) % n]
            visited += 1
            frame = session.take()
            if frame is not None:
                batch.append((session, frame))
        self._next_index = (start + visited) % n
        self._next_id = ids[self._next_index]
        return batch


class BatchingWorker:
    """Runs the model for every session of `registry`.

    Single frames run through the session's own `StreamingSession.step(image)`; groups through
    `step_many(streams, images)`, by default the library's `step_sessions(model, streams, images)`.
    """

    def __init__(self, model: torch.nn.Module | None, registry: SessionRegistry, metrics: Metrics,
                 batching: bool = True, max_batch_size: int = 8, step_many: StepMany | None = None,
                 max_batch_delay_s: float = 0.0) -> None:
        self.model = model
        self.registry = registry
        self.metrics = metrics
        self.batching = batching
        self.max_batch_size = max_batch_size
        self.max_batch_delay_s = max_batch_delay_s if batching else 0.0
        if step_many is None:
            from xstreamvggt.session import step_sessions

            def step_many(streams: Sequence[StreamingSession], images: Sequence[torch.Tensor]) -> list[FrameResult]:
                return step_sessions(model, streams, images)
        self._step_many = step_many
        self._rounds = RoundRobin(max_batch_size)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="xsv-worker", daemon=True)
        self.batches = 0
        self.frames = 0
        self.busy_seconds = 0.0

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        self.registry.wake()
        self._thread.join(timeout)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    # ---- the loop ----
    def _run(self) -> None:
        import torch

        with torch.no_grad():
            while not self._stop.is_set():
                batch = self._gather()
                if not batch:
                    self.registry.wait_for_work(0.05)
                    continue
                groups: dict[tuple[int, ...], list[tuple[ServerSession, PendingFrame]]] = defaultdict(list)
                for session, frame in batch:
                    groups[tuple(frame.image.shape)].append((session, frame))
                for items in groups.values():
                    for chunk in ([items] if self.batching else [[item] for item in items]):
                        self._step(chunk)

    def _gather(self) -> list[tuple[ServerSession, PendingFrame]]:
        batch = self._rounds.gather(self.registry.snapshot())
        if batch and self.max_batch_delay_s > 0 and len(batch) < self.max_batch_size:
            batch = self._top_up(batch)
        return batch

    def _top_up(self, batch: list[tuple[ServerSession, PendingFrame]]) -> list[tuple[ServerSession, PendingFrame]]:
        """Wait up to `max_batch_delay_s` for live sessions with no frame ready, adding their frames as
        they come (the batch delay, module docstring)."""
        deadline = time.monotonic() + self.max_batch_delay_s
        while len(batch) < self.max_batch_size and not self._stop.is_set():
            remaining = deadline - time.monotonic()
            taken = {s.id for s, _ in batch}
            others = [s for s in self.registry.snapshot()
                      if s.id not in taken and s.state is SessionState.ACTIVE]
            if not others or remaining <= 0:
                break  # nobody else can send (waiting would only add latency), or the delay is over
            self.registry.wait_for_work(remaining)  # the round just visited them all: wait, then look
            batch += self._rounds.gather(others, limit=self.max_batch_size - len(batch))
        return batch

    def _step(self, items: list[tuple[ServerSession, PendingFrame]]) -> None:
        """One forward pass over `items` (one frame per session, one input size)."""
        t0 = time.monotonic()
        sessions = [s for s, _ in items]
        try:
            if len(items) == 1:
                results: Sequence[FrameResult] = [sessions[0].stream.step(items[0][1].image)]
            else:
                results = self._step_many([s.stream for s in sessions], [f.image for _, f in items])
        except Exception as e:  # the model failed: these sessions end, the server carries on
            log.exception("forward pass failed for %d session(s)", len(items))
            for session in sessions:
                session.end(pb.END_REASON_ERROR, grpc.StatusCode.INTERNAL, f"model step failed: {e}")
                session.complete(None)
            return
        dt = time.monotonic() - t0
        n = len(items)
        self.batches += 1
        self.frames += n
        self.busy_seconds += dt
        self.metrics.compute_latency.observe(dt)
        self.metrics.batch_size.observe(n)
        self.metrics.frames_processed.inc(n)
        for (session, frame), result in zip(items, results, strict=True):
            queue_s = t0 - frame.arrived
            self.metrics.queue_latency.observe(queue_s)
            session.complete(Outcome(frame=frame, result=result, queue_seconds=queue_s,
                                     compute_seconds=dt, batch_size=n))

    @property
    def measured_fps(self) -> float:
        """Frames per busy second so far (0 before the first batch)."""
        return self.frames / self.busy_seconds if self.busy_seconds > 0 else 0.0
