"""Eager ops and host-syncing ops per steady-state frame, before vs after (torch.profiler, CPU).

    python bench/bench_step_ops.py [--before GIT_REV] [--frames N]

For each model config (the tiny preset; a mid-size one: 8 aggregator layers at 126x182, 122
tokens per frame) and cache (xstream INT4 packed, xstream 16-bit), two sessions in one batch are
streamed past their first prune, then one `StreamVGGT.step` is profiled: every `aten::` op it
dispatches, and the ones that wait for the device (`.item()`, `nonzero`, `bincount`, ...). The
"before" column runs the same script on the tree of GIT_REV (default: the commit before the
device-resident cache), exported with `git archive` into a temporary folder.
Writes bench/results/step_ops.md.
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
from _machine import machine  # noqa: E402
from _report import table, write  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SYNC_OPS = ("aten::_local_scalar_dense", "aten::item", "aten::nonzero", "aten::bincount", "aten::repeat_interleave",
            "aten::masked_select", "aten::unique_consecutive", "aten::_unique2")
CASES = [  # (name, aggregator depth, H, W, L_max, group)
    ("tiny (4 layers, 70x98, 40 tok/frame)", 4, 70, 98, 100, 64),
    ("mid (8 layers, 126x182, 122 tok/frame)", 8, 126, 182, 512, 64),
]
CACHES = [("xstream int4", 4), ("xstream 16-bit", 16)]

# Runs inside the tree under test (its own `xstreamvggt`), prints one JSON line.
PROBE = r"""
import json, sys, time, dataclasses, torch
torch.set_num_threads(1)
from xstreamvggt.config import ModelConfig
from xstreamvggt.cache import CacheConfig, build_stream_cache
from xstreamvggt.model.streamvggt import build_model
depth, H, W, L, G, bits, frames = map(int, sys.argv[1:8])
sync = tuple(sys.argv[8].split(","))
cfg = ModelConfig.preset("tiny")
cfg = dataclasses.replace(cfg, aggregator=dataclasses.replace(cfg.aggregator, depth=depth))
torch.manual_seed(0)
model = build_model(cfg)
cc = CacheConfig("xstream", L, 16, kv_bits=bits, group_size=G)
caches = [build_stream_cache(cfg, cc) for _ in range(2)]
g = torch.Generator().manual_seed(0)
with torch.no_grad():
    for _ in range(frames):
        model.step(torch.rand(2, 3, H, W, generator=g), caches)
    x = torch.rand(2, 3, H, W, generator=g)
    t0 = time.perf_counter()
    model.step(x, caches)
    wall = time.perf_counter() - t0
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        model.step(x, caches)
names = [e.name for e in prof.events() if e.name.startswith("aten::")]
def is_top(e):
    return e.cpu_parent is None or not e.cpu_parent.name.startswith("aten::")
top = [e.name for e in prof.events() if e.name.startswith("aten::") and is_top(e)]
print(json.dumps({"ops": len(names), "top_ops": len(top), "syncs": sum(names.count(s) for s in sync),
                  "sync_kinds": sorted({s for s in sync if s in names}), "ms": wall * 1e3,
                  "lengths": caches[0].global_lengths()}))
"""


def probe(tree: Path, case: tuple, bits: int, frames: int) -> dict:
    _, depth, h, w, lmax, group = case
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run([sys.executable, "-c", PROBE, str(depth), str(h), str(w), str(lmax), str(group), str(bits),
                          str(frames), ",".join(SYNC_OPS)], capture_output=True, text=True, env=env, cwd=tree,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", default="76daf88", help="git revision of the 'before' tree")
    ap.add_argument("--frames", type=int, default=8, help="warm-up frames (past the first prune)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        before_tree = Path(tmp)
        archive = subprocess.run(["git", "-C", str(REPO), "archive", args.before, "xstreamvggt"],
                                 capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
        rows = []
        for case in CASES:
            for cache_name, bits in CACHES:
                b = probe(before_tree, case, bits, args.frames)
                a = probe(REPO, case, bits, args.frames)
                assert a["lengths"] == b["lengths"], (a["lengths"], b["lengths"])
                rows.append([case[0], cache_name, b["ops"], a["ops"], f"{b['ops'] / a['ops']:.2f}x",
                             b["top_ops"], a["top_ops"], f"{b['syncs']} ({', '.join(b['sync_kinds']) or '-'})",
                             f"{a['syncs']} ({', '.join(a['sync_kinds']) or '-'})",
                             f"{b['ms']:.0f}", f"{a['ms']:.0f}"])
    header = ["model", "cache", "aten ops before", "aten ops after", "ratio", "top-level before",
              "top-level after", "syncing ops before", "syncing ops after", "ms before", "ms after"]
    text = "\n".join([
        "# Eager ops per steady-state frame (2 sessions per batch)",
        "",
        f"Machine: {machine()}; one thread; random weights; `python bench/bench_step_ops.py` "
        f"(before = `{args.before}`, after = this tree). One `StreamVGGT.step` of 2 sessions after "
        f"{args.frames} warm-up frames (caches pruned to L_max), profiled with torch.profiler: all `aten::` "
        "events (nested included), the top-level ones, and the host-syncing ones "
        f"({', '.join(SYNC_OPS)}). ms: one unprofiled step (noisy, shared machine).",
        "",
        table(header, rows),
        "",
        "Reading: the host syncs of the packed cache are gone (0 per frame, and `torch._dynamo.explain` "
        "finds 0 graph breaks: tests/test_cache_graph.py), and the 16-bit step dispatches 1.4-1.5x fewer "
        "ops (RoPE tables cached and folded into one rotation, no-op casts skipped). The packed INT4 step "
        "dispatches slightly MORE eager ops than before (~0.93x): the fixed-shape bookkeeping (masks, "
        "gathers, a merge pass per update that is a no-op unless needed) replaces fewer, host-synchronising, "
        "data-dependent ops. The issue's >= 3x target is not met in eager mode; the graph-break-free step "
        "is what lets `torch.compile` (CUDA graphs on a GPU) fuse these small ops.",
        "",
    ])
    write("step_ops", text)


if __name__ == "__main__":
    main()
