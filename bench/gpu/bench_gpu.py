"""One-shot GPU benchmark: the 1B model, bf16 weights, xstream INT4 L_max 2048, 1/8/32 sessions, eager vs compiled.

Run through `bench/gpu/run.sh` (which documents the flags). Everything happens in this one process: the
model is built once (random weights: speed and memory only), then for each mode (eager, then
`compile_step`) and each session count the sessions stream in lockstep through `step_sessions`, and 8
sessions stream through the real gRPC server (`XsvServer` on 127.0.0.1, batching worker) sharing the
model. Per run: frames/s per session and aggregate, p50/p99 frame latency (one `step_sessions` call, or
one frame's send-to-result time over gRPC), and memory: the peak during the measured frames (allocated,
plus what the CUDA graphs' pools hold beyond it) against the prediction weights + sum of the sessions'
cache budgets (closed form) + the CUDA-graph slots + the workspace measured for that batch size (the peak
of one steady-state step above weights, caches and slots); the work the host issues for one more profiled
steady-state step (`launches_per_step`: what issue 11's kernel-count target is about, measured on the GPU
itself); and the host synchronisations of one more steady-state model step, by CUDA's sync debug mode
(`host_syncs_per_step`: issue 11 asks for 0).

A time budget (default 450 s, for the 8-minute limit on one H100) is shared out: each row gets an equal
share of what is left when it starts, and its measured frames stop when that runs out (after at least
`MIN_MEASURED` of them); a warm-up (a compile) is not cut by the share, only by the whole budget, since
the compile is paid before anything can be measured. Rows after the budget are skipped; the table says
which rows were cut or skipped. The results file is rewritten after every row, so a run that is killed
keeps the rows it finished; and a watchdog (`--hard-limit-s`, default 560 s) ends the run before the device
tool's limit would, even inside a compile, writing the page with the row it stopped.
`--smoke` runs the same code on the tiny preset at a small size (CPU when there is no GPU) and
writes bench/results/gpu_smoke.md and .png instead of bench/results/gpu.md and .png.
"""

from __future__ import annotations

import argparse
import logging
import os
import statistics
import sys
import threading
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch


def _started() -> float:
    """The run's start on the perf_counter clock: run.sh's (`XSV_BENCH_STARTED`, epoch seconds, taken before
    its checks and installs and torch's import), else now. The log's clock and the watchdog count from it."""
    try:
        before = time.time() - float(os.environ.get("XSV_BENCH_STARTED", ""))
    except ValueError:
        before = 0.0
    return time.perf_counter() - min(max(before, 0.0), 3600.0)


STARTED = _started()
BENCH = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(BENCH))
from bench_step_ops import NO_KERNEL_OPS, is_kernel  # noqa: E402

from xstreamvggt.cache import CacheConfig, cache_budget  # noqa: E402
from xstreamvggt.compile import (  # noqa: E402
    GRAPH_WARM_UP_FRAMES,
    batch_step,
    compile_step,
    compiled_step_of,
    graph_pool_bytes,
    steady_state_frames,
)
from xstreamvggt.compile_cache import CacheCounts, compile_cache_dir  # noqa: E402
from xstreamvggt.config import ModelConfig  # noqa: E402
from xstreamvggt.precision import weight_bytes  # noqa: E402
from xstreamvggt.session import StreamingSession, step_sessions  # noqa: E402
from xstreamvggt.snapshot import restore, snapshot  # noqa: E402
from xstreamvggt.weights import ModelSource  # noqa: E402

from _machine import machine  # noqa: E402
from _report import RESULTS, mib, pyplot, table, write, write_figure  # noqa: E402

# measured frames a row takes even past its share of the budget (p50/p99 of fewer say little)
MIN_MEASURED = 4
# exit status when the watchdog ends the run (`Watchdog`)
WATCHDOG_EXIT = 3
# CUDA runtime/driver calls that put work on the GPU from the host: what an eager step is bound by
LAUNCH_CALLS = ("cudaLaunchKernel", "cuLaunchKernel", "cudaLaunchKernelExC", "cuLaunchKernelEx", "cudaGraphLaunch",
                "cudaMemcpyAsync", "cudaMemsetAsync")


@dataclass(frozen=True)
class Plan:
    preset: str
    dtype: str
    height: int
    width: int
    cache: CacheConfig
    sessions: tuple[int, ...]
    grpc_sessions: int
    frames: int  # measured frames per session after the cache reached its steady state
    budget_s: float
    out: str
    # in-process rows start from one session streamed to the full steady state (camera-trunk caches full
    # too: 4 tokens a frame, 514 frames at L_max 2048), restored into every session: the compiled step's
    # CUDA graphs replay only steady caches (xstreamvggt/graph_slots.py)
    prefill: bool = True
    # sessions of the "sealed" rows (0: none), a batch size that `sessions` does not warm: in compile mode the
    # step is sealed before them, as a server's is after its warm-up, so the batch runs as warmed parts
    # (`CompiledStep._parts`); the eager row of that size beside it is the baseline
    split_sessions: int = 0
    # seconds after the process started at which the watchdog ends the run (None: no watchdog). A compile
    # cannot be cut between frames, and the device tool's own limit (590 s) kills without a trace
    hard_limit_s: float | None = None


FULL_PLAN = Plan("streamvggt-1b", "bfloat16", 392, 518, CacheConfig(policy="xstream", max_tokens=2048, kv_bits=4),
                 sessions=(1, 8, 32), grpc_sessions=8, frames=16, budget_s=450.0, out="gpu",
                 split_sessions=5, hard_limit_s=560.0)
SMOKE_PLAN = Plan("tiny", "bfloat16", 28, 42, CacheConfig(policy="xstream", max_tokens=16, kv_bits=4, group_size=16,
                                                          pool_size=4),
                  sessions=(1, 2), grpc_sessions=2, frames=2, budget_s=1500.0, out="gpu_smoke",
                  split_sessions=3)


