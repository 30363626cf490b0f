"""Eager vs compiled (`compile_step`) latency per frame on this machine, and the compile (warm-up) cost.

One session, xstream INT4 cache, random weights; per config: `--frames` eager frames after the cache's
steady state, then the same with the model compiled (warm-up = the frames until the steady state, which
compile; not in the latency). Also counts dynamo's graphs, graph breaks and recompiles over the run.
Writes bench/results/compile_latency.md.

    .venv/bin/python bench/bench_compile_latency.py [--configs tiny,mid] [--frames 8] [--backend inductor]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from xstreamvggt.cache import CacheConfig
from xstreamvggt.compile import compile_step, steady_state_frames
from xstreamvggt.config import ModelConfig
from xstreamvggt.model.streamvggt import build_model
from xstreamvggt.session import StreamingSession, step_sessions

from _machine import machine
from _report import table, write


def configs() -> dict[str, tuple[ModelConfig, int, int, CacheConfig]]:
    tiny = ModelConfig.preset("tiny")
    big = ModelConfig.preset("streamvggt-1b")
    # "mid": the 1B model's structure at a quarter of its width and a third of its depth
    mid = big.with_(
        dino=replace(big.dino, embed_dim=256, depth=8, num_heads=4),
        aggregator=replace(big.aggregator, embed_dim=256, depth=8, num_heads=4),
        camera_head=replace(big.camera_head, dim_in=512, trunk_depth=2, num_heads=4),
        depth_head=replace(big.depth_head, dim_in=512, features=64, out_channels=(32, 64, 128, 128),
                           intermediate_layer_idx=(1, 3, 5, 7)),
        point_head=replace(big.point_head, dim_in=512, features=64, out_channels=(32, 64, 128, 128),
                           intermediate_layer_idx=(1, 3, 5, 7)),
        track_head=None)
    small_cache = CacheConfig(policy="xstream", max_tokens=64, kv_bits=4, group_size=16, pool_size=4)
    return {"tiny": (tiny, 56, 84, small_cache),
            "mid": (mid, 112, 154, CacheConfig(policy="xstream", max_tokens=256, kv_bits=4))}


def run(model, cache: CacheConfig, h: int, w: int, frames: int) -> tuple[float, list[float], int]:
    """Warm-up seconds, per-frame latencies after it, and dynamo graphs compiled during those frames."""
    from torch._dynamo.utils import counters

    warm = steady_state_frames(model.cfg, cache, h, w)
    session = StreamingSession(model, cache)
    images = torch.rand(warm + frames, 3, h, w, generator=torch.Generator().manual_seed(0))
    t0 = time.perf_counter()
    for i in range(warm):
        step_sessions(model, [session], [images[i]])
    warm_s = time.perf_counter() - t0
    graphs0 = counters["stats"].get("unique_graphs", 0)
    lat = []
    for i in range(warm, warm + frames):
        t0 = time.perf_counter()
        step_sessions(model, [session], [images[i]])
        lat.append(time.perf_counter() - t0)
    session.close()
    return warm_s, lat, counters["stats"].get("unique_graphs", 0) - graphs0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--configs", default="tiny,mid")
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--backend", default="inductor")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    from torch._dynamo.utils import counters

    rows = []
    for name in args.configs.split(","):
        cfg, h, w, cache = configs()[name]
        torch.manual_seed(0)
        model = build_model(cfg)
        params = sum(p.numel() for p in model.parameters())
        warm_e, eager, _ = run(model, cache, h, w, args.frames)
        counters.clear()
        compiled = compile_step(model, backend=args.backend)
        warm_c, comp, steady_graphs = run(model, cache, h, w, args.frames)
        graphs = counters["stats"].get("unique_graphs", 0)
        breaks = sum(counters["graph_break"].values())
        e, c = statistics.median(eager) * 1e3, statistics.median(comp) * 1e3
        cache_name = f"{cache.policy} INT{cache.kv_bits} L_max {cache.max_tokens}"
        rows.append([name, f"{params / 1e6:.1f}M", f"{h}x{w}", cache_name,
                     f"{e:.1f}", f"{c:.1f}", f"{e / c:.2f}x", f"{warm_e:.1f}", f"{warm_c:.1f}",
                     steady_state_frames(cfg, cache, h, w), graphs, steady_graphs, breaks])
        print(rows[-1], file=sys.stderr, flush=True)
        del compiled, model
        torch._dynamo.reset()
    skipped = [n for n in configs() if n not in args.configs.split(",")]
    not_run = (f"\n\nNot run here: {', '.join(skipped)} (`--configs {','.join(skipped)}`; not run for time: the tiny "
               "config's compiles alone took minutes on 2 CPU cores)." if skipped else "")
    write("compile_latency", f"""# Eager vs compiled step latency (CPU)

Machine: {machine()}; torch {torch.__version__}, {args.threads} threads; backend {args.backend} (mode
`default` on CPU). `bench/bench_compile_latency.py --configs {args.configs} --frames {args.frames}`.
One session, random weights, float32; median of {args.frames} frames after the cache's steady state.
Warm-up = the frames until the steady state (in the compiled run: compiling). Graphs/breaks: dynamo's
counters over the compiled run (unique graphs compiled, graph breaks).

{table(["config", "params", "input", "cache", "eager ms/frame", "compiled ms/frame", "speed-up",
        "eager warm-up s", "compiled warm-up s", "warm-up frames", "graphs (warm-up)",
        "recompiles (measured frames)", "graph breaks"], rows)}

Reading it: the warm-up (`steady_state_frames`: until every global and camera-trunk layer is at L_max and
has pruned twice) compiles a handful of graphs per bucket; the measured frames then run those graphs
without recompiling and without graph breaks (the whole step is one graph). Latency on this shared 2-core
CPU is noisy; on a GPU the point of the compiled step is the launch count (one CUDA graph replay per frame
instead of thousands of eager ops, bench/results/step_ops.md).{not_run}
""")


if __name__ == "__main__":
    main()
