"""Host cost of the CUDA-graph slots per steady-state step, before vs after (CPU).

    python bench/bench_graph_slots.py [--before GIT_REV] [--rounds N]

Under `--compile` on a GPU every steady batch runs on the slots (`xstreamvggt/graph_slots.py`): the step
checks that each session's cache has its slot's layout (`accepts`), copies the sessions' cache state into
the slots, replays the graph and copies the state back (`run`). That is host work around every replay,
and it grows with the sessions and the cache layers. Here the caches have the 1B model's 28 cache layers
(24 aggregator global layers, 4 camera-trunk blocks) at the tiny width, 28x42 frames, L_max 16, streamed
to the steady state; `run` gets a forward that does nothing, so what is timed is the slots' own work.
Columns:

- host us: `accepts` + `run` with the tensor copies themselves stubbed out: the Python side, which a GPU
  host pays too;
- with CPU copies: the same with the copies done (on a CPU, the per-tensor copy loop and the bytes);
- copy calls and tensors per step, and how many of the calls take CUDA's fast route for
  `torch._foreach_copy_` (each list one dtype, pairs of one size and stride, one device: a few
  kernels for the whole list); a call that does not launches one copy kernel per tensor.

The "before" tree (default: the commit before the slots copied dtype by dtype) is exported with
`git archive` and run in its own process; the trees alternate for `--rounds` rounds, medians reported.
Writes bench/results/graph_slots.md.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _trees import REPO, export, run_in_tree

from _machine import machine
from _report import table, write

BATCHES = (1, 8, 32)
CACHES = (("xstream int4", 4), ("xstream 16-bit", 16))

# Runs inside the tree under test (its own `xstreamvggt`), prints one JSON line: by "B,bits", the host
# us per step with the copies stubbed and done, and the copy calls of one step.
PROBE = r"""
import copy, dataclasses, json, sys, time, torch
torch.set_num_threads(1)
from xstreamvggt.config import ModelConfig
from xstreamvggt.cache import CacheConfig, build_stream_cache
from xstreamvggt.model.streamvggt import build_model
from xstreamvggt.graph_slots import GraphSlots
batches, bits_list = json.loads(sys.argv[1])
tiny = ModelConfig.preset("tiny")
cfg = tiny.with_(dino=dataclasses.replace(tiny.dino, depth=1),
                 aggregator=dataclasses.replace(tiny.aggregator, depth=24),
                 camera_head=dataclasses.replace(tiny.camera_head, trunk_depth=4))
torch.manual_seed(0)
model = build_model(cfg)
H, W = 28, 42
real_copy = torch._foreach_copy_
calls = []
def recording(dst, src, **kw):
    calls.append((list(dst), list(src)))
    return real_copy(dst, src, **kw)
def stub(dst, src, **kw):
    pass
def fast_route(dst, src):
    return (len({t.dtype for t in dst}) == 1 and len({t.dtype for t in src}) == 1
            and len({t.device for t in dst + src}) == 1
            and all(a.shape == b.shape and a.stride() == b.stride() for a, b in zip(dst, src)))
def noop(images, caches, first_frame, **kw):
    return None
def per_step_us(fn):
    n, t0 = 0, time.perf_counter()
    while n < 5 or time.perf_counter() - t0 < 1.0:
        fn()
        n += 1
    return (time.perf_counter() - t0) / n * 1e6
out = {}
with torch.no_grad():
    for bits in bits_list:
        seed = build_stream_cache(cfg, CacheConfig("xstream", 16, 4, kv_bits=bits, group_size=16))
        g = torch.Generator().manual_seed(0)
        for _ in range(8):
            model.step(torch.rand(1, 3, H, W, generator=g), [seed])
        assert seed.steady and len(seed.layers) == 28
        for B in batches:
            caches = [copy.deepcopy(seed) for _ in range(B)]
            images = torch.rand(B, 3, H, W, generator=g)
            slots = GraphSlots()
            def step():
                assert slots.accepts((H, W), caches)
                slots.run(noop, images, caches, [False] * B)
            step()  # makes the slots
            calls.clear()
            torch._foreach_copy_ = recording
            step()
            torch._foreach_copy_ = stub
            host = per_step_us(step)
            torch._foreach_copy_ = real_copy
            total = per_step_us(step)
            out[f"{B},{bits}"] = {"host_us": host, "total_us": total, "calls": len(calls),
                                  "tensors": sum(len(d) for d, _ in calls),
                                  "fast": sum(fast_route(d, s) for d, s in calls)}
