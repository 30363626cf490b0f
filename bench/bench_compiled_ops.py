"""Kernels per steady-state step, eager vs `--compile` (torch.profiler, CPU inductor), against the 'before' tree.

    python bench/bench_compiled_ops.py [--before GIT_REV] [--cases 0,1,...] [--frames N]

`bench_step_ops.py` counts the eager step's kernel ops. The compiled step (`compile_step`, what
`xstreamvggt serve --compile` runs) fuses them: here each case's sessions are streamed eagerly past their
first prune, then the step is compiled (its first calls compile; that time is reported) and one step is
profiled (the eager count is bench_step_ops.py's probe of this tree, same case; a deep copy of the caches
runs the same step eagerly, to compare outputs). Compiled kernels =
inductor's fused C++ kernels (recorded with `TORCHINDUCTOR_CPP_ENABLE_KERNEL_PROFILE`) + the kernel ops of
the extern calls it makes (GEMMs, attention, convolutions, top-k, the copies back into the cache
buffers), counted like `bench_step_ops.py` counts eager ones. On a GPU, inductor emits Triton kernels
instead of C++ ones (a similar number: its fusion decisions are mostly the same), and in
"reduce-overhead" mode the host launches them as one CUDA graph.
Compiling takes minutes per case on a 2-core CPU, hence the short default list.
Writes bench/results/compiled_ops.md.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _trees import REPO, export, run_in_tree
from bench_step_ops import CASES, PROBE_SETUP, SYNC_OPS, probe, probe_args

from _machine import machine
from _report import table, write

# 2 sessions: tiny and full-size tokens, INT4 and 16-bit; mid INT4; 1 session at the 1B depths, INT4 and 16-bit
# (index: case x cache)
DEFAULT_CASES = "0,1,4,8,9,10,11"
BITS = (4, 16)

# Runs in this tree, a fresh process per case: inductor reads its kernel-profile switch at import.
PROBE = 'import os\nos.environ["TORCHINDUCTOR_CPP_ENABLE_KERNEL_PROFILE"] = "1"\n' + PROBE_SETUP + r"""
import copy
from xstreamvggt.compile import compile_step

def kernels(fn):
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        out = fn()
    events = prof.events()
    return out, sum(1 for e in events if "cpp_fused" in e.name), sum(1 for e in events if is_kernel(e, no_kernel))

with torch.no_grad():
    step = compile_step(model)
    t0 = time.perf_counter()
    for _ in range(2):  # the first call compiles; the second recompiles with the growing lengths as symbols
        step(torch.rand(B, 3, H, W, generator=g), caches)
    compile_s = time.perf_counter() - t0
    x = torch.rand(B, 3, H, W, generator=g)
    twins = copy.deepcopy(caches)
    eager_out = model.step(x, twins)
    compiled_out, fused, extern_ops = kernels(lambda: step(x, caches))
    fields = ("depth", "world_points", "pose_enc")
    diff = max(float((getattr(eager_out, f) - getattr(compiled_out, f)).abs().max()) for f in fields)
    t0 = time.perf_counter()
    step(x, caches)
    ms = (time.perf_counter() - t0) * 1e3