@dataclass
class Row:
    mode: str
    path: str
    sessions: int
    latencies: list[float] = field(default_factory=list)
    wall_s: float = 0.0
    frames_per_session: int = 0
    peak: int | None = None
    predicted: int | None = None
    workspace: int | None = None
    graph_pool: int | None = None  # bytes the CUDA graphs' pools hold after the row
    warmup_s: float | None = None
    launches: int | None = None
    syncs: HostSyncs | None = None
    note: str = ""


def log_line(message: str) -> None:
    """One progress line on stderr, stamped with the seconds since the process started."""
    print(f"[{time.perf_counter() - STARTED:6.1f}s] {message}", file=sys.stderr, flush=True)


@dataclass
class Progress:
    """Where the run is (the row running and its stage), for the page the watchdog writes."""

    row: tuple[str, str, int] | None = None  # (mode, path, sessions)
    stage: str = "start-up"
    row_started: float = 0.0

    def begin(self, mode: str, path: str, n: int) -> None:
        self.row, self.stage, self.row_started = (mode, path, n), "its start", time.perf_counter()

    def at(self, stage: str) -> None:
        self.stage = stage

    def end(self) -> None:
        self.row, self.stage = None, "the time between rows"


PROGRESS = Progress()  # one run per process: the row functions say their stage, the watchdog reads it


class Watchdog:
    """Ends the run `limit_s` after the process started, before the device tool's limit kills it without a
    trace (a compile cannot be cut between frames): calls `on_expire` (which writes the page, the running
    row marked as stopped), prints where the compile time went, and exits with `WATCHDOG_EXIT`."""

    def __init__(self, limit_s: float, on_expire) -> None:
        self.limit_s = limit_s
        self._on_expire = on_expire
        self._timer = threading.Timer(max(0.0, limit_s - (time.perf_counter() - STARTED)), self._expire)
        self._timer.daemon = True

    def start(self) -> Watchdog:
        self._timer.start()
        return self

    def cancel(self) -> None:
        self._timer.cancel()

    def _expire(self) -> None:
        try:
            log_line(f"watchdog: {self.limit_s:.0f} s limit reached during {PROGRESS.stage}; writing the page")
            self._on_expire()
            print(torch._dynamo.utils.compile_times(), file=sys.stderr)
        except BaseException as e:  # the exit below must happen whatever the page does
            print(f"bench/gpu: the watchdog's page failed: {first_line(e)}", file=sys.stderr)
        finally:
            sys.stderr.flush()
            sys.stdout.flush()
            os._exit(WATCHDOG_EXIT)


class CudagraphSkips(logging.Handler):
    """What inductor says when it does not wrap a graph in a CUDA graph ("skipping cudagraphs due to ...") or
    cannot replay one fast, whether or not that log prints: torch 2.8 logs it as a perf hint, 2.13 on its
    cudagraphs log. A compile row's note gives the first reason, which the frame counts alone would not show
    (the slot path then runs plain kernels)."""

    LOGGERS = ("torch._inductor.cudagraph_utils.__perf_hints", "torch._inductor.cudagraph_utils.__cudagraphs")

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.reasons: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        message = record.getMessage()
        if "cudagraph" in message.lower():
            self.reasons.append(message)

    def install(self) -> CudagraphSkips:
        for name in self.LOGGERS:
            logging.getLogger(name).addHandler(self)
        return self

    def note_since(self, seen: int) -> str:
        """The row note for the skips after the first `seen` ("" if none)."""
        new = self.reasons[seen:]
        return f"inductor's CUDA-graph warnings ({len(new)}): {new[0][:200]}" if new else ""


def first_line(e: BaseException, limit: int = 160) -> str:
    """`Type: first line of the message` (an exception may have no message: a bare `assert` in torch)."""
    text = next(iter(str(e).splitlines()), "")
    return f"{type(e).__name__}: {text[:limit]}" if text else type(e).__name__


def joined(*parts: str) -> str:
    """A row note from its parts, the empty ones left out."""
    return "; ".join(p for p in parts if p)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)


def peak(device: torch.device) -> int | None:
    """Device memory at its peak since `reset_peak`: the allocator's peak allocated + what the CUDA graphs'
    pools hold beyond their live tensors (the replays' activations, which the allocated counters never see:
    a replay allocates nothing). None off CUDA."""
    if device.type != "cuda":
        return None
    return int(torch.cuda.max_memory_allocated(device)) + graph_pool_bytes(device).uncounted


def pool_held(device: torch.device) -> int | None:
    """Bytes the CUDA graphs' private pools hold now (None off CUDA)."""
    return graph_pool_bytes(device).held if device.type == "cuda" else None


def launches_per_step(fn, device: torch.device) -> int | None:
    """Work the host issues for one call of `fn`, by torch.profiler: on CUDA, kernel launches, memcpys and
    memsets plus CUDA-graph launches (a replayed graph counts once); on CPU, kernel ops (`aten::` ops that
    launch work themselves, as bench/bench_step_ops.py's `is_kernel` counts them). None if profiling fails."""
    from torch.profiler import ProfilerActivity, profile

    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    try:
        with profile(activities=activities) as prof:
            fn()
            sync(device)
    except Exception as e:  # a profiler that cannot start must not cost the row
        print(f"bench/gpu: profiling failed: {type(e).__name__}: {e}", file=sys.stderr)
        return None
    events = prof.events()
    if device.type == "cuda":
        return sum(1 for e in events if e.name in LAUNCH_CALLS)
    no_kernel = set(NO_KERNEL_OPS)
    return sum(1 for e in events if is_kernel(e, no_kernel))


# what CUDA's sync debug mode says, in mode "warn", for each synchronising call (c10/cuda/CUDAFunctions)
SYNC_WARNING = "called a synchronizing CUDA operation"


@dataclass(frozen=True)
class HostSyncs:
    count: int
    sites: tuple[tuple[str, int], ...]  # (Python call site "path:line", syncs there), most first

    def __str__(self) -> str:
        return ", ".join(f"{site} x{n}" for site, n in self.sites[:3]) + (" ..." if len(self.sites) > 3 else "")


