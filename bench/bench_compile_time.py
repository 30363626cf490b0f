"""How long torch.compile takes to capture the steady-state step, per batch size: the compile that a
`serve --compile` warm-up, or a compile row of bench/gpu/run.sh, pays for every bucket.

The 1B model (random weights, float32) at a small frame (28x42: the time goes with the graph's ops, not
their sizes), xstream INT4; the sessions of each batch are restored from a snapshot of one session streamed
to the steady state, and the step runs on the CUDA-graph slots (`graph_slots`), as on a GPU. Per batch
size: the first frame's time (the compile), the next frames' (they must not compile again), and the graph
dynamo hands its backend (FX nodes, inputs). The backend is `aot_eager` (dynamo + AOT autograd: the
capture, without inductor's kernel generation, which on a GPU comes on top, with Triton's compiles).
Writes bench/results/compile_time.md.

    .venv/bin/python bench/bench_compile_time.py [--preset streamvggt-1b] [--batch 1,2,4,8] [--one-by-one 2]
        [--backend aot_eager]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

BENCH = Path(__file__).resolve().parent
sys.path.insert(0, str(BENCH))
sys.path.insert(0, str(BENCH / "gpu"))
from bench_gpu import SMOKE_PLAN, prefill  # noqa: E402

from xstreamvggt.cache import batching  # noqa: E402
from xstreamvggt.compile import compile_step, uncompile  # noqa: E402
from xstreamvggt.session import step_sessions  # noqa: E402
from xstreamvggt.snapshot import restore  # noqa: E402
from xstreamvggt.weights import ModelSource  # noqa: E402

from _machine import machine  # noqa: E402
from _report import table, write  # noqa: E402

STEADY = 2  # frames after the compiling one


def _growth(rows: list[tuple[int, int]]) -> float | None:
    """FX nodes per further session between the first and last of `rows` ((sessions, nodes)), if two."""
    if len(rows) < 2:
        return None
    (b0, n0), (b1, n1) = rows[0], rows[-1]
    return (n1 - n0) / (b1 - b0)


def reading(rows: list[list], model) -> str:
    """What the table says: how the graph grows per session, vmapped and one by one, and what it means for
    bigger batches."""
    cfg = model.cfg
    layers = cfg.aggregator.depth + (cfg.camera_head.trunk_depth if cfg.camera_head is not None else 0)
    sized = {(r[0], r[1]): (r[5], float(r[2])) for r in rows if isinstance(r[5], int)}
    vmapped_rows = sorted((b, n) for (b, how), (n, _) in sized.items() if how == VMAPPED and b >= 2)
    vmapped = _growth(vmapped_rows)
    parts = []
    if vmapped is not None:
        b, n = vmapped_rows[-1]
        parts.append(f"From 2 sessions on the cache code of the {layers} cache layers runs once for the batch, "
                     f"vmapped (`cache/batching.py` `vmapped`): about {vmapped:,.0f} FX nodes per further session "
                     f"(stacking each session's state and writing it back), so 32 sessions would make about "
                     f"{n + vmapped * (32 - b):,.0f}.")
    one = next((v for (b, _), v in sized.items() if b == 1), None)  # one session: nothing to batch ("-")
    for (b, how), (n, t) in sorted(sized.items()):
        mine = sized.get((b, VMAPPED))
        if how != ONE_BY_ONE or mine is None:
            continue
        extra = f", about {(n - one[0]) / (b - 1):,.0f} nodes per further session" if one and b > 1 else ""
        parts.append(f"With the cache code once per session instead (as the compiled step ran it before), {b} "
                     f"sessions make {n:,} nodes{extra}: {n / mine[0]:.2f}x the vmapped graph, in {t / mine[1]:.2f}x "
                     f"its compile time.")
    if not parts:
        return ""
    return "\nReading it: " + " ".join(parts) + """ Inductor's lowering and code generation come on top of
