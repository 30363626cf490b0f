"""The bounded decode pool: at most `slots` frames are turned into model input at once.

Turning a client frame into model input (JPEG/PNG decode, or raw/float bytes, then the resize of
`xstreamvggt.images.to_model_input`) costs host memory proportional to the frame's pixels, up
to DECODE_BYTES_PER_PIXEL x `--max-frame-pixels` for the largest frame the server accepts (and
seconds of CPU). Readers of every stream decode through one `DecodePool`, so the worst case is
`slots` x that, whatever the clients send; the server reserves it once at start
(`DecodeReservation`: out of the device memory on a CPU server, where the device is the host,
like the batch workspace). Frame sizes are checked from the image header before a frame enters
the pool (`codec.check_frame`), so an oversized frame costs no decode at all.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, TypeVar

if TYPE_CHECKING:
    from .config import ServerConfig

# Peak host bytes per frame pixel of decode + to_model_input, measured (peak RSS, 2048x2048,
# Pillow 11, numpy 2): 8-bit JPEG 13, 8-bit PNG 17, RGBA PNG 20, 16-bit PNG 42 (the float path).
# Rounded up for allocator slack.
DECODE_BYTES_PER_PIXEL = 48
CPU_SLOTS, CUDA_SLOTS = 1, 4  # default pool sizes (--decode-threads 0)
WAIT_STEP_S = 0.1  # a reader waiting for a slot re-checks this often whether its session ended

T = TypeVar("T")


def decode_slot_bytes(max_frame_pixels: int) -> int:
    """Worst-case host bytes of decoding one frame of `max_frame_pixels` pixels."""
    return DECODE_BYTES_PER_PIXEL * int(max_frame_pixels)


@dataclass(frozen=True)
class DecodeReservation:
    """What the decode pool holds: `slots` x `slot_bytes` (the largest allowed frame's decode)."""

    slots: int
    slot_bytes: int

    @property
    def total_bytes(self) -> int:
        return self.slots * self.slot_bytes


@dataclass
class DecodeStats:
    """Counts of the pool (for tests, logs and the bench): jobs started and finished, slots in
    use now, and the most slots ever in use at once (`high_water` <= `slots`)."""

    started: int = 0
    finished: int = 0
    in_use: int = 0
    high_water: int = 0


def decode_reservation(cfg: ServerConfig, cuda: bool = False) -> DecodeReservation:
    """The server's decode pool: `--decode-threads` slots (default: CPU_SLOTS on a CPU server, where
    every slot comes off the sessions' capacity; CUDA_SLOTS on CUDA, where decoding uses host memory,
    not the device's) for frames of `--max-frame-pixels`."""
    slots = cfg.decode_threads or (CUDA_SLOTS if cuda else CPU_SLOTS)
    return DecodeReservation(slots, decode_slot_bytes(cfg.max_frame_pixels))


class DecodePool:
    """Runs decode jobs on the caller's thread, at most `reservation.slots` at once.

    The caller (a stream's reader thread) blocks for a slot; a reader whose session ends while it
    waits gives up (`run` returns None). The pool owns no threads: every stream already has its
    reader, and what needs bounding is the number of decodes in flight, not who runs them."""

    def __init__(self, reservation: DecodeReservation) -> None:
        if reservation.slots < 1:
            raise ValueError(f"the decode pool needs at least one slot, got {reservation.slots}")
        self.reservation = reservation
        self._slots = threading.BoundedSemaphore(reservation.slots)
        self._lock = threading.Lock()
        self._stats = DecodeStats()

    @property
    def stats(self) -> DecodeStats:
        with self._lock:
            return DecodeStats(**vars(self._stats))

    def run(self, job: Callable[[], T], given_up: Callable[[], bool] = lambda: False) -> T | None:
        """`job()` in a free slot; None, without running it, if `given_up()` turns true while waiting."""
        while not self._slots.acquire(timeout=WAIT_STEP_S):
            if given_up():
                return None
        try:
            with self._lock:
                s = self._stats
                s.started += 1
                s.in_use += 1
                s.high_water = max(s.high_water, s.in_use)
            return job()
        finally:
            with self._lock:
                self._stats.in_use -= 1
                self._stats.finished += 1
            self._slots.release()