def host_syncs_per_step(fn, device: torch.device) -> HostSyncs | None:
    """Host synchronisations during one call of `fn`, as `torch.cuda.set_sync_debug_mode("warn")` reports
    them (a blocking copy to or from the host, `.item()`, `nonzero`, a stream or device synchronise...), and
    the Python lines that made them. None without CUDA. Any other warning `fn` raises is passed on; the debug
    mode is restored even if `fn` raises."""
    if device.type != "cuda":
        return None
    sync(device)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            fn()
        finally:
            torch.cuda.set_sync_debug_mode("default")
    sync(device)
    sites: dict[str, int] = {}
    for w in caught:
        if SYNC_WARNING in str(w.message):
            site = f"{_shown(w.filename).rpartition('site-packages/')[2]}:{w.lineno}"
            sites[site] = sites.get(site, 0) + 1
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    ranked = tuple(sorted(sites.items(), key=lambda kv: (-kv[1], kv[0])))
    return HostSyncs(sum(sites.values()), ranked)


def budget_bytes(model_cfg: ModelConfig, plan: Plan, frames: int) -> int:
    tpf = model_cfg.tokens_per_frame(plan.height, plan.width)
    dtype_bytes = 4 if plan.dtype == "float32" else 2
    return cache_budget(model_cfg, plan.cache, tpf, dtype_bytes=dtype_bytes, max_frames=frames).total_bytes


def warmup_frames(model, plan: Plan, prefilled: bool) -> int:
    """Unmeasured frames before a row measures: from a prefilled snapshot, the slots' CUDA-graph warm-up;
    else until the global caches are at L_max and have pruned twice (the camera-trunk caches still fill)."""
    if prefilled:
        return GRAPH_WARM_UP_FRAMES
    return steady_state_frames(model.cfg, plan.cache, plan.height, plan.width, camera=False)


def slot_bytes(model) -> int:
    """Bytes the compiled step's CUDA-graph slots hold (each a copy of one session's cache; 0 without)."""
    compiled = compiled_step_of(model)
    return 0 if compiled is None or compiled.slots is None else compiled.slots.nbytes


def graph_frames(model, n: int, plan: Plan) -> int | None:
    """Frames the compiled step has run on its CUDA-graph slots for this row's bucket (None: no slots)."""
    compiled = compiled_step_of(model)
    if compiled is None or compiled.slots is None:
        return None
    bucket = compiled.buckets.get((n, plan.height, plan.width))
    return 0 if bucket is None else bucket.graph_frames


def prefill(model, plan: Plan) -> tuple[bytes, int]:
    """A snapshot of one session streamed eagerly to the full steady state (every cache layer, the camera
    trunk's included, has pruned twice), and the frames that took."""
    n = steady_state_frames(model.cfg, plan.cache, plan.height, plan.width)
    session = StreamingSession(model, plan.cache)
    frames = torch.rand(n, 3, plan.height, plan.width, generator=torch.Generator().manual_seed(1))
    try:
        for i in range(n):
            session.step(frames[i])
        assert session._live_cache().steady, "the prefill did not reach the steady state"
        return snapshot(session), n
    finally:
        session.close()


def _shown(path: str) -> str:
    """`path` relative to the repository when it lies in it (the report does not name this machine's paths)."""
    repo = BENCH.parent
    return str(Path(path).relative_to(repo)) if Path(path).is_relative_to(repo) else path


def run_in_process(model, plan: Plan, mode: str, n: int, weights: int, deadline: float, end: float,
                   seed: tuple[bytes, int] | None = None, path: str = "in-process") -> Row:
    """n sessions in lockstep through step_sessions, new or restored from `seed` (`prefill`): warm-up, then
    plan.frames steps. The warm-up stops between frames past `end` (the whole budget's end), the measured
    frames past `deadline` (this row's share; after `MIN_MEASURED` of them), both perf_counter seconds; the
    row's note says so."""
    device = model.device
    warm = warmup_frames(model, plan, seed is not None)
    total = warm + plan.frames
    sessions = ([restore(model, seed[0]) for _ in range(n)] if seed is not None
                else [StreamingSession(model, plan.cache) for _ in range(n)])
    seen = seed[1] if seed is not None else 0
    gen = torch.Generator().manual_seed(n)
    frames = torch.rand(total, n, 3, plan.height, plan.width, generator=gen)
    row = Row(mode, path, n, frames_per_session=plan.frames)
    try:
        t0 = time.perf_counter()
        for i in range(warm):  # in compile mode this compiles the bucket
            if time.perf_counter() > end:
                row.note = f"time budget spent in the warm-up (frame {i} of {warm}, {time.perf_counter() - t0:.0f} s)"
                return row
            PROGRESS.at(f"warm-up frame {i} of {warm}")
            t_frame = time.perf_counter()
            step_sessions(model, sessions, list(frames[i]))
            if mode == "compile":  # a compile shows in the log as it goes, not only at the row's end
                log_line(f"{mode} {path} x{n}: warm-up frame {i} of {warm}: {time.perf_counter() - t_frame:.1f}s")
        sync(device)
        row.warmup_s = time.perf_counter() - t0
        # the workspace of one steady-state step: its peak above the weights, the sessions' caches and the
        # CUDA-graph slots (compile rows: the CUDA graphs' memory pool, which holds their activations, is in it)
        PROGRESS.at("the workspace, launch and host-sync passes")
        reset_peak(device)
        step_sessions(model, sessions, list(frames[warm]))
        sync(device)
        top = peak(device)
        if top is not None:
            row.workspace = top - weights - sum(s.cache_bytes() for s in sessions) - slot_bytes(model)
        row.launches = launches_per_step(lambda: step_sessions(model, sessions, list(frames[warm])), device)
        # the model step alone, its input already on the GPU: step_sessions' copy of the inputs to the GPU and
        # of the results to the host are blocking by design, around the step
        run = batch_step(model)
        x = frames[warm].to(device)
        row.syncs = host_syncs_per_step(lambda: run(x, [s.cache for s in sessions], dtype=sessions[0].dtype),
                                        device)
        if row.syncs is not None and row.syncs.count:
            row.note = f"host syncs at {row.syncs}"
        reset_peak(device)
        graphed = graph_frames(model, n, plan)
        before = compiled_passes(model)

        def measure() -> None:
            for i in range(warm, total):
                if i - warm >= MIN_MEASURED and time.perf_counter() > deadline:
                    row.note = joined(row.note, f"row time limit: {i - warm} of {plan.frames} frames measured")
                    break
                PROGRESS.at(f"measured frame {i - warm} of {plan.frames}")
                t0 = time.perf_counter()
                step_sessions(model, sessions, list(frames[i]))  # returns numpy results: synchronised
                row.latencies.append(time.perf_counter() - t0)

        t_start = time.perf_counter()
        # as in the server: the graphs recorded on the main thread (its warm-up), replayed on another (its
        # batching worker), which cudagraph trees keep per-thread state for
        on_another_thread(measure)
        row.frames_per_session = len(row.latencies)
        row.wall_s = time.perf_counter() - t_start
        now_graphed = graph_frames(model, n, plan)
        if graphed is not None and now_graphed is not None and path == "in-process":
            row.note = joined(row.note, f"{now_graphed - graphed} of {row.frames_per_session} measured frames on "
                                        "the CUDA-graph slots")
        if path == "sealed":  # its batch size has no bucket of its own: how the sealed step ran it
            row.note = joined(row.note, passes_note(before, compiled_passes(model)))
        row.peak = peak(device)
        row.graph_pool = pool_held(device)
        if row.workspace is not None:
            row.predicted = (weights + n * budget_bytes(model.cfg, plan, seen + total + 3) + row.workspace
                             + slot_bytes(model))
    finally:
        for s in sessions:
            s.close()
    return row


