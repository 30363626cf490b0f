"""Per-frame latency vs frame index, full vs xstream cache, on this CPU (benchmark b).

A small random-weight model (the `tiny` preset: 4 aggregator layers of 128 channels, same
structure as StreamVGGT) streams 112x154 frames (93 tokens per frame) through
`StreamingSession` with one torch thread. `full` attends to an ever longer cache; `xstream`
(L_max 2048, the paper's default) stays flat once 2048 tokens are reached (frame 22).

    .venv/bin/python bench/bench_cache_latency.py [--frames 300] [--height 112 --width 154]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from xstreamvggt.cache import CacheConfig
from xstreamvggt.config import ModelConfig

from _machine import machine
from _report import RESULTS, figure, save_figure, table, write

CONFIGS = {
    "full (fp32)": CacheConfig("full", kv_bits=16),
    "xstream L_max 2048 (fp32)": CacheConfig("xstream", 2048, 16, kv_bits=16),
    "xstream L_max 2048 (int4)": CacheConfig("xstream", 2048, 16, kv_bits=4, group_size=64),
}


def run(model, cfg: CacheConfig, frames: torch.Tensor) -> list[float]:
    from xstreamvggt.session import StreamingSession

    s = StreamingSession(model, cfg)
    times = []
    with torch.no_grad():
        for f in frames:
            t0 = time.perf_counter()
            s.step(f)
            times.append(time.perf_counter() - t0)
    return times


def slope_ms_per_frame(times: list[float], start: int) -> float:
    xs = list(range(start, len(times)))
    ys = [t * 1e3 for t in times[start:]]
    mx, my = statistics.fmean(xs), statistics.fmean(ys)
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / sum((x - mx) ** 2 for x in xs)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--height", type=int, default=112)
    ap.add_argument("--width", type=int, default=154)
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    from xstreamvggt.model.streamvggt import build_model

    model = build_model(ModelConfig.preset("tiny"))
    tpf = model.cfg.tokens_per_frame(args.height, args.width)
    g = torch.Generator().manual_seed(0)
    base = torch.rand(3, args.height, args.width, generator=g)
    frames = torch.stack([(base + 0.02 * i * torch.rand(3, 1, 1, generator=g)).clamp(0, 1)
                          for i in range(args.frames)])
    res = {}
    for name, cfg in CONFIGS.items():
        t0 = time.perf_counter()
        res[name] = run(model, cfg, frames)
        print(f"{name}: {time.perf_counter() - t0:.0f} s", file=sys.stderr)

    w = 10  # frames averaged (median) at the start and the end
    start = 30  # past xstream's fill-up (2048 / 93 = 22 frames)
    rows = []
    last_full = statistics.median(res["full (fp32)"][-w:])
    for name, ts in res.items():
        first = statistics.median(ts[1:1 + w])
        last = statistics.median(ts[-w:])
        rows.append([name, f"{first * 1e3:.0f}", f"{last * 1e3:.0f}", f"{slope_ms_per_frame(ts, start):.3f}",
                     f"{last_full / last:.2f}x"])
    text = "\n".join([
        f"# Per-frame latency vs frame index: full vs xstream ({args.frames} frames, CPU)",
        "",
        f"Machine: {machine()}.",
        f"Model: `tiny` preset, random weights (4 aggregator layers x 128 channels, 2 heads of 64; camera trunk 2 "
        f"blocks; DPT heads), {args.height}x{args.width} input = {tpf} tokens per frame, float32, batch 1, "
        "`StreamingSession.step` timed end to end (aggregator, camera head, depth and point heads).",
        "",
        table(["cache", f"ms/frame, frames 1-{w}", f"ms/frame, last {w}", f"slope ms/frame (frames {start}+)",
               "speed-up of this vs full at the last frame"], rows),
        "",
        f"Medians over {w} frames; the slope is a least-squares fit. `full` attends to "
        f"{args.frames * tpf} tokens per layer at the last frame, `xstream` to at most 2048 + {tpf}. The paper "
        "reports a 5.48x speed-up for the 1.2B model on a GPU at its longest sequences; on this small model the "
        "fixed cost of the heads (which do not depend on the cache) dominates, so the ratio here is smaller and "
        "keeps growing with the stream length (the full slope is linear in frames). The CPU is shared with other "
        "jobs, so single frames are noisy.",
        "",
    ])
    write("cache_latency", text)

    if (plot := figure()) is None:
        return 0
    fig, ax = plot
    for name, ts in res.items():
        ax.plot(range(len(ts)), [t * 1e3 for t in ts], lw=0.8, label=name)
    save_figure(fig, ax, RESULTS / "cache_latency.png", xlabel="frame index", ylabel="ms per frame",
                title=f"Per-frame latency, tiny model, {args.height}x{args.width} ({tpf} tokens/frame), CPU",
                legend_size=10)
    return 0


if __name__ == "__main__":
    sys.exit(main())
