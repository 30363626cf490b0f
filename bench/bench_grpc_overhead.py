"""Frames per second end to end through gRPC vs in process, same model, same frames.

The tiny reference model (4.6M parameters), a bounded xstream cache (L_max 1024, 4-bit),
raw RGB8 frames at two sizes. In process: `StreamingSession.step` in a loop. Through gRPC: a
loopback server in this process, one session; "pipelined" sends frames as fast as flow
control allows (WAIT backpressure, 4-frame queue), "lock-step" sends the next frame only after
the previous result arrived (the latency-bound client). Each cell is the best of `--repeats`
runs (the machine is shared; the best run is the least disturbed).

    .venv/bin/python bench/bench_grpc_overhead.py [--frames 24] [--repeats 3]
"""

from __future__ import annotations

import argparse
import sys
import time

import grpc
import torch

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parent))
from _machine import machine
from _report import write
from grpc_common import CLIENT_OPTIONS, load_tiny_model, rgb_frames, start_server, stream_session

SIZES = [(70, 98), (224, 294)]


def in_process_fps(model, frames, cache_cfg) -> float:
    from xstreamvggt.session import StreamingSession

    s = StreamingSession(model, cache_config=cache_cfg)
    tensors = [torch.from_numpy(f.transpose(2, 0, 1).astype("float32") / 255.0) for f in frames]
    with torch.no_grad():
        t0 = time.perf_counter()
        for t in tensors:
            s.step(t)
        dt = time.perf_counter() - t0
    s.close()
    return len(frames) / dt


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1,
                    help="torch intra-op threads for both paths (1: fair on a small shared machine)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    from xstreamvggt import wire
    from xstreamvggt.cache.config import CacheConfig
    from xstreamvggt.v1 import reconstruction_pb2_grpc as pb_grpc

    cache_cfg = CacheConfig(policy="xstream", max_tokens=1024, kv_bits=4)
    cache_pb = wire.cache_settings_message(cache_cfg)
    model = load_tiny_model()
    server = start_server(model, default_cache=cache_cfg)
    channel = grpc.insecure_channel(f"127.0.0.1:{server.port}", options=CLIENT_OPTIONS)
    stub = pb_grpc.ReconstructionStub(channel)
    rows = []
    for h, w in SIZES:
        frames = rgb_frames(args.frames, h, w)
        in_process_fps(model, frames[:2], cache_cfg)  # warm-up
        best = {"in": 0.0, "pipe": 0.0, "lock": 0.0}
        for _ in range(args.repeats):
            best["in"] = max(best["in"], in_process_fps(model, frames, cache_cfg))
            dt, res = stream_session(stub, frames, cache_pb)
            assert len(res) == len(frames)
            best["pipe"] = max(best["pipe"], len(frames) / dt)
            dt, res = stream_session(stub, frames, cache_pb, lockstep=True)
            assert len(res) == len(frames)
            best["lock"] = max(best["lock"], len(frames) / dt)
        result_mb = 6 * h * w * 4 / 1e6
        rows.append((f"{w}x{h}", result_mb, best["in"], best["pipe"], best["pipe"] / best["in"], best["lock"],
                     best["lock"] / best["in"]))
        print(f"{w}x{h}: in-process {best['in']:.1f} fps, gRPC pipelined {best['pipe']:.1f}, "
              f"lock-step {best['lock']:.1f}", file=sys.stderr)
    channel.close()
    server.stop(0.2)

    lines = [
        "# gRPC overhead: frames per second through the server vs in process",
        "",
        f"Machine: {machine()}.",
        f"Model: tiny reference (4.6M parameters), CPU, float32; cache xstream L_max 1024, 4-bit; "
        f"{args.frames} frames per run, best of {args.repeats}; raw RGB8 frames in, all float32 outputs back.",
        "",
        "| input (WxH) | result MB/frame | in-process fps | gRPC pipelined fps | ratio | gRPC lock-step fps | ratio |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for size, mb, fin, fpipe, rpipe, flock, rlock in rows:
        lines.append(f"| {size} | {mb:.2f} | {fin:.1f} | {fpipe:.1f} | {rpipe:.2f} | {flock:.1f} | {rlock:.2f} |")
    lines += ["", "ratio = gRPC fps / in-process fps (1.00 = no overhead). Pipelined: the client keeps up to "
              "the queue's 4 frames in flight, so decoding and encoding overlap the model; lock-step pays the "
              "round trip, frame decode and result encode on every frame.", ""]
    write("grpc_overhead", "\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