def on_another_thread(fn) -> None:
    """`fn()` on a new thread, waited for; what it raises is raised here."""
    raised: list[BaseException] = []

    def run() -> None:
        try:
            fn()
        except BaseException as e:
            raised.append(e)

    worker = threading.Thread(target=run, name="bench-measure")
    worker.start()
    worker.join()
    if raised:
        raise raised[0]


@contextmanager
def sealed(model) -> Iterator[None]:
    """The model's compiled step sealed inside the block (`CompiledStep.seal`: nothing compiles, a batch it
    did not warm runs as warmed parts or eagerly, as in a server after its warm-up), then as it was before.
    Nothing for an eager model."""
    step = compiled_step_of(model)
    was_sealed = step is not None and step.sealed
    if step is not None:
        step.seal()
    try:
        yield
    finally:
        if step is not None:
            step.sealed = was_sealed


def compiled_passes(model) -> dict[str, int] | None:
    """The model's compiled step's passes by path and its split batches so far (None: not compiled)."""
    step = compiled_step_of(model)
    return None if step is None else {**step.pass_counts(), "split": step.split_batches}


def passes_note(before: dict[str, int] | None, after: dict[str, int] | None) -> str:
    """How the compiled step ran a row's passes (`CompiledStep.pass_counts`), e.g. "passes: 40 graph, 3
    compiled, 0 eager; 2 batches split" ("" for an eager row)."""
    if after is None:
        return ""
    d = {k: v - (before or {}).get(k, 0) for k, v in after.items()}
    return f"passes: {d['graph']} graph, {d['compiled']} compiled, {d['eager']} eager; {d['split']} batches split"


def run_grpc(model, plan: Plan, mode: str, n: int, weights: int, deadline: float, end: float) -> Row:
    """n clients, one thread each, lockstep (next frame after the previous result) through XsvServer;
    the clients stop sending warm-up frames at `end`, measured ones at `deadline` (after `MIN_MEASURED`),
    both perf_counter seconds."""
    import grpc

    from xstreamvggt.v1 import reconstruction_pb2 as pb, reconstruction_pb2_grpc as pb_grpc
    from xstreamvggt_server.codec import raw_frame
    from xstreamvggt_server.config import ServerConfig
    from xstreamvggt_server.main import XsvServer

    device = model.device
    warm = warmup_frames(model, plan, prefilled=False)
    total = warm + plan.frames
    cfg = ServerConfig(model=ModelSource(random_preset=plan.preset), device=str(device), dtype=plan.dtype,
                       host="127.0.0.1", port=0, metrics_port=None, max_sessions=max(16, n),
                       max_pending_frames=2, capacity_bytes=64 << 30, default_cache=plan.cache,
                       default_target_size=max(plan.height, plan.width), batching=True, max_batch_size=n,
                       compile=mode == "compile" and plan.preset == SMOKE_PLAN.preset, idle_timeout_s=120.0)
    PROGRESS.at("the server's start-up")
    # its start-up streams a batch at the slot size to measure the workspace (on CUDA): with the step sealed
    # that runs eagerly, instead of compiling a bucket no row measures, which no time limit could cut short
    with sealed(model):
        server = XsvServer(cfg, model=model)
    server.start()
    rng = np.random.default_rng(0)
    clip = rng.integers(0, 256, (total, plan.height, plan.width, 3), dtype=np.uint8)
    row = Row(mode, "gRPC", n, frames_per_session=plan.frames)
    lock = threading.Lock()
    errors: list[str] = []
    starts: list[float] = []
    ends: list[float] = []
    cut: list[int] = []  # frames sent by clients that hit the row time limit

    def client() -> None:
        options = [("grpc.max_receive_message_length", 256 << 20), ("grpc.max_send_message_length", 256 << 20)]
        with grpc.insecure_channel(f"127.0.0.1:{server.port}", options=options) as channel:
            stub = pb_grpc.ReconstructionStub(channel)
            got = threading.Semaphore(0)
            sent: list[float] = []
            lat: list[float] = []

            def requests():
                yield pb.ClientMessage(open=pb.SessionOpen(frame_width=plan.width, frame_height=plan.height,
                                                           resize_mode=pb.RESIZE_MODE_NONE))
                for i in range(total):
                    if time.perf_counter() > (end if i < warm + MIN_MEASURED else deadline):
                        with lock:
                            cut.append(i)
                        break
                    sent.append(time.perf_counter())
                    yield pb.ClientMessage(frame=raw_frame(clip[i], i))
                    got.acquire()
                yield pb.ClientMessage(close=pb.SessionClose())

            try:  # the stream's own deadline: a stalled server cannot hold the client past the row
                for msg in stub.Stream(requests(), timeout=max(1.0, end - time.perf_counter()) + 60.0):
                    kind = msg.WhichOneof("kind")
                    if kind == "result":
                        lat.append(time.perf_counter() - sent[len(lat)])
                        got.release()
                    elif kind == "status" and msg.status.code != 0:
                        raise RuntimeError(f"server status {msg.status.code}: {msg.status.message}")
            except Exception as e:
                with lock:
                    errors.append(first_line(e, 120))
                got.release()
                return
            with lock:
                row.latencies.extend(lat[warm:])
                starts.append(sent[warm] if len(sent) > warm else time.perf_counter())
                ends.append(time.perf_counter())

    passes = ""
    try:
        threads = [threading.Thread(target=client, name=f"bench-client-{i}") for i in range(n)]
        reset_peak(device)
        before = compiled_passes(model)
        for t in threads:
            t.start()
        PROGRESS.at(f"{n} gRPC clients streaming")
        stop_at = max(time.perf_counter() + 1.0, end) + 60.0  # one deadline for all: joins do not add up
        for t in threads:
            t.join(timeout=max(0.0, stop_at - time.perf_counter()))
        passes = joined(f"{server.worker.frames / max(1, server.worker.batches):.2f} frames per pass",
                        passes_note(before, compiled_passes(model)))
    finally:
        server.stop()
    row.note = passes  # the worker's batching (--max-batch-delay-ms at its default)
    if errors:
        row.note = f"{len(errors)} client(s) failed: {errors[0]}"
    elif cut:
        row.note = f"row time limit: {len(cut)} client(s) stopped after {min(cut)} of {total} frames (incl. warm-up)"
    if starts:
        row.wall_s = max(ends) - min(starts)
    row.peak = peak(device)
    row.graph_pool = pool_held(device)
    return row