this capture, and on a GPU Triton's kernel compiles (in parallel, and shared between identical kernels).
So `serve --compile` pays minutes per warmed bucket on the 1B model, and seals the step after its warm-up
(docs/model.md); `bench/gpu/run.sh` spends most of its budget in the compile rows (bench/gpu/README.md).
"""


VMAPPED, ONE_BY_ONE = "vmapped", "one by one"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="streamvggt-1b")
    p.add_argument("--batch", default="1,2,4,8", help="batch sizes, e.g. 1,2,4,8")
    p.add_argument("--one-by-one", default="2",
                   help="batch sizes also compiled with each session's cache code on its own, for comparison "
                        "(comma-separated; empty: none)")
    p.add_argument("--backend", default="aot_eager")
    args = p.parse_args(argv)
    runs = [(int(b), VMAPPED) for b in args.batch.split(",")]
    runs += [(int(b), ONE_BY_ONE) for b in args.one_by_one.split(",") if b]
    plan = SMOKE_PLAN.__class__(**{**SMOKE_PLAN.__dict__, "preset": args.preset, "dtype": "float32"})
    model = ModelSource(random_preset=plan.preset).load(torch.device("cpu"), dtype=plan.dtype)
    params = sum(p.numel() for p in model.parameters())
    seed, seed_frames = prefill(model, plan)
    graphs: list[tuple[int, int]] = []  # (FX nodes, inputs) of each graph dynamo captured
    inner = torch._dynamo.lookup_backend(args.backend)

    def measuring_backend(gm, example_inputs):
        graphs.append((len(gm.graph.nodes), sum(1 for n in gm.graph.nodes if n.op == "placeholder")))
        return inner(gm, example_inputs)

    rows = []
    vmapped = batching.vmapped
    for b, how in runs:
        # a step of its own per run: the one-by-one graph of a batch size must not be served from the cache
        torch._dynamo.reset()
        uncompile(model)
        batching.vmapped = vmapped if how == VMAPPED else (lambda streams: False)
        step = compile_step(model, backend=measuring_backend, graph_slots=True)
        sessions = [restore(model, seed) for _ in range(b)]
        before = len(graphs)
        times = []
        try:
            for _ in range(1 + STEADY):
                frames = list(torch.rand(b, 3, plan.height, plan.width))
                t0 = time.perf_counter()
                step_sessions(model, sessions, frames)
                times.append(time.perf_counter() - t0)
        finally:
            batching.vmapped = vmapped
            for s in sessions:
                s.close()
        new = graphs[before:]
        on_slots = step.buckets[(b, plan.height, plan.width)].graph_frames
        nodes, inputs = new[0] if new else ("-", "-")
        rows.append([b, how if b > 1 else "-", f"{times[0]:.1f}", f"{max(times[1:]):.2f}", len(new), nodes, inputs,
                     f"{on_slots} of {1 + STEADY}"])
        print(rows[-1], file=sys.stderr, flush=True)
    header = ["sessions per batch", "cache code", "first frame s (compile)", "slowest next frame s",
              "graphs compiled", "FX nodes", "graph inputs", "frames on the slots"]
    base = float(rows[0][2])
    text = f"""# Compile time of the steady-state step per batch size

Machine: {machine()}. `python bench/bench_compile_time.py --preset {args.preset} --batch {args.batch}
--one-by-one {args.one_by_one} --backend {args.backend}`. Model `{args.preset}` ({params / 1e6:.0f}M parameters,
random, float32) at {plan.height}x{plan.width}, cache xstream INT4 L_max {plan.cache.max_tokens}; every session
restored from one snapshot of a session streamed to the steady state ({seed_frames} frames), so each batch
compiles only the graph its CUDA-graph slots replay. Backend `{args.backend}`: dynamo + AOT autograd, no kernel
generation. Each row compiles from scratch (`torch._dynamo.reset()`); "one by one" runs every session's cache
code on its own, as the compiled step did before it vmapped them.

{table(header, rows)}

Compile time against one session: {', '.join(f'{r[0]} ({r[1]}): {float(r[2]) / base:.1f}x' for r in rows)}.
{reading(rows, model)}"""
    write("compile_time", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
