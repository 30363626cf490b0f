"""CPU time per steady-state step with the cache steps batched across sessions, before vs after.

    python bench/bench_cache_batching.py [--before GIT_REV] [--rounds N]

The tiny model (4 global layers, 70x98, 40 tokens per frame, L_max 100) streams B = 1, 2, 4 and 8
sessions in one batch on one torch thread; after 8 warm-up frames, 20 steps are timed. The "before"
tree (default: the commit before the cache steps were batched across sessions) is exported with
`git archive` and run in its own process; the two trees alternate for `--rounds` rounds and the
median is reported. The ops these steps dispatch are counted by bench_step_ops.py; this is what they
cost on a CPU, where an op costs little beside its work (on a GPU each is a kernel launch).
Writes bench/results/cache_batching.md.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine
from _report import table, write
from bench_step_ops import REPO, export

BATCHES = (1, 2, 4, 8)
CACHES = (("xstream int4", 4), ("xstream 16-bit", 16))
WARMUP, TIMED = 8, 20

# Runs inside the tree under test (its own `xstreamvggt`), prints one JSON line: ms per step by (B, bits).
PROBE = r"""
import json, sys, time, torch
torch.set_num_threads(1)
from xstreamvggt.config import ModelConfig
from xstreamvggt.cache import CacheConfig, build_stream_cache
from xstreamvggt.model.streamvggt import build_model
batches, bits_list, warmup, timed = json.loads(sys.argv[1])
torch.manual_seed(0)
model = build_model(ModelConfig.preset("tiny"))
out = {}
for B in batches:
    for bits in bits_list:
        caches = [build_stream_cache(model.cfg, CacheConfig("xstream", 100, 16, kv_bits=bits, group_size=64))
                  for _ in range(B)]
        g = torch.Generator().manual_seed(0)
        xs = [torch.rand(B, 3, 70, 98, generator=g) for _ in range(warmup + timed)]
        with torch.no_grad():
            for x in xs[:warmup]:
                model.step(x, caches)
            t0 = time.perf_counter()
            for x in xs[warmup:]:
                model.step(x, caches)
        out[f"{B},{bits}"] = (time.perf_counter() - t0) / timed * 1e3
print(json.dumps(out))
"""


def probe(tree: Path) -> dict[str, float]:
    arg = json.dumps([list(BATCHES), [b for _, b in CACHES], WARMUP, TIMED])
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run([sys.executable, "-c", PROBE, arg], capture_output=True, text=True, env=env, cwd=tree,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", default="7b4bc60", help="git revision of the 'before' tree")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds per tree (the median is reported)")
    args = ap.parse_args()
    runs: dict[str, list[dict[str, float]]] = {"before": [], "after": []}
    with tempfile.TemporaryDirectory() as tmp:
        trees = {"before": export(args.before, tmp), "after": REPO}
        for _ in range(args.rounds):
            for name, tree in trees.items():
                runs[name].append(probe(tree))
    rows = []
    for cache_name, bits in CACHES:
        for batch in BATCHES:
            key = f"{batch},{bits}"
            b = statistics.median(r[key] for r in runs["before"])
            a = statistics.median(r[key] for r in runs["after"])
            rows.append([cache_name, batch, f"{b:.1f}", f"{a:.1f}", f"{b / a:.2f}x", f"{b / batch:.1f}",
                         f"{a / batch:.1f}"])
    header = ["cache", "sessions", "ms/step before", "ms/step after", "speed-up", "ms/frame before",
              "ms/frame after"]
    text = "\n".join([
        "# CPU time per step, cache steps batched across sessions",
        "",
        f"Machine: {machine()}; one torch thread; random weights; `python bench/bench_cache_batching.py` (before = "
        f"`{args.before}`, the per-session cache steps; after = this tree). Tiny model, 70x98 (40 tokens per frame), "
        f"xstream L_max 100, G = 64; {TIMED} steady-state steps after {WARMUP} warm-up frames, median of "
        f"{args.rounds} alternating rounds.",
        "",
        table(header, rows),
        "",
        "Reading it: on a CPU an op costs little beside its work, so batching the cache steps (one vmapped pass per "
        "layer instead of one per session: bench/results/step_ops.md counts the ops) gains little and can cost the "
        "stacking and vmap overhead at small batches; it is the kernel-launch count on a GPU that it is for. One "
        "session runs the same code as before (nothing to batch).",
        "",
    ])
    write("cache_batching", text)


if __name__ == "__main__":
    main()