def frame_rates(r: Row) -> tuple[float, float]:
    """(frames/s per session, frames/s aggregate) of a row that measured frames."""
    if r.path == "gRPC":  # the latencies of every client's measured frames over the row's wall time
        if not r.wall_s:
            return 0.0, 0.0
        return len(r.latencies) / r.sessions / r.wall_s, len(r.latencies) / r.wall_s
    per_session = r.frames_per_session / r.wall_s
    return per_session, per_session * r.sessions


def fmt_row(r: Row) -> list:
    if not r.latencies:
        return [r.mode, r.path, r.sessions, *["-"] * 12, r.note or "not run"]
    lat = sorted(r.latencies)
    p50 = statistics.median(lat) * 1e3
    p99 = lat[min(len(lat) - 1, int(round(0.99 * (len(lat) - 1))))] * 1e3
    per_session, aggregate = frame_rates(r)
    mem = "-" if r.peak is None else mib(r.peak)
    pred = "-" if r.predicted is None else mib(r.predicted)
    dev = "-" if r.peak is None or r.predicted is None else f"{(r.peak - r.predicted) / r.predicted:+.1%}"
    ws = "-" if r.workspace is None else mib(r.workspace)
    pool = "-" if r.graph_pool is None else mib(r.graph_pool)
    warm = "-" if r.warmup_s is None else f"{r.warmup_s:.1f}"
    launches = "-" if r.launches is None else str(r.launches)
    syncs = "-" if r.syncs is None else str(r.syncs.count)
    return [r.mode, r.path, r.sessions, f"{per_session:.2f}", f"{aggregate:.2f}", f"{p50:.1f}", f"{p99:.1f}",
            mem, pred, dev, ws, pool, launches, syncs, warm, r.note]


def plot(rows: list[Row], path: Path, title: str, targets: bool) -> Path | None:
    """Two panels, sessions on the x axis: aggregate frames/s (in process: lines; gRPC: squares), with issue 11's
    targets where `targets`; and peak vs predicted GPU memory (GiB) of the in-process rows. None without
    matplotlib."""
    plt = pyplot()
    if plt is None:
        return None
    fig, (ax_fps, ax_mem) = plt.subplots(1, 2, figsize=(12, 4.5))
    measured = [r for r in rows if r.latencies]
    for colour, mode in enumerate(dict.fromkeys(r.mode for r in rows)):
        ours = [r for r in measured if r.mode == mode]
        inproc = sorted((r for r in ours if r.path == "in-process"), key=lambda r: r.sessions)
        if inproc:
            ax_fps.plot([r.sessions for r in inproc], [frame_rates(r)[1] for r in inproc], marker="o",
                        color=f"C{colour}", label=f"{mode}, in process")
        grpc_rows = [r for r in ours if r.path == "gRPC"]
        if grpc_rows:
            ax_fps.plot([r.sessions for r in grpc_rows], [frame_rates(r)[1] for r in grpc_rows], ls="none",
                        marker="s", ms=8, color=f"C{colour}", label=f"{mode}, gRPC")
        mem = [r for r in inproc if r.peak is not None and r.predicted is not None]
        if mem:
            ax_mem.plot([r.sessions for r in mem], [r.peak / 2**30 for r in mem], marker="o", color=f"C{colour}",
                        label=f"{mode}: peak")
            ax_mem.plot([r.sessions for r in mem], [r.predicted / 2**30 for r in mem], ls="--", marker="x",
                        color=f"C{colour}", label=f"{mode}: predicted")
    if targets:
        ax_fps.axhline(120, color="grey", ls=":", label="target: 120 aggregate (8+ sessions)")
        ax_fps.plot([1], [30], marker="_", ms=24, mew=2, ls="none", color="grey", label="target: 30 (1 session)")
    sessions = sorted({r.sessions for r in rows})
    for ax, ylabel, name in ((ax_fps, "frames/s, all sessions together", "throughput"),
                             (ax_mem, "GiB", "peak GPU memory vs the prediction")):
        ax.set_title(name)
        if not ax.lines:
            ax.text(0.5, 0.5, "memory is measured on CUDA only" if ax is ax_mem else "no row measured yet",
                    transform=ax.transAxes, ha="center")
            ax.set_axis_off()
            continue
        ax.set(xlabel="sessions", ylabel=ylabel)
        ax.set_ylim(bottom=0)
        ax.set_xscale("log", base=2)
        ax.set_xticks(sessions, [str(n) for n in sessions])
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    write_figure(fig, path, dpi=110)
    return path


