"""Output deviation from the `full` cache vs L_max and bit width on the tiny reference model
(benchmark c, like the paper's cache-length ablation).

The tiny reference model (`shared/reference/tiny`: official weights layout, random
weights) streams the reference frames played forward and back (0..5, 4..0, 1..5: 16 frames of
40 tokens) with each cache; the deviation of depth, world points and pose from the `full`
run is reported as relative L2 over all frames. Also shown: the ablation baselines
(`sliding`, `random`) and the official code's fake INT4 simulation at the same L_max.

    .venv/bin/python bench/bench_cache_ablation.py
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from xstreamvggt.cache import CacheConfig
from xstreamvggt.config import ModelConfig

from _machine import machine
from _report import RESULTS, figure, save_figure, table, write

TINY = Path(__file__).resolve().parents[2] / "shared" / "reference" / "tiny"
L_VALUES = (80, 120, 160, 240, 320, 480)
BITS = (16, 8, 4, 2)
KEYS = ("depth", "world_points", "pose_enc")


def stream(model, frames, cfg):
    from xstreamvggt.session import StreamingSession

    s = StreamingSession(model, cfg)
    out = {k: [] for k in KEYS}
    with torch.no_grad():
        for f in frames:
            r = s.step(f)
            for k in KEYS:
                out[k].append(getattr(r, k))
    return {k: np.stack(v) for k, v in out.items()}, s.cache_bytes()


def rel_l2(a, ref):
    return float(np.linalg.norm(a - ref) / np.linalg.norm(ref))


def main() -> int:
    from xstreamvggt.weights import load_model

    torch.set_num_threads(1)
    cfg = ModelConfig.from_json_file(TINY / "config.json")
    model = load_model(model_config=cfg, weights=TINY / "weights.safetensors").eval()
    imgs = np.load(TINY / "inputs.npz")["images"]
    order = list(range(6)) + list(range(4, -1, -1)) + list(range(1, 6))
    frames = [torch.from_numpy(imgs[i]) for i in order]
    t0 = time.perf_counter()
    ref, full_bytes = stream(model, frames, CacheConfig("full", kv_bits=16))
    runs = {}
    for L in L_VALUES:
        for bits in BITS:
            cfg = CacheConfig("xstream", L, 16, kv_bits=bits, group_size=64)
            runs[("xstream", L, bits)] = stream(model, frames, cfg)
        runs[("xstream G16", L, 4)] = stream(model, frames, CacheConfig("xstream", L, 16, kv_bits=4, group_size=16))
        runs[("official fake int4", L, 4)] = stream(
            model, frames, CacheConfig("xstream", L, 16, kv_bits=4, group_size=64, fake_quant=True))
        for pol in ("sliding", "random"):
            runs[(pol, L, 16)] = stream(model, frames, CacheConfig(pol, L, kv_bits=16))
    print(f"{len(runs) + 1} runs in {time.perf_counter() - t0:.0f} s", file=sys.stderr)

    def dev(key):
        o, _ = runs[key]
        return {k: rel_l2(o[k], ref[k]) for k in KEYS}

    rows = []
    for L in L_VALUES:
        row = [str(L)]
        for bits in BITS:
            d = dev(("xstream", L, bits))
            row.append(f"{d['world_points']:.2e} / {d['depth']:.2e} / {d['pose_enc']:.2e}")
        d = dev(("xstream G16", L, 4))
        row.append(f"{d['world_points']:.2e} / {d['depth']:.2e} / {d['pose_enc']:.2e}")
        d = dev(("official fake int4", L, 4))
        row.append(f"{d['world_points']:.2e} / {d['depth']:.2e} / {d['pose_enc']:.2e}")
        rows.append(row)
    base_rows = []
    for L in L_VALUES:
        base_rows.append([str(L)] + [f"{dev((p, L, 16))['world_points']:.2e}"
                                     for p in ("xstream", "sliding", "random")])
    mem_rows = [[str(L)] + [f"{runs[('xstream', L, b)][1]:,}" for b in BITS] for L in L_VALUES]
    text = "\n".join([
        "# Deviation from the full cache vs L_max and bits (tiny reference model)",
        "",
        f"Machine: {machine()}.",
        f"Tiny reference model (random weights, 40 tokens per frame), {len(frames)} frames (reference frames "
        "0..5, 4..0, 1..5); `full` keeps all "
        f"{len(frames) * 40} tokens per layer. Cells: relative L2 deviation from `full` over all frames, "
        "world points / depth / pose encoding. L_max 80 = 2 frames: first + current frame only.",
        "",
        table(["L_max"] + [f"xstream {b}-bit" for b in BITS]
              + ["xstream 4-bit, G 16", "official fake int4 (simulation)"],
              rows),
        "",
        "Quantized columns use G = 64 unless noted. With G = 64 and caches of 80-480 tokens, up to 63 of the "
        "newest keys of a layer wait in the full-precision residual, a large share at this scale (at 518x392 it "
        "is at most 63 of 2082); the G = 16 column quantizes nearly everything.",
        "",
        "World-point deviation of the policies at 16 bit (does the query-guided choice matter?):",
        "",
        table(["L_max", "xstream", "sliding", "random"], base_rows),
        "",
        f"Cache bytes per session at the end (float32 model; full: {full_bytes:,}):",
        "",
        table(["L_max"] + [f"{b}-bit" for b in BITS], mem_rows),
        "",
        "With random weights the numbers say how much the cache choice perturbs the computation, not how "
        "good a reconstruction is. What they show: 8 bit is indistinguishable from 16 bit; 4 bit (G 64) moves "
        "the deviation by at most ~15% from the 16-bit value, about as much as the official simulation does (G 16 "
        "is within the noise of 16 bit); 2 bit increases the depth deviation by up to 4x and the pose deviation "
        "to ~0.18 at every L_max. The deviation is not monotone in L_max over this short stream, and the "
        "query-guided choice is not better than `sliding`/`random` here: with random weights no past token is "
        "more relevant than another, so this model cannot show the paper's accuracy advantage of `xstream`.",
        "",
    ])
    write("cache_ablation", text)

    if (plot := figure()) is None:
        return 0
    fig, ax = plot
    for bits in BITS:
        ax.plot(L_VALUES, [dev(("xstream", L, bits))["world_points"] for L in L_VALUES], "o-",
                label=f"xstream {bits}-bit")
    ax.plot(L_VALUES, [dev(("xstream G16", L, 4))["world_points"] for L in L_VALUES], "s-", label="xstream 4-bit G16")
    ax.plot(L_VALUES, [dev(("official fake int4", L, 4))["world_points"] for L in L_VALUES], "k--",
            label="official fake int4")
    for pol, st in (("sliding", ":"), ("random", "-.")):
        ax.plot(L_VALUES, [dev((pol, L, 16))["world_points"] for L in L_VALUES], st, label=f"{pol} 16-bit")
    save_figure(fig, ax, RESULTS / "cache_ablation.png", xlabel="L_max (tokens per layer)",
                ylabel="world points: rel. L2 deviation from full", log_y=True,
                title="Cache-length / bit-width ablation, tiny reference model")
    return 0


if __name__ == "__main__":
    sys.exit(main())
