"""Load generator: N concurrent sessions x M frames at a target FPS per session (asyncio client).

Every session checks that each frame it sent came back exactly once and in order (a frame the
server reports as dropped counts as accounted for, but fails `--strict`).
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass, field

import numpy as np

from xstreamvggt_client.errors import XStreamError
from xstreamvggt_client.runner import latency_summary
from xstreamvggt_client.wire import SessionConfig


@dataclass
class SessionReport:
    index: int
    sent: int = 0
    sequence_numbers: list[int] = field(default_factory=list)
    dropped: list[int] = field(default_factory=list)
    latencies_s: list[float] = field(default_factory=list)
    refusals: int = 0
    retries: int = 0
    granted_budget_bytes: int = 0
    error: str | None = None
    started: float = float("nan")
    finished: float = float("nan")

    def complete(self, frames: int, strict: bool) -> bool:
        """Every frame back once and in order (and, strict, none dropped)."""
        seqs = self.sequence_numbers
        once_in_order = seqs == sorted(set(seqs))
        accounted = sorted(seqs + self.dropped) == list(range(frames))
        return self.error is None and once_in_order and accounted and not (strict and self.dropped)


async def _paced_frames(frames: list, fps: float | None):
    start = time.monotonic()
    for i, f in enumerate(frames):
        if fps:
            delay = start + i / fps - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
        yield f


async def _one_session(client, index: int, frames: list, fps: float | None, config: SessionConfig,
                       timeout: float | None, start_delay: float) -> SessionReport:
    rep = SessionReport(index)
    await asyncio.sleep(start_delay)
    # made before entering, so a session that is never admitted still reports its refusals
    session = client.open_session(config, timeout=timeout)
    rep.started = time.monotonic()
    try:
        async with session:
            rep.granted_budget_bytes = session.info.granted_budget_bytes
            async for r in session.stream(_paced_frames(frames, fps)):
                rep.sequence_numbers.append(r.sequence_number)
                rep.latencies_s.append(r.latency_s)
    except XStreamError as e:
        rep.error = f"{type(e).__name__}: {e}"
    finally:
        rep.finished = time.monotonic()
        stats = session.stats
        rep.sent = stats.sent
        rep.dropped = [d.sequence_number for d in stats.dropped]
        rep.refusals, rep.retries = stats.open.refusals, stats.open.retries
    return rep


async def run_bench_async(client, *, sessions: int, frames: list, fps: float | None, config: SessionConfig,
                          timeout: float | None = None, stagger_s: float = 0.0, strict: bool = False) -> dict:
    """Run the load and return the report (see `format_report`)."""
    t0 = time.monotonic()
    reports = await asyncio.gather(*[
        _one_session(client, i, frames, fps, config, timeout, i * stagger_s) for i in range(sessions)
    ])
    wall = time.monotonic() - t0
    total = sum(len(r.sequence_numbers) for r in reports)
    lat = [x for r in reports for x in r.latencies_s]
    per_session_fps = [
        len(r.sequence_numbers) / (r.finished - r.started) if r.finished > r.started else 0.0 for r in reports
    ]
    complete = [r.complete(len(frames), strict) for r in reports]
    return {
        "sessions": sessions,
        "frames_per_session": len(frames),
        "target_fps_per_session": fps,
        "frame_size": None if config.frame_size is None else list(config.frame_size),
        "wall_seconds": round(wall, 3),
        "frames_received": total,
        "frames_dropped": sum(len(r.dropped) for r in reports),
        "aggregate_fps": round(total / wall, 3) if wall > 0 else None,
        "per_session_fps": [round(f, 3) for f in per_session_fps],
        "latency_ms": latency_summary(lat),
        "refusals": sum(r.refusals for r in reports),
        "retries": sum(r.retries for r in reports),
        "errors": [r.error for r in reports if r.error],
        "all_frames_once_in_order": all(complete),
        "sessions_complete": int(sum(complete)),
        "per_session": [
            {"index": r.index, "received": len(r.sequence_numbers), "dropped": len(r.dropped), "sent": r.sent,
             "complete": c, "refusals": r.refusals, "granted_budget_bytes": r.granted_budget_bytes,
             "error": r.error}
            for r, c in zip(reports, complete, strict=True)
        ],
    }


# Distinct synthetic frames at most; longer runs repeat them (30 frames of 4000x4000 took 1.4 GB).
SYNTHETIC_DISTINCT_FRAMES = 16


def synthetic_frames(count: int, height: int, width: int, seed: int = 0) -> list[np.ndarray]:
    """Smooth moving RGB8 patterns [H, W, 3] (cheap to make, compress like camera images); at most
    SYNTHETIC_DISTINCT_FRAMES distinct arrays, repeated in order for longer runs."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    distinct: list[np.ndarray] = []
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi, 3)
    for i in range(min(count, SYNTHETIC_DISTINCT_FRAMES)):
        chans = [0.5 + 0.5 * np.sin(x / (9 + 3 * c) + y / (13 + 2 * c) + phase[c] + 0.2 * i) for c in range(3)]
        distinct.append((np.stack(chans, -1) * 255).astype(np.uint8))
    return [distinct[i % len(distinct)] for i in range(count)]


def format_report(rep: dict) -> str:
    """A markdown table of the report."""
    lat = rep["latency_ms"]
    rows = [
        ("sessions x frames", f"{rep['sessions']} x {rep['frames_per_session']}"),
        ("frame size (H x W)", " x ".join(str(v) for v in rep["frame_size"])),
        ("target FPS per session", rep["target_fps_per_session"] or "unpaced"),
        ("wall time (s)", rep["wall_seconds"]),
        ("frames received / dropped", f"{rep['frames_received']} / {rep['frames_dropped']}"),
        ("aggregate FPS", rep["aggregate_fps"]),
        ("per-session FPS", ", ".join(str(f) for f in rep["per_session_fps"])),
        ("latency p50 / p95 / p99 (ms)", f"{lat['p50']} / {lat['p95']} / {lat['p99']}"),
        ("refusals / retries", f"{rep['refusals']} / {rep['retries']}"),
        ("errors", "; ".join(rep["errors"]) or "none"),
        ("every frame once, in order", "yes" if rep["all_frames_once_in_order"] else "NO"),
    ]
    return "\n".join(["| metric | value |", "| --- | --- |", *(f"| {k} | {v} |" for k, v in rows)])
