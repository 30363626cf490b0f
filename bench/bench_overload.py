"""Overload figures: refusals by reason, health latency under silent streams, frame latency with many sessions.

Loopback servers in this process (tiny reference model, CPU, float32, xstream cache L_max 512
4-bit, input 98x70, raw RGB8 frames), bounded in count and time:

1. Admission: per scenario, how many sessions were admitted and how many refused, by reason,
   and whether every refusal carried a RetryInfo (where one can help) -- memory (capacity for K
   sessions, K + 2 opened), sessions (--max-sessions 4, 6 opened), client_quota
   (--max-sessions-per-client 2, 4 opened), session_bytes (a 16-bit cache with --max-session-bytes
   set to one 4-bit session), invalid (a SessionOpen without a frame size),
   grpc_concurrency (`--silent` streams that never send a SessionOpen).
2. Health under `--silent` silent streams: every Check's latency on the probe-only --health-port
   and on the main port, while the silent streams hold what they can; then a real session is admitted.
3. Frame latency with `--sessions` sessions x --max-batch-size 8: every session streams
   `--frames` frames in lock step (the next frame after the previous result); latency = result
   received - frame sent, client side. Then the fair-rounds figure at steady load: every session
   sends `--steady-frames` frames at a fixed rate, together `--steady-load` of the lock-step
   throughput (a load the server sustains); p50/p99 and the check p99 <= 2 x p50 are printed.
4. Memory of a full batch against its reservation: 8 default sessions at the slot size (112x112
   here) stepped together until their caches hold their bound, every allocation tracked by
   torch.profiler(profile_memory=True) (the CPU allocator's alloc/free events; peak = the largest
   running sum), against the batch workspace + 8 session reservations.

    .venv/bin/python bench/bench_overload.py [--silent 200] [--sessions 64] [--frames 10] [--steady-frames 8]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import grpc
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine
from _report import table, write
from grpc_common import CLIENT_OPTIONS, load_tiny_model, rgb_frames, start_server

H, W = 70, 98
RUN_TIMEOUT_S = 300  # every wait below is bounded


def percentile(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, max(0, round(q / 100 * (len(xs) - 1))))]


def ms(x: float) -> str:
    return f"{1000 * x:.1f}"


class Hold:
    """A request iterator that sends `first` (if any), then nothing until released."""

    def __init__(self, first=None) -> None:
        self.first = first
        self.release = threading.Event()

    def __iter__(self):
        if self.first is not None:
            yield self.first
        self.release.wait(RUN_TIMEOUT_S)


def open_message(pb, cache, **kw):
    return pb.ClientMessage(open=pb.SessionOpen(frame_width=W, frame_height=H, resize_mode=pb.RESIZE_MODE_NONE,
                                                cache=cache, **kw))


def try_open(stub, msg) -> tuple[str, object, Hold]:
    """Open a session and hold it; ('admitted', call, hold) or (reason, None, hold) on refusal."""
    from xstreamvggt_server.status import retry_after_seconds

    hold = Hold(msg)
    call = stub.Stream(iter(hold))
    try:
        first = next(call)
        assert first.WhichOneof("kind") == "accepted"
        return "admitted", call, hold
    except grpc.RpcError as e:
        retry = retry_after_seconds(e) is not None
        return f"{e.code().name}{' +RetryInfo' if retry else ''}", None, hold


def scenario(model, pb_grpc, cache_cfg, name: str, opens: list, **server_kw) -> list:
    """Run one admission scenario; returns [name, opened, admitted, refused by reason, codes]."""
    from xstreamvggt_server.metrics import REJECTION_REASONS

    server = start_server(model, default_cache=cache_cfg, **server_kw)
    channel = grpc.insecure_channel(f"127.0.0.1:{server.port}", options=CLIENT_OPTIONS)
    stub = pb_grpc.ReconstructionStub(channel)
    try:
        outcomes = [try_open(stub, m) for m in opens]
        rejected = {r: int(server.metrics.admission_rejections.labels(reason=r)._value.get())
                    for r in REJECTION_REASONS}
        codes = Counter(o for o, _c, _h in outcomes if o != "admitted")
        admitted = sum(o == "admitted" for o, _c, _h in outcomes)
        for _o, call, hold in outcomes:
            hold.release.set()
            if call is not None:
                call.cancel()
        by_reason = ", ".join(f"{r} {n}" for r, n in sorted(rejected.items()) if n) or "-"
        return [name, len(opens), admitted, by_reason, ", ".join(f"{c} x{n}" for c, n in sorted(codes.items()))]
    finally:
        channel.close()
        server.stop(0.2)


def full_batch_memory(model, cache_cfg, n: int = 8, size: int = 112) -> dict:
    """Peak tracked allocation bytes of a full batch of default sessions vs what the server reserves."""
    import math

    from torch.profiler import ProfilerActivity, profile

    from xstreamvggt.session import StreamingSession, step_sessions
    from xstreamvggt_server.config import ModelSource, ServerConfig
    from xstreamvggt_server.sizing import Sizer, estimate_batch_workspace, slot_size

    from grpc_common import TINY

    cfg = ServerConfig(model=ModelSource(model_config=TINY / "config.json", weights=TINY / "weights.safetensors"),
                       device="cpu", default_cache=cache_cfg, default_target_size=size, max_batch_size=n)
    ws = estimate_batch_workspace(model.cfg, cfg)
    hw = slot_size(cfg)
    res = Sizer(model.cfg, 4, cfg.max_pending_frames, ws, host_buffers=True).reservation(cache_cfg, hw)
    steps = 2 + math.ceil(2 * cache_cfg.max_tokens / model.cfg.tokens_per_frame(*hw))
    with torch.no_grad(), profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        sessions = [StreamingSession(model, cache_config=cache_cfg) for _ in range(n)]
        for _ in range(steps):
            step_sessions(model, sessions, [torch.rand(3, *hw) for _ in range(n)])
        held = sum(s.cache_bytes() for s in sessions)
        for s in sessions:
            s.close()
    live = peak = 0
    for _t, nbytes in sorted((e.start_ns(), e.nbytes()) for e in prof.profiler.kineto_results.events()
                             if e.name() == "[memory]"):
        live += nbytes
        peak = max(peak, live)
    return {"n": n, "hw": hw, "ws": ws.total_bytes, "sessions": n * res.total_bytes, "peak": peak, "held": held}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--silent", type=int, default=200, help="silent streams (never send anything)")
    ap.add_argument("--sessions", type=int, default=64, help="concurrent sessions for the frame latency")
    ap.add_argument("--frames", type=int, default=10, help="frames per session for the frame latency")
    ap.add_argument("--steady-frames", type=int, default=8, help="frames per session at steady load")
    ap.add_argument("--steady-load", type=float, default=0.4,
                    help="steady load: this fraction of the lock-step throughput, spread over the sessions")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    from grpc_health.v1 import health_pb2, health_pb2_grpc

    from xstreamvggt import wire
    from xstreamvggt.cache.config import CacheConfig
    from xstreamvggt.v1 import reconstruction_pb2 as pb, reconstruction_pb2_grpc as pb_grpc
    from xstreamvggt_server.codec import raw_frame
    from xstreamvggt_server.decode import decode_reservation
    from xstreamvggt_server.main import weights_bytes
    from xstreamvggt_server.sizing import Sizer, estimate_batch_workspace

    cache_cfg = CacheConfig(policy="xstream", max_tokens=512, kv_bits=4)
    cache_pb = wire.cache_settings_message(cache_cfg)
    model = load_tiny_model()
    frames = rgb_frames(args.frames, H, W)

    # ---- 1. admission: refusals by reason (the server's own sizing rule gives the room for K)
    from xstreamvggt_server.config import ModelSource, ServerConfig

    from grpc_common import TINY

    base = ServerConfig(model=ModelSource(model_config=TINY / "config.json", weights=TINY / "weights.safetensors"),
                        device="cpu", default_cache=cache_cfg, max_pending_frames=4)
    ws = estimate_batch_workspace(model.cfg, base)
    one = Sizer(model.cfg, 4, base.max_pending_frames, ws, host_buffers=True).reservation(cache_cfg, (H, W)).total_bytes
    fixed = weights_bytes(model) + ws.total_bytes + decode_reservation(base).total_bytes
    k = 6
    plain = open_message(pb, cache_pb)
    big = open_message(pb, pb.CacheSettings(policy=pb.CACHE_POLICY_XSTREAM, max_tokens=512, kv_bits=16))
    rows = [
        scenario(model, pb_grpc, cache_cfg, f"memory: room for {k}", [plain] * (k + 2),
                 capacity_bytes=fixed + k * one + one // 2, max_session_bytes=one),
        scenario(model, pb_grpc, cache_cfg, "sessions: --max-sessions 4", [plain] * 6, max_sessions=4),
        scenario(model, pb_grpc, cache_cfg, "client_quota: --max-sessions-per-client 2", [plain] * 4,
                 max_sessions_per_client=2),
        scenario(model, pb_grpc, cache_cfg, "session_bytes: a 16-bit cache, cap = one 4-bit session", [big, plain],
                 max_session_bytes=one),
        scenario(model, pb_grpc, cache_cfg, "invalid: no frame size",
                 [pb.ClientMessage(open=pb.SessionOpen(cache=cache_pb)), plain]),
    ]

    # ---- 1b + 2. silent streams: grpc_concurrency refusals and health latency
    server = start_server(model, default_cache=cache_cfg, health_port=0, max_sessions=16)
    channel = grpc.insecure_channel(f"127.0.0.1:{server.port}", options=CLIENT_OPTIONS)
    stub = pb_grpc.ReconstructionStub(channel)
    probes = {"health port": grpc.insecure_channel(f"127.0.0.1:{server.health_port}"), "main port": channel}
    latencies: dict[str, list[float]] = {name: [] for name in probes}
    failures: Counter = Counter()
    stop = threading.Event()

    def probe(name: str, ch) -> None:
        h = health_pb2_grpc.HealthStub(ch)
        h.Check(health_pb2.HealthCheckRequest(), timeout=10)  # connected before timing
        while not stop.is_set():
            t0 = time.perf_counter()
            try:
                h.Check(health_pb2.HealthCheckRequest(), timeout=5)
                latencies[name].append(time.perf_counter() - t0)
            except grpc.RpcError as e:
                failures[f"{name}: {e.code().name}"] += 1
            stop.wait(0.01)

    probe_threads = [threading.Thread(target=probe, args=item, daemon=True) for item in probes.items()]
    for t in probe_threads:
        t.start()
    time.sleep(0.3)
    holds = [Hold() for _ in range(args.silent)]
    calls = [stub.Stream(iter(h)) for h in holds]
    slots = server.cfg.stream_slots
    deadline = time.monotonic() + 60
    while sum(c.done() for c in calls) < args.silent - slots and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(2.0)  # probes while every slot is held
    stop.set()
    for t in probe_threads:
        t.join(10)
    refused = [c for c in calls if c.done()]
    from xstreamvggt_server.status import retry_after_seconds

    codes = Counter(c.code().name + (" +RetryInfo" if retry_after_seconds(c) is not None else "") for c in refused)
    # the unopened-stream cap (--max-unopened-streams) usually bites before the stream slots do
    by_reason = {r: int(server.metrics.admission_rejections.labels(reason=r)._value.get())
                 for r in ("unopened", "grpc_concurrency")}
    silent_held = args.silent - len(refused)
    for h, c in zip(holds, calls, strict=True):
        h.release.set()
        c.cancel()
    deadline = time.monotonic() + 30
    while server.stream_slots.in_flight and time.monotonic() < deadline:
        time.sleep(0.05)
    after, _call, hold = try_open(stub, plain)
    hold.release.set()
    if _call is not None:
        _call.cancel()
    rows.append([f"silent streams: {args.silent} ({slots} stream slots, unopened cap {server.cfg.unopened_limit})",
                 args.silent, silent_held, ", ".join(f"{r} {n}" for r, n in by_reason.items()),
                 ", ".join(f"{c} x{n}" for c, n in codes.items())])
    probes["health port"].close()
    channel.close()
    server.stop(0.2)

    # ---- 3. frame latency with many sessions
    server = start_server(model, default_cache=cache_cfg, max_sessions=args.sessions, max_batch_size=8,
                          admission_queue_size=16)
    channel = grpc.insecure_channel(f"127.0.0.1:{server.port}", options=CLIENT_OPTIONS)
    stub = pb_grpc.ReconstructionStub(channel)
    frame_lat: list[float] = []
    lost = []
    lock = threading.Lock()
    barrier = threading.Barrier(args.sessions)

    def session(k: int) -> None:
        got = threading.Semaphore(0)
        sent: dict[int, float] = {}

        def requests():
            yield open_message(pb, cache_pb)
            barrier.wait(RUN_TIMEOUT_S)
            for i in range(args.frames):
                sent[i] = time.perf_counter()
                yield pb.ClientMessage(frame=raw_frame(frames[i], i))
                if not got.acquire(timeout=RUN_TIMEOUT_S):
                    return
            yield pb.ClientMessage(close=pb.SessionClose())

        n = 0
        for msg in stub.Stream(requests(), timeout=RUN_TIMEOUT_S):
            if msg.WhichOneof("kind") == "result":
                dt = time.perf_counter() - sent[msg.result.sequence_number]
                with lock:
                    frame_lat.append(dt)
                n += 1
                got.release()
        if n != args.frames:
            lost.append(k)

    t0 = time.perf_counter()
    threads = [threading.Thread(target=session, args=(k,), daemon=True) for k in range(args.sessions)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(RUN_TIMEOUT_S)
    wall = time.perf_counter() - t0
    batches = server.worker.batches
    sustained_fps = len(frame_lat) / wall if wall > 0 else 0.0

    # ---- 3b. fair rounds at steady load: every session sends at a fixed rate the server sustains
    rate = args.steady_load * sustained_fps / args.sessions  # frames/s per session
    period = 1.0 / rate if rate > 0 else 1.0

    def steady(spread: bool) -> dict:
        """Every session sends `--steady-frames` frames, one per `period`: all on the same ticks
        (synchronised cameras: N ready sessions each round) or with phases spread over a period."""
        lat: list[float] = []
        queue: list[float] = []  # server side: frame arrival -> its forward pass starts (what the rounds decide)
        lost: list[int] = []
        barrier = threading.Barrier(args.sessions)

        def one(k: int) -> None:
            sent: dict[int, float] = {}

            def requests():
                yield open_message(pb, cache_pb)
                barrier.wait(RUN_TIMEOUT_S)
                start = time.perf_counter() + (period * k / args.sessions if spread else 0.0)
                for i in range(args.steady_frames):
                    delay = start + i * period - time.perf_counter()
                    if delay > 0:
                        time.sleep(delay)
                    sent[i] = time.perf_counter()
                    yield pb.ClientMessage(frame=raw_frame(frames[i % len(frames)], i))
                yield pb.ClientMessage(close=pb.SessionClose())

            n = 0
            for msg in stub.Stream(requests(), timeout=RUN_TIMEOUT_S):
                if msg.WhichOneof("kind") == "result":
                    dt = time.perf_counter() - sent[msg.result.sequence_number]
                    with lock:
                        lat.append(dt)
                        queue.append(msg.result.queue_seconds)
                    n += 1
            if n != args.steady_frames:
                lost.append(k)

        t0 = time.perf_counter()
        threads = [threading.Thread(target=one, args=(k,), daemon=True) for k in range(args.sessions)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(RUN_TIMEOUT_S)
        p50 = statistics.median(lat) if lat else float("nan")
        p99 = percentile(lat, 99) if lat else float("nan")
        return {"name": "phases spread over a period" if spread else "same ticks (N ready each round)",
                "lat": lat, "queue": queue, "lost": lost, "wall": time.perf_counter() - t0, "p50": p50,
                "p99": p99, "fair": bool(lat) and p99 <= 2 * p50}

    steady_runs = [steady(spread=False), steady(spread=True)]
    channel.close()
    server.stop(0.2)
    lock_p50 = statistics.median(frame_lat) if frame_lat else float("nan")
    lock_p99 = percentile(frame_lat, 99) if frame_lat else float("nan")
    print(f"lock step, {args.sessions} sessions x {args.frames} frames: p50 {ms(lock_p50)} ms, p99 {ms(lock_p99)} ms; "
          f"p99 <= 2 x p50: {'yes' if lock_p99 <= 2 * lock_p50 else 'NO'}")
    for run in steady_runs:
        print(f"steady load, {run['name']}, {args.sessions} sessions x {args.steady_frames} frames at {rate:.2f} "
              f"frames/s each ({args.steady_load:.0%} of {sustained_fps:.1f} frames/s): p50 {ms(run['p50'])} ms, "
              f"p99 {ms(run['p99'])} ms; p99 <= 2 x p50: {'yes' if run['fair'] else 'NO'}")

    # ---- 4. a full batch against its reservation
    mem = full_batch_memory(model, cache_cfg)

    def lat_row(name: str, xs: list[float]) -> list:
        if not xs:
            return [name, 0, "-", "-", "-"]
        return [name, len(xs), ms(statistics.median(xs)), ms(percentile(xs, 99)), ms(max(xs))]

    lines = [
        "# Overload: refusals by reason, health under silent streams, frame latency with many sessions",
        "",
        f"Machine: {machine()}.",
        f"Model: tiny reference (4.6M parameters), CPU, float32, torch threads {args.threads}; cache xstream "
        f"L_max 512, 4-bit; input {W}x{H}, raw RGB8; loopback servers in the benchmark's process.",
        "",
        "## Admission",
        "",
        table(["scenario", "opened", "admitted", "refused (metric reason)", "client saw"], rows),
        "",
        f"After the silent streams were cancelled a real session was: {after}.",
        "",
        f"## Health latency (ms) under {args.silent} silent streams ({silent_held} held open at once)",
        "",
        table(["probe target", "checks", "p50", "p99", "max"],
              [lat_row(name, xs) for name, xs in latencies.items()]),
        "",
        f"Failed checks: {dict(failures) or 'none'}.",
        "",
        f"## Frame latency (ms), {args.sessions} sessions x {args.frames} frames, --max-batch-size 8, lock step",
        "",
        table(["frames", "p50", "p99", "max", "p99 / p50", "wall s", "batches", "sessions short of frames"],
              [[len(frame_lat), ms(lock_p50) if frame_lat else "-", ms(lock_p99) if frame_lat else "-",
                ms(max(frame_lat)) if frame_lat else "-", f"{lock_p99 / lock_p50:.2f}" if frame_lat else "-",
                f"{wall:.1f}", batches, len(lost)]]),
        "",
        "A frame's latency includes waiting for its turn: with more ready sessions than the batch size, "
        "the worker's round-robin decides how long. Lock step is the worst case: every session always "
        "has a frame ready, so each waits ceil(64 / 8) = 8 rounds.",
        "",
        f"## Fair rounds at steady load (ms): {args.sessions} sessions x {args.steady_frames} frames, "
        f"--max-batch-size 8, each session at {rate:.2f} frames/s",
        "",
        f"Every session sends at a fixed rate, all on the same ticks or with phases spread over one period: together "
        f"{args.steady_load:.0%} of the {sustained_fps:.1f} frames/s the lock-step run sustained. "
        "Latency = result received - frame sent, client side; queue = the server's wait from the frame's "
        "arrival to the start of its forward pass (`FrameResult.queue_seconds`), the part the worker's rounds decide.",
        "",
        table(["arrivals", "frames", "p50", "p99", "max", "p99 / p50", "p99 <= 2 x p50", "queue p50", "queue p99",
               "wall s", "sessions short of frames"],
              [[run["name"], len(run["lat"]), ms(run["p50"]), ms(run["p99"]),
                ms(max(run["lat"])) if run["lat"] else "-",
                f"{run['p99'] / run['p50']:.2f}" if run["lat"] else "-", "yes" if run["fair"] else "NO",
                ms(statistics.median(run["queue"])) if run["queue"] else "-",
                ms(percentile(run["queue"], 99)) if run["queue"] else "-", f"{run['wall']:.1f}", len(run["lost"])]
               for run in steady_runs]),
        "",
        "Reading the check: with the same ticks a burst of N frames takes ceil(N / 8) rounds, so the queue wait "
        "spans 0 to ceil(N / 8) - 1 rounds and p99 / p50 is about 2 by construction; with spread phases p50 is "
        "one small forward pass, so any CPU stall on a shared machine lands in the p99 while the server's "
        "queue wait stays near 0 at p50. The lock-step row above (every session always ready) is the "
        "direct test of the rounds.",
        "",
        "## A full batch against its reservation (MiB, torch.profiler-tracked allocations)",
        "",
        table(["batch", "slot", "estimated batch workspace", "8 session reservations", "reserved in all",
               "measured peak", "caches at the end"],
              [[mem["n"], f"{mem['hw'][1]}x{mem['hw'][0]}", f"{mem['ws'] / 2**20:.1f}",
                f"{mem['sessions'] / 2**20:.1f}", f"{(mem['ws'] + mem['sessions']) / 2**20:.1f}",
                f"{mem['peak'] / 2**20:.1f}", f"{mem['held'] / 2**20:.1f}"]]),
        "",
        "Before issue 12, 40 silent streams (the --grpc-threads default) took every handler slot: health, "
        "GetServerInfo and new sessions got gRPC's bare RESOURCE_EXHAUSTED (no RetryInfo, no metric) for the "
        "idle timeout. Now Streams are refused beyond the slots with RetryInfo and a metric, 8 handler threads "
        "stay for unary calls, and --health-port serves probes on their own threads.",
        "",
    ]
    write("overload", "\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
