"""Per-session KV-cache bytes vs frame count for StreamVGGT-1B at 518x392 (benchmark a).

Real cache objects of the 1.2B model's shapes (24 global layers of 16 heads x 64, 4 camera
trunk blocks of 16 x 128, float16) are fed random keys/values of the right shapes and their
tensors measured (`StreamCache.nbytes()`); beyond what is run for real, the closed-form
budget (`cache_budget(..., max_frames=F)`) gives the curve. Where both exist they must agree
exactly (the script fails otherwise).

    .venv/bin/python bench/bench_cache_memory.py [--real-full 12] [--real-bounded 60] [--frames 1000]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from xstreamvggt.cache import CacheConfig, build_stream_cache, cache_budget
from xstreamvggt.config import ModelConfig

from _machine import machine
from _report import RESULTS, figure, mib, save_figure, table, write

CFG = ModelConfig.preset("streamvggt-1b")
H, W = 392, 518
CONFIGS = {
    "full fp16": CacheConfig("full", kv_bits=16),
    "xstream fp16 (L_max 2048)": CacheConfig("xstream", 2048, 16, kv_bits=16),
    "xstream int4 (L_max 2048, G 64)": CacheConfig("xstream", 2048, 16, kv_bits=4, group_size=64),
    "xstream int4 + camera int4": CacheConfig("xstream", 2048, 16, kv_bits=4, group_size=64, quantize_camera=True),
}


def measure(cfg: CacheConfig, frames: int, tpf: int) -> list[int]:
    """Bytes held after each of `frames` frames of random K/V through real cache objects."""
    sc = build_stream_cache(CFG, cfg, "cpu", torch.float16)
    g = torch.Generator().manual_seed(0)
    agg, cam = CFG.aggregator, CFG.camera_head
    k = torch.randn(1, agg.num_heads, tpf, agg.head_dim, generator=g).half()
    kc = torch.randn(1, cam.num_heads, 1, cam.head_dim, generator=g).half()
    out = []
    for f in range(frames):
        for layer in sc.global_layers:
            kk = k + 0.01 * f  # vary a little from frame to frame
            layer.update(kk, kk)
            layer.after_attention(kk)
        for layer in sc.camera_layers:
            for _ in range(cam.num_iterations):
                layer.update(kc, kc)
                layer.after_attention(kc)
        out.append(sc.nbytes())
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--real-full", type=int, default=12, help="frames run for real with the full cache (~100 MB each)")
    ap.add_argument("--real-bounded", type=int, default=60, help="frames run for real with the bounded caches")
    args = ap.parse_args()
    torch.set_num_threads(1)
    tpf = CFG.tokens_per_frame(H, W)
    frames = list(range(1, args.frames + 1))
    formula = {name: [cache_budget(CFG, c, tpf, 2, max_frames=f).total_bytes for f in frames]
               for name, c in CONFIGS.items()}
    real = {}
    for name, c in CONFIGS.items():
        n = args.real_full if c.policy == "full" else args.real_bounded
        t0 = time.perf_counter()
        real[name] = measure(c, n, tpf)
        print(f"{name}: {n} real frames in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
        for f, (r, b) in enumerate(zip(real[name], formula[name], strict=False), 1):
            if r != b:
                raise SystemExit(f"{name}, frame {f}: measured {r} != formula {b}")
    bounds = {name: (cache_budget(CFG, c, tpf, 2).total_bytes if c.bounded else None) for name, c in CONFIGS.items()}

    marks = [1, 2, 3, 10, 100, 500, 513, 1000]
    rows = []
    for name in CONFIGS:
        row = [name]
        for m in marks:
            cell = mib(formula[name][m - 1])
            if m <= len(real[name]):
                cell += " (real)"
            row.append(cell)
        row.append("-" if bounds[name] is None else mib(bounds[name]))
        rows.append(row)
    last = args.frames
    full_last = formula["full fp16"][last - 1]
    ratios = [[name, mib(formula[name][last - 1]), f"{full_last / formula[name][last - 1]:.1f}x"] for name in CONFIGS]
    parts = cache_budget(CFG, CONFIGS["xstream int4 (L_max 2048, G 64)"], tpf, 2).parts
    text = "\n".join([
        "# KV-cache bytes per session vs frames: StreamVGGT-1B, 518x392 input (1041 tokens per frame)",
        "",
        f"Machine: {machine()}. Bytes are counted from the cache tensors (no GPU needed: the sizes are "
        "the same on any device). `(real)`: measured on real cache objects fed random K/V of the model's "
        f"shapes (float16; frames 1-{args.real_full} for full, 1-{args.real_bounded} for the bounded caches); "
        "the other cells are the closed-form budget `cache_budget(..., max_frames=F)`, which equals the "
        "measurement at every frame that was run for real.",
        "",
        "MiB after F frames:",
        "",
        table(["cache"] + [f"F={m}" for m in marks] + ["bound (any F)"], rows),
        "",
        f"At {last} frames, relative to full fp16:",
        "",
        table(["cache", f"MiB at {last}", "full fp16 / this"], ratios),
        "",
        "L_max 2048 < 2 x 1041, so the global layers keep frame 0 + the current frame (2082 tokens) from "
        "frame 2 on; the camera-trunk caches (4 x 16 heads x 128, one token per refinement step, kept "
        "in 16 bit unless `quantize_camera`) fill their 2048 tokens at frame 512, which is why the bounded "
        "curves still rise until then.",
        "",
        "xstream int4 bound by part (bytes): " + ", ".join(f"{k} {v:,}" for k, v in parts.items()),
        "",
    ])
    write("cache_memory", text)

    if (plot := figure()) is None:
        return 0
    fig, ax = plot
    for name in CONFIGS:
        line, = ax.plot(frames, [b / 2**30 for b in formula[name]], label=f"{name} (budget formula)")
        ax.plot(range(1, len(real[name]) + 1), [b / 2**30 for b in real[name]], "o", ms=3,
                color=line.get_color(), label=f"{name} (real tensors)")
    save_figure(fig, ax, RESULTS / "cache_memory.png", xlabel="frames streamed", ylabel="cache GiB per session",
                log_y=True, title="StreamVGGT-1B KV cache, 518x392", legend_size=7)
    return 0


if __name__ == "__main__":
    sys.exit(main())
