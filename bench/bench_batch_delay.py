"""Lock-step sessions through the server with and without the batch delay (`--max-batch-delay-ms`).

A loopback server in this process (tiny reference model, CPU, float32, xstream INT4 L_max 1024,
raw RGB8 frames at 70x98, torch on one thread) and N clients in lock step (each sends its next
frame when its result is back), for N = 1, 2, 4 and delays 0, 2 and 10 ms: ms per frame per
session, frames/s in all, and the frames per forward pass (the worker's frames / passes).
Bounded: `--frames` frames per session, every run under a minute on 2 cores.
Writes bench/results/batch_delay.md.

    .venv/bin/python bench/bench_batch_delay.py [--frames 16]
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

import grpc
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine
from _report import table, write
from grpc_common import CLIENT_OPTIONS, load_tiny_model, rgb_frames, start_server, stream_session

H, W = 70, 98
DELAYS_MS = (0.0, 2.0, 10.0)
SESSIONS = (1, 2, 4)
STAGGERS_S = (0.0, 0.02)  # clients start together, or 20 ms apart (out of phase, as real clients start)


def run(model, n: int, delay_ms: float, frames, stagger_s: float) -> tuple[float, float, float]:
    """(ms per frame per session, frames/s in all, frames per pass) for n lock-step sessions, client i
    starting i * stagger_s after the first."""
    from xstreamvggt import wire
    from xstreamvggt.cache import CacheConfig
    from xstreamvggt.v1 import reconstruction_pb2_grpc as pb_grpc

    cache = CacheConfig(policy="xstream", max_tokens=1024, kv_bits=4)
    cache_pb = wire.cache_settings_message(cache)
    server = start_server(model, default_cache=cache, batching=True, max_batch_size=8,
                          max_batch_delay_ms=delay_ms, torch_threads=1)
    seconds = [0.0] * n
    try:
        def client(i: int) -> None:
            time.sleep(i * stagger_s)
            with grpc.insecure_channel(f"127.0.0.1:{server.port}", options=CLIENT_OPTIONS) as channel:
                dt, results = stream_session(pb_grpc.ReconstructionStub(channel), frames, cache_pb, lockstep=True)
                assert len(results) == len(frames), f"session {i}: {len(results)} of {len(frames)} results"
                seconds[i] = dt

        threads = [threading.Thread(target=client, args=(i,)) for i in range(n)]
        t0 = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        wall = time.perf_counter() - t0
        per_pass = server.worker.frames / max(1, server.worker.batches)
    finally:
        server.stop(0)
    return 1000 * max(seconds) / len(frames), n * len(frames) / wall, per_pass


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=16)
    args = ap.parse_args()
    torch.set_num_threads(1)
    model = load_tiny_model()
    frames = rgb_frames(args.frames, H, W)
    rows = []
    for n in SESSIONS:
        for delay in DELAYS_MS:
            row = [n, f"{delay:g}"]
            for stagger in STAGGERS_S:
                ms, fps, per_pass = run(model, n, delay, frames, stagger)
                row += [f"{ms:.1f}", f"{fps:.1f}", f"{per_pass:.2f}"]
            rows.append(row)
            print(rows[-1], file=sys.stderr, flush=True)
    text = "\n".join([
        "# Batch delay: lock-step sessions, frames per pass",
        "",
        f"Machine: {machine()}; `bench/bench_batch_delay.py --frames {args.frames}`. Loopback server in this process, "
        f"tiny reference model, CPU, float32, torch on 1 thread, xstream INT4 L_max 1024, raw RGB8 {W}x{H}, "
        "`--max-batch-size 8`; N clients in lock step (the next frame after the previous result), starting "
        "together or 20 ms apart.",
        "",
        table(["sessions", "--max-batch-delay-ms", "together: ms/frame per session", "frames/s in all",
               "frames per pass", "20 ms apart: ms/frame per session", "frames/s in all", "frames per pass"], rows),
        "",
        "Reading it: without a delay, lock-step sessions fall out of phase and stay there: a session's "
        "next frame arrives while the others' pass runs, so passes alternate between phase groups. With one, a "
        "round that is not full waits (up to the delay, counted from the round) for the sessions between "
        "frames, which need one client round trip; once they share a pass they stay together. On this CPU a "
        "pass of k frames costs about k frames, so frames/s moves little; on a GPU, where a batch of 8 costs "
        "little more than one frame, frames per pass is the multiplier. One session never waits.",
        "",
    ])
    write("batch_delay", text)


if __name__ == "__main__":
    main()