print(json.dumps({"fused": fused, "extern": extern_ops, "compiled": fused + extern_ops,
                  "compile_s": compile_s, "max_abs_diff": diff, "ms": ms}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", default="76daf88", help="git revision of the 'before' tree (eager only)")
    ap.add_argument("--cases", default=DEFAULT_CASES,
                    help=f"comma-separated indices into bench_step_ops's cases x caches (0-{2 * len(CASES) - 1})")
    ap.add_argument("--frames", type=int, default=8, help="eager warm-up frames (past the first prune)")
    args = ap.parse_args()
    picked = [(CASES[i // 2], BITS[i % 2]) for i in map(int, args.cases.split(","))]
    rows, ratios, vs_eager = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        before_tree = export(args.before, tmp)
        for case, bits in picked:
            batch = case[-1]
            before = probe(before_tree, case, bits, args.frames)
            eager = probe(REPO, case, bits, args.frames)["kernels"]
            now = run_in_tree(REPO, PROBE, *probe_args(case, bits, args.frames))
            rows.append([case[0], f"xstream {'int4' if bits == 4 else '16-bit'}", batch, before["kernels"],
                         eager, now["compiled"], now["fused"], f"{before['kernels'] / eager:.2f}x",
                         f"{before['kernels'] / now['compiled']:.2f}x", f"{eager / now['compiled']:.2f}x",
                         f"{now['compile_s']:.0f}", f"{now['max_abs_diff']:.1e}", f"{now['ms']:.0f}"])
            ratios.append(before["kernels"] / now["compiled"])
            vs_eager.append(eager / now["compiled"])
            print(rows[-1], flush=True)
    header = ["model", "cache", "sessions", "kernel ops before (eager)", "eager now", "compiled now",
              "of which fused C++ kernels", "before / eager", "before / compiled", "eager / compiled",
              "compile s (2 graphs, cache-warm if run before)", "max abs diff eager vs compiled", "compiled ms/step"]
    text = "\n".join([
        "# Kernels per steady-state step: eager vs compiled",
        "",
        f"Machine: {machine()}; one thread; random weights; `python bench/bench_compiled_ops.py --cases "
        f"{args.cases}` (before = `{args.before}`, eager, the tree before issue 11; now = this tree). One step of "
        f"all sessions after {args.frames} eager warm-up frames and the 2 compiling calls. Kernel ops: `aten::` "
        "ops that launch work themselves (bench_step_ops.py's `is_kernel`: no views, allocations or no-op "
        "conversions; syncs there: 0 now). "
        f"Compiled = fused C++ kernels + the kernel ops of inductor's extern calls. Sync ops counted: "
        f"{len(SYNC_OPS)} kinds, see step_ops.md.",
        "",
        table(header, rows),
        "",
        f"Over these cases: before / compiled {min(ratios):.2f}-{max(ratios):.2f}x, eager / compiled "
        f"{min(vs_eager):.2f}-{max(vs_eager):.2f}x.",
        "",
        READING,
        "",
    ])
    write("compiled_ops", text)


READING = """\
Reading it:

- The compiled step is what `--compile` serves; eager is the fallback (and what a GPU runs without it).
- "max abs diff": depth, points and the pose encoding of the same step from the same cache state, eager vs
  compiled: float32 reassociation in fused kernels, far inside the 1e-4 (of the largest value) that
  tests/test_session.py allows a compiled stream.
- Kernel ops are counted by bench_step_ops.py's `is_kernel` (since 338726b): views, allocations and no-op
  conversions do not count, and ops that allocate through `aten::empty` (`index_select`, `where`) do. By
  the rule before it (the run of this table before 98bfb53): eager before 2401 (now 1999, tiny INT4) and
  6021 (4846, mid INT4); compiled 530 (515), 757 (762), 498 (479). The compiled step's fused kernels are
  counted the same way by both, so its ratios fell less than eager's: before / compiled is 3.69-6.36x at
  2 sessions (was 4.06-7.95x), >= 3x in every case, INT4 included, while eager alone is 0.76-1.68x
  there (step_ops.md).
- **At the 1B model's depths** (the last two rows: every depth of the 1B model at the tiny width, one
  stream; see step_ops.md): before / compiled **4.02x** with INT4 (7524 -> 1873 kernels, 777 of them
  fused) and **4.60x** with 16-bit (4764 -> 1036), against 1.23x and 2.28x for the eager step. So at the
  real depth the compiled step meets the issue's 3x with one session too.
- The 2 sessions' cache code runs as one vmapped pass in the graph (`batching.vmapped`: from 2 sessions
  under compile, 562092e); the 1B-depth rows have one session, nothing to batch.
- The compiled step runs the key-group merge pass on every update (one graph serves every update, so it
  cannot skip it as eager does), and still has the fewest kernels: inductor fuses the pass's elementwise
  and indexing ops.
- Compile s: inductor keeps compiled kernels in an on-disk cache, so a case whose kernels were compiled
  before compiles in a fraction of the time. In this run the first five cases found their kernels there
  (from the run before, same model and cache code): 14-116 s, dynamo's and AOT autograd's tracing and the
  cached kernels' loading. The 1B-depth cases compiled cold: 1523 s (INT4) and 543 s (16-bit) on the
  2-core machine (the run before compiled the 4-layer cases cold in 205-597 s). On a GPU machine inductor
  compiles Triton kernels instead, in parallel on its cores; bench/gpu/run.sh reports that warm-up.
- Compiled ms/step: one step, noisy. At the full-size tokens the compiled steps take about what the eager
  ones do on this CPU (0.87-1.05 s against 1.0-1.3 s in step_ops.md): there the GEMMs and attention over
  2048 tokens take the time, not the ops' dispatch, and the INT4 step re-quantizes the key arena in the
  merge pass on every update, which eager skips there. At the 1B depths, one thread, the compiled steps
  are slower than eager on this CPU (4.1 s against 2.1 s with INT4, 2.8 s against 2.0 s with 16-bit):
  the INT4 graph re-quantizes 24 key arenas per step in its merge pass, which eager skips; why the 16-bit
  graph is slower too was not broken down (at the 4-layer full-size tokens, attention stays one extern
  flash call per layer in the graph, as in eager). Kernel counts are what this table is for; time on a GPU
  is bench/gpu/run.sh's.
- On CUDA the mode is "reduce-overhead": steady batches replay the compiled kernels as one CUDA graph on the
  graph slots (xstreamvggt/graph_slots.py), so the host issues one replay per step (and the slots'
  multi-tensor copies, one per dtype) instead of one launch per kernel (not measurable on this CPU machine)."""


if __name__ == "__main__":
    main()
