"""A restart of `serve --compile` with its compile cache kept (`--compile-cache-dir`, the image's
XSV_COMPILE_CACHE_DIR on the weights volume) against one that compiles from nothing.

Starts the real server (`xstreamvggt serve --compile`, inductor) on loopback several times, one process
after another: first with an empty cache directory (a fresh container), then again with the directory
the first one filled (a restart). Per start: the seconds from launch until the server serves, the
warm-up's seconds (its `compile_warmup` event: batch sizes 1 and --max-batch-size compiled until every
cache layer is steady) and what the warm-up found in the directory or compiled (FX graphs and AOT
autograd graphs; hits are graphs loaded instead of compiled). Dynamo still traces every graph on a
restart: that part is not cached. Writes bench/results/compile_cache.md.

    .venv/bin/python bench/bench_compile_cache.py [--preset tiny] [--size 56] [--cache-tokens 64]
        [--max-batch-size 2] [--restarts 1]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

BENCH = Path(__file__).resolve().parent
sys.path.insert(0, str(BENCH))

from xstreamvggt_server.launcher import ServerProcess  # noqa: E402

from _machine import machine  # noqa: E402
from _report import table, write  # noqa: E402


def start_once(args, cache_dir: Path, log: Path) -> dict:
    """One server start: launch to serving, the warm-up event; then a graceful stop."""
    serve = ["--random-model", args.preset, "--device", "cpu", "--compile", "--compile-cache-dir", str(cache_dir),
             "--size", str(args.size), "--cache-tokens", str(args.cache_tokens),
             "--max-batch-size", str(args.max_batch_size), "--metrics-port", "off"]
    t0 = time.perf_counter()
    server = ServerProcess.start(serve, timeout_s=args.timeout, log_path=log, isolate_env=True)
    ready_s = time.perf_counter() - t0
    try:
        (warmup,) = server.events("compile_warmup")
    finally:
        server.stop()
    return {"ready_s": ready_s, **warmup}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="tiny")
    p.add_argument("--size", type=int, default=56, help="the server's --size (crop: W x 3/4 W)")
    p.add_argument("--cache-tokens", type=int, default=64, help="L_max: fewer warm-up frames than 2048")
    p.add_argument("--max-batch-size", type=int, default=2)
    p.add_argument("--restarts", type=int, default=1, help="starts after the first, with its directory kept")
    p.add_argument("--timeout", type=float, default=3600.0, help="seconds one start may take")
    args = p.parse_args()

    rows, runs = [], []
    with tempfile.TemporaryDirectory(prefix="xsv-compile-cache-") as tmp:
        kept = Path(tmp) / "compile-cache"
        for i in range(1 + args.restarts):
            name = "first start (empty directory)" if i == 0 else f"restart {i} (directory kept)"
            run = start_once(args, kept, Path(tmp) / f"server-{i}.log")
            runs.append(run)
            c = run["compile_cache"]
            rows.append([name, f"{run['ready_s']:.1f}", f"{run['seconds']:.1f}",
                         " / ".join(f"{b['seconds']:.1f}" for b in run["buckets"]),
                         f"{c['fx_graph_hits']} / {c['fx_graph_misses']}",
                         f"{c['autograd_hits']} / {c['autograd_misses']}"])
            print(f"{name}: ready in {run['ready_s']:.1f} s, warm-up {run['seconds']:.1f} s, {c}", flush=True)
        size = sum(f.stat().st_size for f in kept.rglob("*") if f.is_file())

    first, restarts = runs[0], runs[1:]
    header = ["start", "launch to serving s", "warm-up s", "per bucket s (batch " +
              " / ".join(str(b["batch_size"]) for b in first["buckets"]) + ")",
              "FX graphs loaded / compiled", "AOT graphs loaded / compiled"]
    ratio = [first["seconds"] / r["seconds"] for r in restarts if r["seconds"] > 0]
    h, w = first["buckets"][0]["height"], first["buckets"][0]["width"]
    text = f"""# A `serve --compile` restart with the compile cache kept

Machine: {machine()}.

    bench/bench_compile_cache.py --preset {args.preset} --size {args.size} --cache-tokens {args.cache_tokens} \
        --max-batch-size {args.max_batch_size} --restarts {args.restarts}

The real server (`xstreamvggt serve --compile --compile-cache-dir DIR`, inductor, mode {first['mode']}) on the
CPU, started {1 + args.restarts} times one after another with the same DIR: random `{args.preset}` weights,
frames {h}x{w}, xstream INT4 L_max {args.cache_tokens}. Warm-up: batch sizes 1 and {args.max_batch_size}
compiled, each streamed until every cache layer is steady (the `compile_warmup` event). Loaded: graphs the
warm-up found in DIR; compiled: graphs it generated and stored there. DIR after the runs: {size / 2**20:.1f} MiB.

{table(header, rows)}

Reading: the restart's warm-up was {' / '.join(f'{x:.2f}x' for x in ratio)} faster than the first start's (the
first's seconds over the restart's; the same server otherwise). What remains is dynamo's tracing of every
graph (not cached) and the warm-up frames themselves. On a GPU the cached part also holds Triton's kernel
compiles.
"""
    write("compile_cache", text)


if __name__ == "__main__":
    main()
