"""Where a cold torch.compile of the streaming step spends its time, per compiled graph and per phase of
torch's pipeline: dynamo's bytecode tracing, AOT autograd, inductor's lowering, its scheduler (fusion),
its kernel code generation, and the wait for the C++ kernels to build.

    python bench/bench_compile_phases.py [--bits 4,16] [--depths tiny] [--frames 4]

One stream at 392x518 (the tiny model's patch grid there matches the 1B's), xstream L_max 2048, through
`compile_step` (inductor, CPU, the blocks as nested compile regions as on main), one torch thread, each cache
in its own process with an empty inductor cache (a cold compile, as on a new machine). The times come from
torch's own compile-time counters (`torch._dynamo.utils.compilation_time_metrics`, seconds, inclusive of
what they call); a frame counts as compiling when its graph's counters moved. `--depths 1b` gives the model
the 1B's depths at the tiny width (bench_step_ops' `one_b_depths`; about 25-40 min for the INT4 cache on a
2-core CPU). Writes bench/results/compile_phases.md (`--depths 1b`: compile_phases_1b.md).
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

# After each frame: the sum of every counter so far, so a graph's share is the difference between frames.
PROBE = ONE_B_DEPTHS + r"""
import json, sys, time
import torch
import torch._dynamo.utils as dynamo_utils
torch.set_num_threads(1)
from xstreamvggt.cache import CacheConfig, build_stream_cache
from xstreamvggt.compile import compile_step
from xstreamvggt.model.streamvggt import build_model
bits, frames, depths = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
cfg = ModelConfig.preset("tiny")
cfg = one_b_depths(cfg) if depths == "1b" else cfg
torch.manual_seed(0)
model = build_model(cfg).eval()
caches = [build_stream_cache(cfg, CacheConfig("xstream", 2048, 16, kv_bits=bits, group_size=64))]
step = compile_step(model)
g = torch.Generator().manual_seed(0)
with torch.no_grad():
    for _ in range(frames):
        x = torch.rand(1, 3, 392, 518, generator=g)
        t0 = time.perf_counter()
        step(x, caches)
        wall = time.perf_counter() - t0
        sums = {k: [sum(v), len(v)] for k, v in dynamo_utils.compilation_time_metrics.items()}
        print(json.dumps({"wall": wall, "sums": sums}), flush=True)
"""

# (column, counter): each phase is an inclusive counter less the next phase's, so the columns add up.
PHASES = (
    ("dynamo tracing", ("_compile.compile_inner", "OutputGraph.call_user_compiler")),
    ("AOT autograd", ("OutputGraph.call_user_compiler", "compile_fx_inner")),
    ("inductor lowering", ("GraphLowering.run", None)),
    ("scheduler (fusion)", ("Scheduler.__init__", None)),
    ("kernel codegen", ("Scheduler.codegen", None)),
    ("C++ build wait", ("async_compile.wait", None)),
)


def run(bits: int, frames: int, depths: str) -> list[dict]:
    """The probe in a fresh process with an empty inductor cache: the counters' sums after each frame."""
    with tempfile.TemporaryDirectory() as cache_dir:
        env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": cache_dir, "PYTHONPATH": str(REPO)}
        out = subprocess.run([sys.executable, "-c", PROBE, str(bits), str(frames), depths],
                             capture_output=True, text=True, env=env, check=True)
    return [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]


def _total(sums: dict, key: str | None) -> float:
    return sums.get(key, [0.0, 0])[0] if key else 0.0


def graph_rows(label: str, frames: list[dict]) -> list[list]:
    """One row per frame that compiled: wall time, each phase's seconds, the kernel files built."""
    rows, before = [], {}
    for i, f in enumerate(frames):
        now = f["sums"]

        def moved(key: str | None, now=now, before=before) -> float:
            return _total(now, key) - _total(before, key)

        if moved("_compile.compile_inner") > 0:
            files = now.get("compile_file", [0, 0])[1] - before.get("compile_file", [0, 0])[1]
            phases = [moved(a) - moved(b) for _, (a, b) in PHASES]
            rest = f["wall"] - sum(phases)
            rows.append([label, i, f"{f['wall']:.1f}", *(f"{p:.1f}" for p in phases), f"{rest:.1f}", files])
        before = now
    return rows


def totals(rows: list[list]) -> list[list]:
    """Per cache, the sum of each column over its compiling frames."""
    out: dict[str, list[float]] = {}
    for r in rows:
        acc = out.setdefault(r[0], [0.0] * (len(r) - 2))
        for i, v in enumerate(r[2:]):
            acc[i] += float(v)
    return [[cache, *(f"{v:.0f}" for v in acc)] for cache, acc in out.items()]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bits", default="4,16", help="the caches' K/V bits, comma-separated (4: packed INT4)")
    p.add_argument("--depths", default="tiny", choices=("tiny", "1b"), help="the tiny preset's depths, or the 1B's")
    p.add_argument("--frames", type=int, default=4, help="frames streamed (the global caches evict from the third)")
    args = p.parse_args(argv)
    bits = [int(b) for b in args.bits.split(",")]
    rows = []
    for b in bits:
        frames = run(b, args.frames, args.depths)
        print(b, [round(f["wall"], 1) for f in frames], file=sys.stderr, flush=True)
        rows += graph_rows("packed INT4" if b == 4 else f"{b}-bit", frames)
    phases = [name + " s" for name, _ in PHASES]
    header = ["cache", "frame", "wall s", *phases, "other s", "C++ files built"]
    model = "the 1B model's depths at the tiny width" if args.depths == "1b" else "the tiny preset"
    text = f"""# Where the cold compile of the streaming step goes

Machine: {machine()}.
`python bench/bench_compile_phases.py --bits {args.bits} --depths {args.depths} --frames {args.frames}`:
{model}, one stream at 392x518, xstream L_max 2048, `compile_step` (inductor, CPU, the blocks as nested
compile regions), one torch thread, each cache in its own process with an empty inductor cache. One row
per frame that compiled a graph. The phases are torch's own compile-time counters, each inclusive counter
less the next phase's, so a row adds up to its wall time; "other" is the frame's run and what no counter
covers. "C++ build wait" is the time the compile waited for its kernels' C++ builds after generating them
(inductor's compile workers build them while the code generation goes on).

{table(header, rows)}

All compiling frames together, seconds:

{table(["cache", "wall s", *phases, "other s", "C++ files built"], totals(rows))}
"""
    write("compile_phases" if args.depths == "tiny" else "compile_phases_1b", text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