print(json.dumps(out))
"""


def probe(tree: Path) -> dict:
    return run_in_tree(tree, PROBE, json.dumps([list(BATCHES), [b for _, b in CACHES]]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", default="bc3257d", help="git revision of the 'before' tree")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds per tree (medians are reported)")
    args = ap.parse_args()
    runs: dict[str, list[dict]] = {"before": [], "after": []}
    with tempfile.TemporaryDirectory() as tmp:
        before = export(args.before, tmp)
        for _ in range(args.rounds):
            runs["before"].append(probe(before))
            runs["after"].append(probe(REPO))

    def median(name: str, key: str, field: str) -> float:
        return statistics.median(r[key][field] for r in runs[name])

    rows = []
    for cache_name, bits in CACHES:
        for batch in BATCHES:
            key = f"{batch},{bits}"
            hb, ha = median("before", key, "host_us"), median("after", key, "host_us")
            tb, ta = median("before", key, "total_us"), median("after", key, "total_us")
            b, a = runs["before"][0][key], runs["after"][0][key]
            rows.append([cache_name, batch, f"{hb / batch:.0f}", f"{ha / batch:.0f}", f"{hb / ha:.2f}x",
                         f"{tb / batch:.0f}", f"{ta / batch:.0f}",
                         f"{b['calls']} ({b['fast']} fast)", f"{a['calls']} ({a['fast']} fast)", a["tensors"]])
    header = ["cache", "sessions", "host us/session before", "after", "speed-up",
              "with CPU copies, us/session before", "after", "copy calls/step before", "after",
              "tensors copied/step"]
    int4_rows = [r for r in rows if r[0] == "xstream int4"]

    def speed_ups(cache_name: str) -> str:
        values = sorted(float(r[4].rstrip("x")) for r in rows if r[0] == cache_name)
        return f"{values[0]:.2f}-{values[-1]:.2f}x"

    text = "\n".join([
        "# Host cost of the CUDA-graph slots per step",
        "",
        f"Machine: {machine()}; one torch thread; random weights; `python bench/bench_graph_slots.py` (before = "
        f"`{args.before}`; after = this tree). Caches of the 1B model's 28 cache layers (24 global, 4 "
        "camera-trunk) at the tiny width, 28x42 frames, xstream L_max 16, G = 16, steady; `accepts` + `run` "
        f"around a forward that does nothing, medians of {args.rounds} alternating rounds.",
        "",
        table(header, rows),
        "",
        "Reading it:",
        "",
        "- **Copy calls:** before, each copy was one `torch._foreach_copy_` over tensors of mixed dtypes (uint8 "
        "codes, float16 scales, int64 group tables, model-dtype residuals, bool flags with exact special "
        "tokens), which CUDA's multi-tensor copy cannot take as one list: it falls back to one copy kernel per "
        "tensor, "
        f"{int4_rows[0][-1]} kernels per step for one INT4 session, {int4_rows[-1][-1]} for 32. After, one call per "
        "dtype, each fit for the fast route (checked here as CUDA checks it), whatever the batch size: a few "
        "launches per dtype (multi_tensor_apply groups up to about a hundred tensors per launch).",
        "- **Host us:** the Python side of the layout check and of both copies, which a GPU host pays around "
        f"every replay, about flat per session. After, it runs {speed_ups('xstream int4')} faster for INT4 and "
        f"{speed_ups('xstream 16-bit')} for 16-bit (its two tensors per layer were of one dtype already, and the "
        "new check that the step wrote the slots in place costs about what the faster reads save). Per "
        "storage class getters read the state in one C call, the slots' own layouts are computed once, the "
        "sessions' tensors are gathered once per step, and a layer's counters are declared (`COUNTERS`) "
        "instead of found by scanning its attributes.",
        "- **With CPU copies:** on a CPU the copies themselves dominate (a per-tensor loop and the bytes); on a "
        "GPU they are a few kernels moving the sessions' cache bytes twice per frame.",
        "- The forward here does nothing, so these are the slots' costs alone; a GPU replays the graph between "
        "the two copies.",
        "",
    ])
    write("graph_slots", text)


if __name__ == "__main__":
    main()
