"""Cold torch.compile time of the streaming step with the transformer blocks as nested compile regions
(`model/layers.py` `compile_region`) vs without (every block traced, lowered and code-generated on its own).

    python bench/bench_compile_regions.py [--bits 16] [--frames 5]

The model has every depth of the 1B model (24 DINO blocks, 24 frame and 24 global aggregator blocks, a
4-block camera trunk run 4 times, the 1B's DPT taps) at the tiny width (bench_step_ops's `one_b_depths`):
compile time grows with the number of ops in the graph, which the depth sets, not the width. One stream at
392x518 (1041 tokens a frame), xstream L_max 2048, through `compile_step` (inductor, mode "default" on CPU),
frame after frame until the global caches are steady; every frame's wall time (the
frames that compile), the graphs compiled and the largest difference from the same frames run eagerly.
Each mode runs in a process of its own with an empty inductor cache (a cold compile, as on a new
machine); "without" sets `torch.compiler.nested_compile_region` to None before `xstreamvggt` is imported,
which `compile_region` falls back from. Writes bench/results/compile_regions.md (with --bits 4:
compile_regions_int4.md).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _trees import REPO
from bench_step_ops import ONE_B_DEPTHS

from _machine import machine
from _report import table, write

# the switch goes first: `compile_region` reads torch.compiler when model/layers.py is imported
PROBE = r"""
import json, sys, time
import torch
torch.set_num_threads(1)
if sys.argv[1] == "without":
    torch.compiler.nested_compile_region = None  # model/layers.py compile_region falls back to the plain blocks
""" + ONE_B_DEPTHS + r"""
from xstreamvggt.cache import CacheConfig, build_stream_cache
from xstreamvggt.compile import compile_step
from xstreamvggt.model.streamvggt import build_model
bits, frames, H, W, L = map(int, sys.argv[2:7])
cfg = one_b_depths(ModelConfig.preset("tiny"))
torch.manual_seed(0)
model = build_model(cfg).eval()
cache_cfg = CacheConfig("xstream", L, 16, kv_bits=bits, group_size=64)
eager_caches, compiled_caches = ([build_stream_cache(cfg, cache_cfg)] for _ in range(2))
step = compile_step(model)
g = torch.Generator().manual_seed(0)
times, diffs = [], []
with torch.no_grad():
    for _ in range(frames):
        x = torch.rand(1, 3, H, W, generator=g)
        want = model.step(x, eager_caches)
        t0 = time.perf_counter()
        got = step(x, compiled_caches)
        times.append(time.perf_counter() - t0)
        diffs.append(max((getattr(got, k) - getattr(want, k)).abs().max().item()
                         for k in ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc")))
stats = torch._dynamo.utils.counters["stats"]
print(json.dumps({"times": times, "diffs": diffs, "graphs": stats["unique_graphs"]}))
"""

MODES = ("without", "with")


def run(mode: str, bits: int, frames: int, h: int, w: int, lmax: int) -> dict:
    """One mode's probe in a fresh process with an empty inductor cache; its JSON result."""
    with tempfile.TemporaryDirectory() as cache_dir:
        env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": cache_dir, "PYTHONPATH": str(REPO)}
        out = subprocess.run([sys.executable, "-c", PROBE, mode, str(bits), str(frames), str(h), str(w), str(lmax)],
                             capture_output=True, text=True, env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bits", type=int, default=16, choices=(4, 16), help="the cache's K/V bits (4: packed INT4)")
    p.add_argument("--frames", type=int, default=5, help="frames streamed (the global caches are steady from 4)")
    p.add_argument("--size", default="392x518", help="frame HxW (multiples of 14)")
    p.add_argument("--max-tokens", type=int, default=2048, help="L_max of the cache")
    args = p.parse_args(argv)
    h, w = map(int, args.size.split("x"))
    results = {}
    for mode in MODES:
        results[mode] = run(mode, args.bits, args.frames, h, w, args.max_tokens)
        print(mode, results[mode], file=sys.stderr, flush=True)
    # a frame compiles when it takes over 10x the fastest
    total = {m: sum(t for t in r["times"] if t > 10 * min(r["times"])) for m, r in results.items()}
    rows = [[f"{m} regions", r["graphs"], " / ".join(f"{t:.1f}" for t in r["times"]), f"{total[m]:.0f}",
             f"{min(r['times']):.2f}", f"{max(r['diffs']):.1e}"] for m, r in results.items()]
    cache = "packed INT4" if args.bits == 4 else "16-bit"
    text = f"""# Cold compile time with and without nested compile regions

Machine: {machine()}. `python bench/bench_compile_regions.py --bits {args.bits} --frames {args.frames}
--size {args.size} --max-tokens {args.max_tokens}`. The 1B model's depths at the tiny width (24 DINO,
24 + 24 aggregator and 4 camera-trunk blocks), one stream at {h}x{w}, xstream {cache} L_max {args.max_tokens},
`compile_step` (inductor, CPU), one torch thread, each mode in its own process with an empty inductor cache.
"with": the blocks are nested compile regions (`model/layers.py` `compile_region`); "without": every block
compiled on its own.

{table(["mode", "graphs compiled", "frame s, one by one", "compiling frames s", "fastest frame s",
        "max diff from eager"], rows)}

Compile time without / with regions: {total["without"] / total["with"]:.2f}x
({total["without"]:.0f} s -> {total["with"]:.0f} s, {total["without"] - total["with"]:.0f} s saved).
A frame counts as compiling when it took over 10x the fastest. The cache code of the 28 cache layers stays
inlined in every graph (it rebinds the caches' Python attributes, a side effect a region cannot have), so it
is what is left of the compile time. The two caches' tables (compile_regions.md: 16-bit, compile_regions_int4.md: packed
INT4, the same model otherwise) differ by that code alone: the packed cache's quantization, eviction and
key-group merges.
"""
    write("compile_regions" if args.bits == 16 else "compile_regions_int4", text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
