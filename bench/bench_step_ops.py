"""Eager ops and host-syncing ops per steady-state frame, before vs after (torch.profiler, CPU).

    python bench/bench_step_ops.py [--before GIT_REV] [--frames N]

For each model config (the tiny preset; a mid-size one: 8 aggregator layers at 126x182, 122
tokens per frame; the 1B model's tokens per frame, and its depths, at the tiny width) and cache
(xstream INT4 packed, xstream 16-bit), the sessions of one batch (1, 2 or 8) are
streamed past their first prune, then one `StreamVGGT.step` is profiled: every `aten::` op it
dispatches, and the ones that wait for the device (`.item()`, `nonzero`, `bincount`, ...). The
"before" column runs the same script on the tree of GIT_REV (default: the commit before the
device-resident cache), exported with `git archive` into a temporary folder.
Writes bench/results/step_ops.md.
"""

from __future__ import annotations

import argparse
import inspect
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _trees import REPO, export, run_in_tree

from _machine import machine
from _report import table, write

SYNC_OPS = ("aten::_local_scalar_dense", "aten::item", "aten::nonzero", "aten::bincount", "aten::repeat_interleave",
            "aten::masked_select", "aten::unique_consecutive", "aten::_unique2")
CASES = [  # (name, depths, H, W, L_max, group, sessions per batch); depths: see PROBE_SETUP
    ("tiny (4 layers, 70x98, 40 tok/frame)", 4, 70, 98, 100, 64, 2),
    ("tiny (4 layers, 70x98, 40 tok/frame)", 4, 70, 98, 100, 64, 8),
    ("mid (8 layers, 126x182, 122 tok/frame)", 8, 126, 182, 512, 64, 2),
    ("mid (8 layers, 126x182, 122 tok/frame)", 8, 126, 182, 512, 64, 8),
    # the 1B model's tokens per frame and L_max at the tiny width: the cache code at its real shapes
    ("full-size tokens (4 layers, 392x518, 1041 tok/frame, L_max 2048)", 4, 392, 518, 2048, 64, 2),
    # every depth of the 1B model (what the op count grows with) at the tiny width, one stream: per frame
    # as the GPU would run it, the case the estimate of ~7,700 ops and ~200 host syncs is about
    ("1B depths (24+24 layers, 392x518, 1041 tok/frame, L_max 2048)", "1b", 392, 518, 2048, 64, 1),
]
# ops that launch no work on a GPU: new views of a tensor, allocations (which a caching allocator serves
# without a kernel) and conversions that return their input as it is (`x.to(x.dtype)`, `contiguous()` of
# a contiguous tensor); a real conversion is counted by the copy below it
NO_KERNEL_OPS = (
    "aten::view", "aten::slice", "aten::select", "aten::unsqueeze", "aten::squeeze", "aten::expand",
    "aten::t", "aten::transpose", "aten::permute", "aten::alias", "aten::detach", "aten::as_strided",
    "aten::as_strided_", "aten::_unsafe_view", "aten::unbind", "aten::split", "aten::narrow", "aten::view_as",
    "aten::lift_fresh", "aten::resolve_conj", "aten::resolve_neg", "aten::_reshape_alias", "aten::reshape",
    "aten::flatten", "aten::chunk", "aten::unflatten", "aten::detach_", "aten::result_type",
    "aten::promote_types", "aten::is_nonzero",
    "aten::empty", "aten::empty_strided", "aten::empty_like", "aten::resize_", "aten::scalar_tensor",
    "aten::_nnpack_available",
    "aten::to", "aten::_to_copy", "aten::contiguous")
CACHES = [("xstream int4", 4), ("xstream 16-bit", 16)]


def is_kernel(event, no_kernel) -> bool:
    """A profiler event that launches work itself: an `aten::` op not in `no_kernel` (the names of
    NO_KERNEL_OPS) with no such op anywhere below it. So `index_select` counts once although it allocates
    its output through `aten::empty`, and a no-op `x.to(x.dtype)` counts none. Its source is also pasted
    into the probes below."""
    def launches(e) -> bool:
        return e.name.startswith("aten::") and e.name not in no_kernel

    def below(e) -> bool:
        return any(launches(c) or below(c) for c in e.cpu_children)

    return launches(event) and not below(event)


