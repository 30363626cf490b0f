"""Aggregate frames per second with 1, 2, 4 and 8 concurrent sessions, with and without
cross-session batching.

One loopback server (tiny reference model, CPU, float32, xstream cache L_max 512 4-bit) per
batching mode; N client threads each stream `--frames` raw RGB8 frames (pipelined, WAIT
backpressure) at the same input size, all starting together. Aggregate fps = all frames /
wall time from the first frame sent to the last result; mean batch = frames per forward pass.
Best of `--repeats` runs per cell, the two modes alternating run by run (shared machine).

    .venv/bin/python bench/bench_concurrency.py [--frames 12] [--repeats 2] [--height 70 --width 98]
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
from _report import RESULTS, pyplot, write
from grpc_common import CLIENT_OPTIONS, load_tiny_model, rgb_frames, start_server, stream_session

SESSIONS = (1, 2, 4, 8)


def run_cell(stub, n_sessions: int, frames, cache_pb) -> tuple[float, float]:
    """(aggregate fps, mean batch size over the results)."""
    out: dict[int, tuple] = {}
    barrier = threading.Barrier(n_sessions)

    def client(k):
        barrier.wait()
        out[k] = stream_session(stub, frames, cache_pb)

    t0 = time.perf_counter()
    threads = [threading.Thread(target=client, args=(k,)) for k in range(n_sessions)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    results = [r for _, res in out.values() for r in res]
    assert len(results) == n_sessions * len(frames), "lost frames"
    return len(results) / wall, sum(r.batch_size for r in results) / len(results)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--height", type=int, default=70)
    ap.add_argument("--width", type=int, default=98)
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    from xstreamvggt import wire
    from xstreamvggt.cache.config import CacheConfig
    from xstreamvggt.v1 import reconstruction_pb2_grpc as pb_grpc

    cache_cfg = CacheConfig(policy="xstream", max_tokens=512, kv_bits=4)
    cache_pb = wire.cache_settings_message(cache_cfg)
    model = load_tiny_model()
    frames = rgb_frames(args.frames, args.height, args.width)
    table: dict[tuple[int, bool], tuple[float, float]] = {}
    stubs, servers, channels = {}, [], []
    for batching in (True, False):
        server = start_server(model, default_cache=cache_cfg, batching=batching, max_batch_size=8)
        channel = grpc.insecure_channel(f"127.0.0.1:{server.port}", options=CLIENT_OPTIONS)
        stubs[batching] = pb_grpc.ReconstructionStub(channel)
        stream_session(stubs[batching], frames[:2], cache_pb)  # warm-up
        servers.append(server)
        channels.append(channel)
    # the two modes alternate run by run, so both see the same load of the shared machine
    for n in SESSIONS:
        for _ in range(args.repeats):
            for batching in (True, False):
                fps, batch = run_cell(stubs[batching], n, frames, cache_pb)
                if fps > table.get((n, batching), (0.0, 0.0))[0]:
                    table[(n, batching)] = (fps, batch)
        for batching in (True, False):
            fps, batch = table[(n, batching)]
            print(f"sessions {n} batching {batching}: {fps:.1f} fps, mean batch {batch:.2f}", file=sys.stderr)
    for channel in channels:
        channel.close()
    for server in servers:
        server.stop(0.2)

    lines = [
        "# Aggregate throughput with concurrent sessions, with and without cross-session batching",
        "",
        f"Machine: {machine()}.",
        f"Model: tiny reference (4.6M parameters), CPU, float32, torch threads {args.threads}; cache xstream "
        f"L_max 512, 4-bit; input {args.width}x{args.height}; {args.frames} frames per session, pipelined; "
        f"best of {args.repeats}.",
        "",
        "| sessions | batching: aggregate fps | mean batch | no batching: aggregate fps | speed-up |",
        "| --- | --- | --- | --- | --- |",
    ]
    for n in SESSIONS:
        (fb, bb), fn = table[(n, True)], table[(n, False)][0]
        lines.append(f"| {n} | {fb:.1f} | {bb:.2f} | {fn:.1f} | {fb / fn:.2f}x |")
    lines += ["", "Batching runs frame attention, MLPs and heads for all sessions in one forward (global "
              "attention per session against its own cache); without it the worker steps the sessions one "
              "by one, round robin. On a small CPU the gain comes from fewer, larger kernel calls; on a GPU it "
              "is much larger (one launch sequence for the whole batch).", ""]
    write("grpc_concurrency", "\n".join(lines))
    plot(table, RESULTS / "grpc_concurrency.png", f"{args.width}x{args.height}, tiny model, CPU")
    return 0


def plot(table, path: Path, subtitle: str) -> None:
    """Aggregate fps vs sessions, with and without batching."""
    plt = pyplot()
    if plt is None:  # the plot extra is optional
        return
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=120)
    for batching, label in ((True, "cross-session batching"), (False, "no batching")):
        ax.plot(SESSIONS, [table[(n, batching)][0] for n in SESSIONS], marker="o", label=label)
    ax.set_xscale("log", base=2)
    ax.set_xticks(SESSIONS, [str(n) for n in SESSIONS])
    ax.set_xlabel("concurrent sessions")
    ax.set_ylabel("aggregate frames / s")
    ax.set_title(f"Server throughput ({subtitle})", fontsize=9)
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