def software(device: torch.device) -> str:
    """The versions the run depends on (on CUDA: Python, torch and CUDA too; `machine()` names them on a
    CPU), and whether the gRPC server imports (its stubs need a protobuf and grpcio at least as new as the
    ones that generated them: bench/gpu/wheels.sh carries them)."""
    import importlib.metadata as metadata

    parts = []
    if device.type == "cuda":
        parts = [f"Python {sys.version.split()[0]}", f"torch {torch.__version__}", f"CUDA {torch.version.cuda}"]
    for name in ("triton", "grpcio", "protobuf"):
        try:
            parts.append(f"{name} {metadata.version(name)}")
        except metadata.PackageNotFoundError:
            parts.append(f"no {name}")
    try:
        import xstreamvggt_server.main  # noqa: F401
    except Exception as e:
        parts.append(f"the gRPC server does not import ({first_line(e, 120)}; carry wheels: bench/gpu/wheels.sh)")
    return ", ".join(parts)


def report(plan: Plan, args: argparse.Namespace, device: torch.device, model, weights: int, rows: list[Row],
           planned: int, backend: str, modes: list[str], seed: tuple[bytes, int] | None, prefill_s: float,
           elapsed_s: float, env: str, remarks: list[str]) -> str:
    """The results page: how the run was made, what went wrong outside the rows (`remarks`), and the table of
    `rows` (of `planned`)."""
    header = ["mode", "path", "sessions", "frames/s per session", "frames/s aggregate", "p50 ms", "p99 ms",
              "peak MiB", "predicted MiB", "peak vs predicted", "workspace MiB", "CUDA-graph pool MiB",
              "launches per step", "host syncs per step", "warm-up s", "note"]
    tpf = model.cfg.tokens_per_frame(plan.height, plan.width)
    launch_note = ("the host's kernel launches, memcpys, memsets and CUDA-graph launches" if device.type == "cuda"
                   else "its kernel ops (no CUDA here)")
    sync_note = ("one more steady-state model step (eager: `StreamVGGT.step`; compile rows: the compiled step) "
                 "with its frames already on the GPU, the synchronising CUDA calls that "
                 "`torch.cuda.set_sync_debug_mode(\"warn\")` reports (issue 11 asks for 0; `step_sessions` copies "
                 "the frames in and the results out, blocking, around it)" if device.type == "cuda"
                 else "counted by CUDA's sync debug mode, so not here")
    compiled = compiled_step_of(model)
    compile_line = ("eager only (--no-compile)" if "compile" not in modes else
                    f"compile = `compile_step` with backend {backend}"
                    + (f" (mode {compiled.mode})" if compiled is not None else "")
                    + f"; compile cache `{_shown(compile_cache_dir())}` (a compile row's note counts the inductor "
                      "graphs it loaded from there: a warm-up that loads them is shorter than a cold one)")
    if seed is not None:
        warm_note = (f"in process, every session is restored from one snapshot of a session streamed eagerly "
                     f"to the full steady state before the rows ({seed[1]} frames, {prefill_s:.0f} s: every cache "
                     f"layer, the camera trunk's included, has pruned twice), then streams "
                     f"{warmup_frames(model, plan, True)} frames (in compile mode: compiling the bucket's "
                     f"steady-state graph and recording its CUDA graph on the bucket's slots)")
    else:
        warm_note = f"in process as over gRPC, {warmup_frames(model, plan, False)} frames from new sessions"
    incomplete = None if len(rows) == planned else f"Incomplete: {len(rows)} of {planned} rows so far."
    picture = ("" if pyplot() is None else
               f"\n![aggregate frames/s and peak vs predicted memory by sessions]({plan.out}.png)\n")
    return f"""{page_top(args, device, env, incomplete, remarks, elapsed_s)};
{compile_line}.

Model `{plan.preset}` with random weights stored in {plan.dtype} ({mib(weights)} MiB of parameters), frames
{plan.height}x{plan.width} ({tpf} tokens), cache {plan.cache.policy} INT{plan.cache.kv_bits} L_max
{plan.cache.max_tokens}; {plan.frames} measured frames per session after the caches reach their steady state
(at least {MIN_MEASURED} where a row runs out of its share of the time budget; lockstep: every session sends
its next frame when its previous result is back). In process: one
`step_sessions` call per frame for all sessions, the measured ones on a second thread (as the server's batching
worker replays the CUDA graphs its warm-up recorded on the main thread); gRPC: `XsvServer` on 127.0.0.1 with the
batching worker.
Sealed: in process, {plan.split_sessions} sessions, a batch size the rows above do not compile; in compile mode the step
is sealed first, as a server's is after its warm-up, so it runs the batch as the fewest warmed batches that add
up to it (`CompiledStep._parts`; the note counts the passes), against the eager row of that size.
Predicted memory = weights + sessions x cache budget (closed form) + the CUDA-graph slots made so far
(compile rows: one cache copy per batch row, `graph_slots`) + the workspace: the peak of one steady-state
step at that batch size above the weights, the caches and the slots (GPU only; compile rows: the CUDA graphs'
memory pools included). Peak: over the measured frames (gRPC: over the whole row), the allocator's peak
allocated plus what the CUDA graphs' private pools hold beyond their live tensors (the replays' activations,
which `max_memory_allocated` never sees: a replay allocates nothing). CUDA-graph pool: what those pools hold
after the row (the server takes it out of the sessions' capacity after its warm-up). Launches per
step: one profiled steady-state `step_sessions` call, {launch_note}. Host syncs per step: {sync_note}.
Warm-up, unmeasured: {warm_note}.
Over gRPC the sessions are new: {warmup_frames(model, plan, False)} frames, until the global caches are at
L_max and have pruned twice; their camera-trunk caches (4 tokens a frame) are still filling, so in compile
mode they run the compiled step without CUDA graphs, which replay steady caches only. The gRPC compile run
reuses the model's compiled step; its fill-level graphs compile in its warm-up, batch sizes the worker forms
in between on first use, inside the measured frames. Only the smoke run goes through the server's own
`--compile` warm-up (at its default frame size). Modes run in the order {', '.join(modes)}.

{table(header, [fmt_row(r) for r in rows])}
{picture}"""