# `one_b_depths(tiny)`: the tiny preset with the 1B model's DINO, aggregator and camera-trunk depths and DPT
# taps, at the tiny width (ops per frame, and compile time, grow with depth, not width; the head dims are the
# 1B's). Pasted into the probes here and in bench_compile_regions.py; it uses nothing newer than
# `ModelConfig.preset`, so it runs in the old trees too.
ONE_B_DEPTHS = r"""
from dataclasses import replace
from xstreamvggt.config import ModelConfig

def one_b_depths(tiny):
    big = ModelConfig.preset("streamvggt-1b")
    return replace(tiny, dino=replace(tiny.dino, depth=big.dino.depth),
                   aggregator=replace(tiny.aggregator, depth=big.aggregator.depth),
                   camera_head=replace(tiny.camera_head, trunk_depth=big.camera_head.trunk_depth),
                   depth_head=replace(tiny.depth_head, intermediate_layer_idx=big.depth_head.intermediate_layer_idx),
                   point_head=replace(tiny.point_head, intermediate_layer_idx=big.point_head.intermediate_layer_idx))
"""

# The probes' common start (runs in the tree under test, with its own `xstreamvggt`): the tiny preset with
# argv[1]'s depths (a number: the aggregator's; "1b": `one_b_depths`),
# B sessions' xstream caches streamed for `frames` frames, `no_kernel` from argv[9], `is_kernel`.
PROBE_SETUP = ONE_B_DEPTHS + r"""
import json, sys, time, dataclasses, torch
torch.set_num_threads(1)
from xstreamvggt.cache import CacheConfig, build_stream_cache
from xstreamvggt.model.streamvggt import build_model
H, W, L, G, bits, frames, B = map(int, sys.argv[2:9])
no_kernel = set(sys.argv[9].split(","))
cfg = ModelConfig.preset("tiny")
if sys.argv[1] == "1b":
    cfg = one_b_depths(cfg)
else:
    cfg = replace(cfg, aggregator=replace(cfg.aggregator, depth=int(sys.argv[1])))
torch.manual_seed(0)
model = build_model(cfg)
caches = [build_stream_cache(cfg, CacheConfig("xstream", L, 16, kv_bits=bits, group_size=G)) for _ in range(B)]
g = torch.Generator().manual_seed(0)
with torch.no_grad():
    for _ in range(frames):
        model.step(torch.rand(B, 3, H, W, generator=g), caches)
""" + inspect.getsource(is_kernel)


def probe_args(case: tuple, bits: int, frames: int) -> list[str]:
    """PROBE_SETUP's argv for one case of CASES."""
    _, depth, h, w, lmax, group, batch = case
    return [str(v) for v in (depth, h, w, lmax, group, bits, frames, batch)] + [",".join(NO_KERNEL_OPS)]


# Prints one JSON line; argv[10]: the syncing ops.
PROBE = PROBE_SETUP + r"""
sync = tuple(sys.argv[10].split(","))
with torch.no_grad():
    x = torch.rand(B, 3, H, W, generator=g)
    t0 = time.perf_counter()
    model.step(x, caches)
    wall = time.perf_counter() - t0
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        model.step(x, caches)
names = [e.name for e in prof.events() if e.name.startswith("aten::")]
def is_top(e):
    return e.cpu_parent is None or not e.cpu_parent.name.startswith("aten::")
top = [e.name for e in prof.events() if e.name.startswith("aten::") and is_top(e)]
kernels = [e.name for e in prof.events() if is_kernel(e, no_kernel)]
print(json.dumps({"ops": len(names), "top_ops": len(top), "kernels": len(kernels),
                  "syncs": sum(names.count(s) for s in sync),
                  "sync_kinds": sorted({s for s in sync if s in names}), "ms": wall * 1e3,
                  "lengths": caches[0].global_lengths()}))
"""


