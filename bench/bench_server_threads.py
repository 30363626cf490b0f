"""`xstreamvggt serve` on the CPU: lock-step frame time by `--torch-threads` (the default leaves a core free).

A server child process (`xstreamvggt serve`, tiny reference model, CPU, float32, xstream INT4 L_max 1024)
per setting, one lock-step client in this process (the next frame after the previous result), raw RGB8
frames at two sizes, 4 warm-up frames then `--frames` measured. Settings: `--torch-threads 1`, every core,
and the default (0: all cores but one, `server.main.cpu_serving_threads`). Bounded: one minute or so.
Writes bench/results/server_threads.md.

    .venv/bin/python bench/bench_server_threads.py [--frames 16]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import grpc

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine
from _report import table, write
from grpc_common import CLIENT_OPTIONS, TINY, rgb_frames, stream_session

SIZES = [(70, 98), (224, 294)]


def main() -> None:
    from xstreamvggt import wire
    from xstreamvggt.cache import CacheConfig
    from xstreamvggt.torch_support import usable_cores
    from xstreamvggt.v1 import reconstruction_pb2_grpc as pb_grpc
    from xstreamvggt_server.launcher import ServerProcess
    from xstreamvggt_server.main import cpu_serving_threads

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=16)
    args = ap.parse_args()
    cores = usable_cores()  # the count the server's default leaves one of
    settings = [("1", ["--torch-threads", "1"]), (f"{cores} (every core)", ["--torch-threads", str(cores)]),
                (f"default ({cpu_serving_threads()})", [])]
    cache = wire.cache_settings_message(CacheConfig(policy="xstream", max_tokens=1024, kv_bits=4))
    rows = []
    for h, w in SIZES:
        frames = rgb_frames(args.frames, h, w)
        for name, flags in settings:
            serve_args = ["--model-config", str(TINY / "config.json"), "--weights", str(TINY / "weights.safetensors"),
                          "--device", "cpu", "--metrics-port", "0", *flags]
            with ServerProcess.start(serve_args, isolate_env=True) as server, \
                    grpc.insecure_channel(f"127.0.0.1:{server.port}", options=CLIENT_OPTIONS) as channel:
                stub = pb_grpc.ReconstructionStub(channel)
                stream_session(stub, frames[:4], cache, lockstep=True)  # warm-up
                seconds, results = stream_session(stub, frames, cache, lockstep=True)
            assert len(results) == len(frames)
            rows.append([f"{w}x{h}", name, f"{1000 * seconds / len(frames):.1f}"])
            print(rows[-1], file=sys.stderr, flush=True)
    text = "\n".join([
        "# `serve` on the CPU: lock-step frame time by --torch-threads",
        "",
        f"Machine: {machine()}; `bench/bench_server_threads.py --frames {args.frames}`. One `xstreamvggt serve` "
        "child per row (tiny reference model, CPU, float32, xstream INT4 L_max 1024), one lock-step client "
        "(raw RGB8 frames, the next after the previous result): ms per frame, result received - frame sent.",
        "",
        table(["input", "--torch-threads", "ms/frame"], rows),
        "",
        "Reading it: the model's OpenMP threads spin between ops; on every core they starve the threads "
        "that feed them (gRPC, decoding the frame, encoding the result), so a frame is slower on every "
        "core than on one core fewer, most at small frames, where that work is a larger share.",
        "",
    ])
    write("server_threads", text)


if __name__ == "__main__":
    main()
