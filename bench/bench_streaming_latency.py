"""Per-frame latency and memory of streaming inference on this machine (CPU by default).

A small configuration (the `tiny` preset with random weights, 224x294 input, 60 frames, full
cache) streamed through one `StreamingSession`. Prints a markdown table, writes it to
bench/results/streaming_latency.md and a latency/memory plot next to it.

    .venv/bin/python bench/bench_streaming_latency.py [--frames 60] [--height 224 --width 294]
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from xstreamvggt.cache import CacheConfig
from xstreamvggt.config import ModelConfig
from xstreamvggt.model.streamvggt import build_model
from xstreamvggt.session import StreamingSession

from _machine import machine
from _report import RESULTS, pyplot, write


def rss_bytes() -> int:
    """Current resident set size of this process."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def peak_rss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux reports KiB


def synthetic_frames(n: int, height: int, width: int, seed: int = 0) -> torch.Tensor:
    """Smooth moving patterns in [0, 1], `[n, 3, H, W]` (content does not change the cost)."""
    g = torch.Generator().manual_seed(seed)
    phase = torch.rand(3, generator=g) * 6.28
    y = torch.linspace(0, 1, height)[:, None]
    x = torch.linspace(0, 1, width)[None, :]
    t = torch.arange(n, dtype=torch.float32)[:, None, None, None] * 0.05
    chans = [0.5 + 0.5 * torch.sin(6 * x + 4 * y + phase[c] + t[:, 0]) for c in range(3)]
    return torch.stack(chans, dim=1).clamp(0, 1)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="tiny")
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--height", type=int, default=224)
    p.add_argument("--width", type=int, default=294)
    p.add_argument("--cache", default="full", choices=("full", "xstream", "sliding", "random"))
    p.add_argument("--cache-tokens", type=int, default=2048)
    p.add_argument("--kv-bits", type=int, default=16)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    p.add_argument("--out", type=Path, default=RESULTS / "streaming_latency.md")
    p.add_argument("--no-plot", action="store_true")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    cfg = ModelConfig.preset(args.preset)
    torch.manual_seed(0)
    rss_before_model = rss_bytes()
    model = build_model(cfg, device=args.device)
    params = sum(t.numel() for t in model.parameters())
    cache_cfg = CacheConfig(policy=args.cache, max_tokens=args.cache_tokens, kv_bits=args.kv_bits)
    session = StreamingSession(model, cache_cfg, device=args.device)
    frames = synthetic_frames(args.frames, args.height, args.width).to(args.device)
    tokens = cfg.tokens_per_frame(args.height, args.width)
    rss_start = rss_bytes()

    lat, rss, cache_b = [], [], []
    for i in range(args.frames):
        t0 = time.perf_counter()
        r = session.step(frames[i])
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        lat.append(time.perf_counter() - t0)
        rss.append(rss_bytes())
        cache_b.append(r.cache_bytes)
    peak = peak_rss_bytes()

    ms = [1000 * x for x in lat]
    steady = sorted(ms[1:]) or ms
    mib = 2 ** 20
    lines = [
        "# Streaming latency (per frame) and memory",
        "",
        f"Machine: {machine()}.",
        "",
        f"Model: `{args.preset}` preset, random weights ({params:,} parameters), float32 on {args.device}. "
        f"Input {args.height}x{args.width} ({tokens} tokens per frame), {args.frames} frames, one session, "
        f"cache `{args.cache}` ({args.kv_bits}-bit"
        + (f", {args.cache_tokens} tokens per layer" if args.cache != "full" else "") + ").",
        "Latency is wall time of `StreamingSession.step` (model + copy of the results to numpy). "
        "RSS is the resident memory of the whole process; the CPU may be shared with other jobs, so "
        "treat single frames with care and look at the median.",
        "",
        "| frame | latency (ms) | global cache tokens / layer | cache (MiB) | process RSS (MiB) |",
        "| ---: | ---: | ---: | ---: | ---: |",
    ]
    shown = sorted({0, 1, 2, 4, 9, 19, 29, 39, 49, args.frames - 1} & set(range(args.frames)))
    for i in shown:
        lines.append(f"| {i} | {ms[i]:.1f} | {(i + 1) * tokens if args.cache == 'full' else '-'} | "
                     f"{cache_b[i] / mib:.2f} | {rss[i] / mib:.0f} |")
    lines += [
        "",
        "| summary | value |",
        "| --- | ---: |",
        f"| first frame (ms) | {ms[0]:.1f} |",
        f"| median of frames 1.. (ms) | {statistics.median(steady):.1f} |",
        f"| p90 of frames 1.. (ms) | {steady[int(0.9 * (len(steady) - 1))]:.1f} |",
        f"| mean of all frames (ms) | {statistics.fmean(ms):.1f} |",
        f"| throughput (frames/s) | {len(ms) / sum(lat):.2f} |",
        f"| cache after the last frame (MiB) | {cache_b[-1] / mib:.2f} |",
        f"| RSS before the model (MiB) | {rss_before_model / mib:.0f} |",
        f"| RSS before the first frame (MiB) | {rss_start / mib:.0f} |",
        f"| peak RSS (MiB) | {peak / mib:.0f} |",
        "",
        f"Reproduce: `.venv/bin/python bench/bench_streaming_latency.py --frames {args.frames} "
        f"--height {args.height} --width {args.width} --cache {args.cache} --kv-bits {args.kv_bits}`",
    ]
    write(args.out, "\n".join(lines) + "\n")
    if not args.no_plot:
        _plot(ms, cache_b, rss, args.out.with_suffix(".png"), f"{args.preset} {args.height}x{args.width}, {args.cache}")
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


def _plot(ms: list[float], cache_b: list[int], rss: list[int], path: Path, title: str) -> None:
    plt = pyplot()
    if plt is None:
        print("matplotlib not installed: no plot", file=sys.stderr)
        return
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(ms, label="latency (ms)", color="tab:blue")
    ax.set_xlabel("frame")
    ax.set_ylabel("latency (ms)")
    ax2 = ax.twinx()
    ax2.plot([b / 2 ** 20 for b in cache_b], color="tab:orange", label="cache (MiB)")
    ax2.set_ylabel("cache (MiB)")
    ax.set_title(f"streaming latency and cache size ({title})")
    fig.legend(loc="upper left", bbox_to_anchor=(0.1, 0.9))
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