def probe(tree: Path, case: tuple, bits: int, frames: int) -> dict:
    return run_in_tree(tree, PROBE, *probe_args(case, bits, frames), ",".join(SYNC_OPS))

READING = """\
Reading it:

- **Host syncs: 0** in every case (before: 136-1088 per step). `torch._dynamo.explain` finds 0 graph breaks
  (tests/test_cache_graph.py): the whole steady-state step is one graph, which `--compile` turns into fused
  kernels, and on CUDA (`reduce-overhead`) into one CUDA-graph replay per frame.
- **This round, 1: a layer's cache steps run once per batch, not once per session** (`cache/batching.py`).
  From 4 sessions on (`VMAP_MIN_BATCH`), the packed windows and commits are one `torch.func.vmap` pass over
  the sessions' stacked state; from 2 on, the policies select with one batched top-k.
- **This round, 2: the key-group merge pass is skipped when it surely merges nothing** (the previous
  update's group count, copied to the host asynchronously, plus the most groups an update adds fits the
  table; `cache/lagged.py`). That is about half of an INT4 layer's bookkeeping. It is skipped on every update
  at the tiny and full-size-token rows (tables far from full). At the mid rows (G = 64 against 122-token
  frames: 14-15 of 15 groups) it runs on about 70% of the steady-state updates, the profiled one included.
- **What counts as a kernel** (`is_kernel`): an aten op that is not a view, an allocation or a no-op
  conversion, with no such op below it. Until this run the rule was "no aten op at all below it", which
  counted allocations (`empty_strided`, `resize_`) and no-op `x.to(x.dtype)` as kernels but skipped ops that
  allocate their output through a dispatched `aten::empty` (`index_select`, `where`): e.g. tiny INT4,
  2 sessions, after: 2185 by the old rule, of which 664 launch nothing, while 200 index_selects and 104
  wheres were not counted. Every column below uses the new rule (tests/test_bench_op_count.py).
- Against the previous round, INT4 kernel ops with 8 sessions fall 11575 -> 2027 (tiny) and 23003 -> 4947
  (mid); with 2 sessions, 3343 -> 2119 (tiny) and 3319 -> 2039 (full-size tokens).
  Of these, 12-64 per step are the in-place writes of the INT4 group table and counters that CUDA graphs
  need (fd26de4), and 24-72 the INT4 scale's round-up in arithmetic (`quant.next_up`, which torch 2.11's
  vmap can run).
- **Against before: the issue's >= 3x is not met in eager mode.** Closest: INT4 with 8 sessions at the mid
  size, 2.95x. Elsewhere:
  - 8 sessions: tiny 2.44x (INT4) and 2.08x (16-bit), mid 16-bit 2.34x.
  - 2 sessions: 16-bit 1.67-1.93x; INT4 0.94x (tiny), 1.03x (full-size tokens), 0.76x (mid).

  Two sessions run the plain per-session passes, because one vmapped pass costs more host time than two
  plain ones (bench/results/cache_batching.md). The INT4 cache's fixed-shape bookkeeping (masks, gathers,
  the merge plan) costs about as many ops per session as the old data-dependent, host-synchronising code
  did, and more where the key-group merge pass runs: at the mid size with 2 sessions it ran on every
  layer of the profiled step, and the pass (`key_groups.merge_plan`, its next-fit search, the
  re-quantization in `_merge_to_fit`) dispatches about 2,200 of the step's 6,100 non-view ops (counted
  with a TorchDispatchMode). Per INT4 layer and session, the rest is `_append` (about 52 ops), `_evict`
  (42) and the two quantizers' `scale_zero` (26).
- **At the 1B model's depths** (the last two rows: 24 DINO layers, 24 frame and 24 global aggregator
  layers, a 4-layer camera trunk and the 1B's DPT taps, at the tiny width, whose head dims are the 1B's;
  one stream, as one client's frames are served): before, 7524 kernel ops and 408 host syncs per frame
  (the issue estimated about 7,700 and 200 from the tiny model's profile); now 6100 (1.23x fewer) and 0
  with INT4, 4764 -> 2092 (2.28x) with the 16-bit cache. INT4 costs 4008 kernel ops a frame more than
  16-bit: about 143 per cache layer (24 global, 4 camera-trunk), with the merge pass skipped. So trimming
  the INT4 bookkeeping cannot bring the eager step to 3x: its kernel ops would have to fall to 2508, 416
  more than the 16-bit step launches with no quantization at all.
- What this means on a GPU: the eager INT4 step no longer waits for the host (0 syncs, against 136-1088),
  but it launches about as many kernels as before with few sessions. An estimate, not a measurement: at
  5-10 us of host time per eager op, the 1B step's 6100 are 30-60 ms per frame, at or below the issue's
  30 frames/s for one session before the GPU computes anything. `--compile` fuses them: the compiled
  step is the GPU path (bench/results/compiled_ops.md), and in "reduce-overhead" mode one CUDA-graph
  replay per frame.
- ms: one unprofiled step each, not a timing benchmark (single steps on this shared machine vary by
  +-30%); bench/results/cache_batching.md times steps."""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", default="76daf88", help="git revision of the 'before' tree")
    ap.add_argument("--previous", default="7b4bc60",
                    help="git revision of the previous round (before the cache commits batched across sessions)")
    ap.add_argument("--frames", type=int, default=8, help="warm-up frames (past the first prune)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as t1, tempfile.TemporaryDirectory() as t2:
        trees = {"before": export(args.before, t1), "previous": export(args.previous, t2), "after": REPO}
        rows = []
        for case in CASES:
            for cache_name, bits in CACHES:
                r = {name: probe(tree, case, bits, args.frames) for name, tree in trees.items()}
                b, p, a = r["before"], r["previous"], r["after"]
                assert a["lengths"] == b["lengths"] == p["lengths"], (a["lengths"], b["lengths"], p["lengths"])
                rows.append([case[0], cache_name, case[-1], b["ops"], p["ops"], a["ops"], f"{b['ops'] / a['ops']:.2f}x",
                             b["top_ops"], a["top_ops"], b["kernels"], p["kernels"], a["kernels"],
                             f"{b['kernels'] / a['kernels']:.2f}x",
                             f"{b['syncs']} ({', '.join(b['sync_kinds']) or '-'})",
                             f"{a['syncs']} ({', '.join(a['sync_kinds']) or '-'})",
                             f"{b['ms']:.0f}", f"{a['ms']:.0f}"])
    header = ["model", "cache", "sessions", "aten ops before", "previous", "after", "ratio", "top-level before",
              "top-level after", "kernel ops before", "previous", "after", "ratio", "syncing ops before",
              "syncing ops after", "ms before", "ms after"]
    text = "\n".join([
        "# Eager ops per steady-state step (1, 2 or 8 sessions per batch)",
        "",
        f"Machine: {machine()}; one thread; random weights; `python bench/bench_step_ops.py` "
        f"(before = `{args.before}`, previous = `{args.previous}` (the last round), after = this tree). One "
        f"`StreamVGGT.step` of all sessions (one frame each; ops per frame = ops / sessions, so the ratios are "
        f"per frame too) after {args.frames} warm-up frames (caches pruned to L_max), profiled "
        "with torch.profiler: all `aten::` events (nested included), the top-level ones, the kernel ones (aten "
        "ops that launch work themselves, with none below them: what launches a kernel on a GPU; views, "
        "allocations and no-op conversions are not kernels), and the "
        f"host-syncing ones ({', '.join(SYNC_OPS)}). ms: one unprofiled step (noisy).",
        "",
        table(header, rows),
        "",
        READING,
        "",
    ])
    write("step_ops", text)


if __name__ == "__main__":
    main()