def page_top(args: argparse.Namespace, device: torch.device, env: str, incomplete: str | None, remarks: list[str],
             elapsed_s: float) -> str:
    """The page's first lines: its title, in bold how far the run got (`incomplete`, None when done) and what
    went wrong outside the rows (`remarks`), the machine, and the command with its seconds so far."""
    title = "GPU benchmark" + (" (smoke run: tiny preset, NOT the GPU numbers)" if args.smoke else "")
    status = "".join(f"\n**{line}**\n" for line in [incomplete, *remarks] if line)
    machine_line = machine() if device.type != "cuda" else torch.cuda.get_device_name(device)
    return f"""# {title}
{status}
Machine: {machine_line}; device {device}; {env}.
`bench/gpu/run.sh{' ' + ' '.join(sys.argv[1:]) if sys.argv[1:] else ''}`, {elapsed_s:.0f} s"""


def starting_page(args: argparse.Namespace, device: torch.device, env: str, remarks: list[str]) -> str:
    """The page before the model exists: how far the run got (a run stopped or failed there says so)."""
    return page_top(args, device, env, "Incomplete: no row yet.", remarks, time.perf_counter() - STARTED) + ".\n"


def _counts(text: str) -> tuple[int, ...]:
    try:
        counts = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected session counts like 1,8,32, got {text!r}") from None
    if not counts or min(counts) < 1:
        raise argparse.ArgumentTypeError(f"session counts must be >= 1, got {text!r}")
    return counts


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--smoke", action="store_true", help="tiny preset at 28x42, writes gpu_smoke.md")
    p.add_argument("--device", default="auto", help="auto (CUDA when available), cuda, cpu")
    p.add_argument("--budget-s", type=float, default=None, help="skip what is left after this many seconds")
    p.add_argument("--no-compile", action="store_true", help="eager only")
    p.add_argument("--sessions", type=_counts, default=None,
                   help="in-process session counts, e.g. 1,8 (default: 1,8,32; --smoke: 1,2)")
    p.add_argument("--grpc-sessions", type=int, default=None, help="sessions of the gRPC rows (0: no gRPC rows)")
    p.add_argument("--split-sessions", type=int, default=None,
                   help="sessions of the sealed rows, a batch size --sessions does not warm (0: none; default 5, "
                        "--smoke: 3)")
    p.add_argument("--hard-limit-s", type=float, default=None,
                   help="end the run this many seconds after its start, writing the page first, even inside a "
                        "compile (default 560, under the device tool's 590 s; --smoke: none; 0: none)")
    p.add_argument("--compile-mode", default=None,
                   help="torch.compile mode (default: reduce-overhead on CUDA, default on CPU)")
    p.add_argument("--backend", default=None,
                   help="torch.compile backend (default inductor; --smoke: eager, i.e. dynamo capture without "
                        "kernel generation, since inductor needs minutes per recompile on a small CPU)")
    args = p.parse_args(argv)
    plan = SMOKE_PLAN if args.smoke else FULL_PLAN
    if args.sessions is not None:
        plan = replace(plan, sessions=args.sessions)
    if args.grpc_sessions is not None:
        if args.grpc_sessions < 0:
            p.error(f"--grpc-sessions must be >= 0, got {args.grpc_sessions}")
        plan = replace(plan, grpc_sessions=args.grpc_sessions)
    if args.split_sessions is not None:
        plan = replace(plan, split_sessions=args.split_sessions)
    if plan.split_sessions < 0 or plan.split_sessions in plan.sessions:  # the default checked too
        p.error(f"--split-sessions must be >= 0 and not one of --sessions, got {plan.split_sessions}")
    if args.budget_s is not None and not args.budget_s > 0:
        p.error(f"--budget-s must be > 0, got {args.budget_s}")
    if args.hard_limit_s is not None and args.hard_limit_s < 0:
        p.error(f"--hard-limit-s must be >= 0 (0: no watchdog), got {args.hard_limit_s}")
    budget = args.budget_s if args.budget_s is not None else plan.budget_s
    device = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available() else
                          ("cpu" if args.device == "auto" else args.device))
    if device.type != "cuda" and not args.smoke:
        print("bench/gpu: no CUDA device; run with --smoke for the CPU check", file=sys.stderr)
        return 2
    hard_limit = args.hard_limit_s if args.hard_limit_s is not None else plan.hard_limit_s
    env = software(device)
    print(f"bench/gpu: {env}", file=sys.stderr, flush=True)
    t_begin = time.perf_counter()
    end = t_begin + budget
    out = RESULTS / f"{plan.out}.md"
    modes = ["eager"] if args.no_compile else ["eager", "compile"]
    backend = args.backend or ("eager" if args.smoke else "inductor")
    # the sealed rows before the gRPC ones, whose worker (the step not sealed there) may compile their size
    runs = [("in-process", n) for n in plan.sessions]
    runs += [("sealed", plan.split_sessions)] if plan.split_sessions else []
    runs += [("gRPC", plan.grpc_sessions)] if plan.grpc_sessions else []
    what = (f"{plan.preset}, {plan.dtype}, {plan.height}x{plan.width}, {plan.cache.policy} INT{plan.cache.kv_bits} "
            f"L_max {plan.cache.max_tokens}, "
            + (torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU (smoke: not the GPU numbers)"))
    rows: list[Row] = []
    model = None
    weights, seed, prefill_s = 0, None, 0.0
    remarks: list[str] = []
    save_lock = threading.Lock()

    def save(shown: list[Row] | None = None) -> None:
        """The page (and its picture) with `shown` rows (default: those done); before the model exists, a
        page that says how far the run got."""
        shown = rows if shown is None else shown
        with save_lock:
            if model is None:
                write(out, starting_page(args, device, env, remarks or [f"The run is at {PROGRESS.stage}."]),
                      echo=False)
                return
            done = len(shown) == len(runs) * len(modes)
            write(out, report(plan, args, device, model, weights, shown, len(runs) * len(modes), backend, modes,
                              seed, prefill_s, time.perf_counter() - t_begin, env, remarks), echo=done)
            try:  # the table's picture, redrawn with it (a plot that fails must not cost the table)
                drawn = plot(shown, out.with_suffix(".png"), what, targets=not args.smoke)
            except Exception as e:
                print(f"bench/gpu: the plot failed: {first_line(e)}", file=sys.stderr)
            else:
                if done and drawn is not None:
                    print(f"bench/gpu: wrote {_shown(str(drawn))}", file=sys.stderr)

    def stopped_by_watchdog() -> None:
        remarks.append(f"Stopped by the watchdog {hard_limit:.0f} s after the start (`--hard-limit-s`), during "
                       f"{PROGRESS.stage}: a compile cannot be cut between frames.")
        shown = list(rows)
        if PROGRESS.row is not None and model is not None:
            mode, path, n = PROGRESS.row
            shown.append(Row(mode, path, n, note=f"stopped by the watchdog "
                                                 f"{time.perf_counter() - PROGRESS.row_started:.0f} s into the row, "
                                                 f"in {PROGRESS.stage}"))
        save(shown)

    watchdog = Watchdog(hard_limit, stopped_by_watchdog).start() if hard_limit else None
    PROGRESS.at("loading the model")
    save()  # a page before anything can fail
    try:
        model = ModelSource(random_preset=plan.preset).load(device, dtype=plan.dtype)
    except Exception as e:
        remarks.append(f"The model did not load: {first_line(e)}")
        save()
        print(f"bench/gpu: the model did not load: {first_line(e)}", file=sys.stderr)
        return 1
    weights = sum(weight_bytes(model).values())
    t0 = time.perf_counter()
    if plan.prefill:
        PROGRESS.at("the prefill")
        try:
            seed = prefill(model, plan)
        except Exception as e:  # the rows can still run, from new sessions
            remarks.append(f"The prefill failed ({first_line(e)}): the in-process rows start from new sessions.")
            if device.type == "cuda":
                torch.cuda.empty_cache()
    prefill_s = time.perf_counter() - t0
    log_line(f"prefill: {prefill_s:.1f}s")
    skips = CudagraphSkips().install()

    for mode in modes:
        if mode == "compile":
            # the smoke run takes the CUDA-graph path's slots too (on by default in mode reduce-overhead)
            compile_step(model, mode=args.compile_mode, backend=backend, graph_slots=True if args.smoke else None)
        for j, (path, n) in enumerate(runs):
            left = end - time.perf_counter()
            if left <= 0:
                rows.append(Row(mode, path, n, note=f"skipped: {budget:.0f} s time budget spent"))
                save()
                continue
            # each row gets an equal share of what is left (rows of later modes included), so one slow
            # row (a big batch) cannot eat the budget of the others
            rows_left = len(runs) - j + len(runs) * (len(modes) - 1 - modes.index(mode))
            deadline = time.perf_counter() + left / rows_left
            t0 = time.perf_counter()
            lookups = CacheCounts.now()
            skipped = len(skips.reasons)
            compiled = compiled_step_of(model)
            slots_error = None if compiled is None else compiled.slots_error
            PROGRESS.begin(mode, path, n)
            try:
                if path == "sealed":  # sealed for this row only: the gRPC row's new sessions compile their fill levels
                    with sealed(model):
                        rows.append(run_in_process(model, plan, mode, n, weights, deadline, end, seed, path))
                elif path == "in-process":
                    rows.append(run_in_process(model, plan, mode, n, weights, deadline, end, seed, path))
                else:
                    rows.append(run_grpc(model, plan, mode, n, weights, deadline, end))
            except torch.OutOfMemoryError:
                torch.cuda.empty_cache()
                rows.append(Row(mode, path, n, note="out of GPU memory"))
            except Exception as e:
                rows.append(Row(mode, path, n, note=f"failed: {first_line(e)}"))
            PROGRESS.end()
            # inductor's FX graphs (its generated code: the part a cache saves). AOT autograd's own cache
            # bypasses the slot graphs of these rows (the smoke run on inductor: 0 lookups), so it says nothing
            cached = CacheCounts.now().since(lookups)
            graphs = cached.fx_graph_hits + cached.fx_graph_misses
            loaded = f"compile cache: {cached.fx_graph_hits} of {graphs} inductor graphs loaded" if graphs else ""
            # CUDA graphs that were not made (inductor's reason) or were turned off (the slots' error)
            compiled = compiled_step_of(model)
            turned_off = (compiled.slots_error if compiled is not None and compiled.slots_error != slots_error
                          else None)
            rows[-1].note = joined(rows[-1].note, loaded, skips.note_since(skipped),
                                   f"CUDA graphs turned off: {turned_off[:200]}" if turned_off else "")
            log_line(f"{mode} {path} x{n}: {time.perf_counter() - t0:.1f}s")
            save()
    if watchdog is not None:
        watchdog.cancel()
    return 0


if __name__ == "__main__":
    sys.exit(main())
