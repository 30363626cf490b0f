"""How long torch.compile takes to capture the steady-state step, per batch size: the compile that a
`serve --compile` warm-up, or a compile row of bench/gpu/run.sh, pays for every bucket.

The 1B model (random weights, float32) at a small frame (28x42: the time goes with the graph's ops, not
their sizes), xstream INT4; the sessions of each batch are restored from a snapshot of one session streamed
to the steady state, and the step runs on the CUDA-graph slots (`graph_slots`), as on a GPU. Per batch
size: the first frame's time (the compile), the next frames' (they must not compile again), and the graph
dynamo hands its backend (FX nodes, inputs). The backend is `aot_eager` (dynamo + AOT autograd: the
capture, without inductor's kernel generation, which on a GPU comes on top, with Triton's compiles).
Writes bench/results/compile_time.md.

    .venv/bin/python bench/bench_compile_time.py [--preset streamvggt-1b] [--batch 1,2,4,8] [--backend aot_eager]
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

from xstreamvggt.cache.batching import VMAP_MIN_BATCH  # noqa: E402
from xstreamvggt.compile import compile_step  # noqa: E402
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
    """What the table says: how the graph grows per session, one by one and vmapped, and what it means for
    bigger batches."""
    sized = [(r[0], r[4]) for r in rows if isinstance(r[4], int)]
    one_by_one = _growth([r for r in sized if r[0] < VMAP_MIN_BATCH])
    vmapped_rows = [r for r in sized if r[0] >= VMAP_MIN_BATCH]
    vmapped = _growth(vmapped_rows)
    cfg = model.cfg
    layers = cfg.aggregator.depth + (cfg.camera_head.trunk_depth if cfg.camera_head is not None else 0)
    parts = []
    if one_by_one is not None:
        parts.append(f"Below {VMAP_MIN_BATCH} sessions the cache code of the {layers} cache layers runs once per "
                     f"session inside the graph: about {one_by_one:,.0f} FX nodes per further session.")
    if vmapped is not None:
        b, n = vmapped_rows[-1]
        parts.append(f"From {VMAP_MIN_BATCH} on it runs once for the batch, vmapped as in eager mode "
                     f"(`cache/layer.py` `_batched`): about {vmapped:,.0f} nodes per further session (stacking "
                     f"each session's state and writing it back), so 32 sessions would make about "
                     f"{n + vmapped * (32 - b):,.0f}.")
    if not parts:
        return ""
    return "\nReading it: " + " ".join(parts) + """ Inductor's lowering and code generation come on top of
this capture, and on a GPU Triton's kernel compiles (in parallel, and shared between identical kernels).
So `serve --compile` pays minutes per warmed bucket on the 1B model, and seals the step after its warm-up
(docs/model.md); `bench/gpu/run.sh` spends most of its budget in the compile rows (bench/gpu/README.md).
"""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="streamvggt-1b")
    p.add_argument("--batch", default="1,2,4,8", help="batch sizes, e.g. 1,2,4,8")
    p.add_argument("--backend", default="aot_eager")
    args = p.parse_args(argv)
    batches = [int(b) for b in args.batch.split(",")]
    plan = SMOKE_PLAN.__class__(**{**SMOKE_PLAN.__dict__, "preset": args.preset, "dtype": "float32"})
    model = ModelSource(random_preset=plan.preset).load(torch.device("cpu"), dtype=plan.dtype)
    params = sum(p.numel() for p in model.parameters())
    seed, seed_frames = prefill(model, plan)
    graphs: list[tuple[int, int]] = []  # (FX nodes, inputs) of each graph dynamo captured
    inner = torch._dynamo.lookup_backend(args.backend)

    def measuring_backend(gm, example_inputs):
        graphs.append((len(gm.graph.nodes), sum(1 for n in gm.graph.nodes if n.op == "placeholder")))
        return inner(gm, example_inputs)

    step = compile_step(model, backend=measuring_backend, graph_slots=True)
    rows = []
    for b in batches:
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
            for s in sessions:
                s.close()
        new = graphs[before:]
        on_slots = step.buckets[(b, plan.height, plan.width)].graph_frames
        nodes, inputs = new[0] if new else ("-", "-")
        rows.append([b, f"{times[0]:.1f}", f"{max(times[1:]):.2f}", len(new), nodes, inputs,
                     f"{on_slots} of {1 + STEADY}"])
        print(rows[-1], file=sys.stderr, flush=True)
    header = ["sessions per batch", "first frame s (compile)", "slowest next frame s", "graphs compiled",
              "FX nodes", "graph inputs", "frames on the slots"]
    base = float(rows[0][1])
    text = f"""# Compile time of the steady-state step per batch size

Machine: {machine()}. `python bench/bench_compile_time.py --preset {args.preset} --batch {args.batch}
--backend {args.backend}`. Model `{args.preset}` ({params / 1e6:.0f}M parameters, random, float32) at
{plan.height}x{plan.width}, cache xstream INT4 L_max {plan.cache.max_tokens}; every session restored from one
snapshot of a session streamed to the steady state ({seed_frames} frames), so each batch compiles only the
graph its CUDA-graph slots replay. Backend `{args.backend}`: dynamo + AOT autograd, no kernel generation.

{table(header, rows)}

Compile time against one session: {', '.join(f'{r[0]}: {float(r[1]) / base:.1f}x' for r in rows)}.
{reading(rows, model)}"""
    write("compile_time", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
