"""Prometheus metrics of the server: one registry, base units, no per-session labels.

The names are the project's contract with the dashboards and alerts: docs/server.md (Metrics)
lists them; deploy/grafana/dashboards/xstreamvggt.json and deploy/prometheus/alerts.yml use them.
Units come last (Prometheus naming: `..._bytes`, `..._seconds`, counters `..._total`); names renamed
for that are still exported under their old names for one release (`DEPRECATED_ALIASES`). Process
CPU, memory and file-descriptor metrics (`process_*`, Linux) come from prometheus_client's collector.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, ProcessCollector, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from xstreamvggt import wire

try:  # `*_created` series are noise for dashboards; keep the exposition to the named metrics
    from prometheus_client import disable_created_metrics

    disable_created_metrics()
except ImportError:  # prometheus-client < 0.18
    pass

from .admission import ADMISSION_REASONS

# Why a session was refused: the admission rules, a bad SessionOpen, a stream that did not open in
# time or beyond the unopened-stream cap, and the Stream-slot limit in front of gRPC's handler pool
# (`concurrency.StreamSlots`).
INVALID = "invalid"
UNOPENED = "unopened"
GRPC_CONCURRENCY = "grpc_concurrency"
REJECTION_REASONS = (*ADMISSION_REASONS, INVALID, UNOPENED, GRPC_CONCURRENCY)
END_REASONS = wire.END_REASONS.names  # client_end, idle_timeout, cancelled, error, drain
# How a `SessionOpen.resume_token` was answered (see server/resume.py).
RESUME_OUTCOMES = ("resumed", "restored", "not_found", "permission_denied", "busy")

# Seconds: from sub-millisecond queueing to multi-second frames of the 1B model on a CPU.
LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
BATCH_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32)


# old name -> new name; the old ones are exported until the release after 0.1 (docs/server.md, Metrics)
DEPRECATED_ALIASES = {
    "xstreamvggt_cache_bytes_reserved": "xstreamvggt_cache_reserved_bytes",
    "xstreamvggt_cache_bytes_in_use": "xstreamvggt_cache_in_use_bytes",
}


class _DeprecatedGaugeAliases(Collector):
    """Re-exports unlabelled gauges under their old names, read at scrape time (one source of truth)."""

    def __init__(self, gauges: dict[str, Gauge]) -> None:
        self.gauges = gauges  # old name -> the gauge now holding the value

    def collect(self) -> Iterator[Metric]:
        for old, gauge in self.gauges.items():
            for family in gauge.collect():
                alias = GaugeMetricFamily(old, f"DEPRECATED, use {family.name} (removed in the next release).")
                for sample in family.samples:
                    alias.add_metric([], sample.value)
                yield alias


class _CompiledStepPasses(Collector):
    """`--compile`: the compiled step's passes by path and its split batches, read at scrape time from the
    step's own counts (`xstreamvggt.compile.CompiledStep.pass_counts`, `split_batches`); zeros without one."""

    PATHS = ("graph", "compiled", "eager")  # the keys of `CompiledStep.pass_counts`

    def __init__(self) -> None:
        self.step: Callable[[], Any] = lambda: None  # set by `Metrics.follow_compiled_step`

    def collect(self) -> Iterator[Metric]:
        step = self.step()
        counts = {} if step is None else step.pass_counts()
        passes = CounterMetricFamily(
            "xstreamvggt_compiled_passes", "Forward passes of the compiled step (--compile), by how they ran: "
            "graph (CUDA-graph replay), compiled (compiled kernels, no CUDA graphs), eager (not warmed up).",
            labels=["path"])
        for path in self.PATHS:
            passes.add_metric([path], counts.get(path, 0))
        yield passes
        yield CounterMetricFamily(
            "xstreamvggt_split_batches", "Batches the compiled step ran as several warmed batches (a batch size "
            "or a mix of cache phases the warm-up did not compile).", value=0 if step is None else step.split_batches)


class Metrics:
    """All server metrics, registered in `self.registry` (never the global default registry,
    so several servers can live in one test process)."""

    def __init__(self) -> None:
        r = self.registry = CollectorRegistry(auto_describe=True)
        p = "xstreamvggt_"
        self.sessions_active = Gauge(p + "sessions_active", "Sessions currently admitted.", registry=r)
        self.sessions_capacity = Gauge(
            p + "sessions_capacity", "Most sessions admitted at once (session and compute limits).", registry=r)
        self.capacity_bytes = Gauge(
            p + "capacity_bytes",
            "Device memory available to sessions (after the weights, the batch workspace and the other fixed parts).",
            registry=r)
        self.cache_reserved_bytes = Gauge(
            p + "cache_reserved_bytes", "Bytes reserved by admitted sessions (cache budget + session buffers).",
            registry=r)
        self.cache_in_use_bytes = Gauge(
            p + "cache_in_use_bytes", "Bytes actually held by the sessions' KV caches.", registry=r)
        self.device_memory_allocated_bytes = Gauge(
            p + "device_memory_allocated_bytes",
            "Bytes allocated by tensors on the device (CUDA allocator; CPU: weights + caches).", registry=r)
        self.device_memory_reserved_bytes = Gauge(
            p + "device_memory_reserved_bytes",
            "Bytes the device's memory allocator holds (CUDA: memory_reserved, the CUDA graphs' pools and cached "
            "free blocks included; CPU: as allocated).", registry=r)
        self.device_bytes = Gauge(
            p + "device_bytes", "Device memory the server plans with: weights + fixed parts + session capacity.",
            registry=r)
        self.frames_received = Counter(p + "frames_received", "Frames received from clients.", registry=r)
        self.frames_processed = Counter(p + "frames_processed", "Frames run through the model.", registry=r)
        self.frames_dropped = Counter(
            p + "frames_dropped", "Frames dropped (backpressure or drain) and reported to the client.",
            registry=r)
        self.admission_rejections = Counter(
            p + "admission_rejections", "Sessions refused at admission, by reason.", ["reason"], registry=r)
        self.sessions_ended = Counter(p + "sessions_ended", "Sessions ended, by reason.", ["reason"], registry=r)
        self.queue_latency = Histogram(
            p + "queue_latency_seconds", "Frame arrival to start of its forward pass.",
            buckets=LATENCY_BUCKETS, registry=r)
        self.compute_latency = Histogram(
            p + "compute_latency_seconds", "Duration of one batched forward pass.",
            buckets=LATENCY_BUCKETS, registry=r)
        self.end_to_end_latency = Histogram(
            p + "end_to_end_latency_seconds", "Frame arrival to its result being handed to gRPC.",
            buckets=LATENCY_BUCKETS, registry=r)
        self.batch_size = Histogram(
            p + "batch_size", "Frames per forward pass.", buckets=BATCH_BUCKETS, registry=r)
        self.pending_frames = Gauge(p + "pending_frames", "Frames queued for the model, all sessions.", registry=r)
        self.batch_workspace_bytes = Gauge(
            p + "batch_workspace_bytes", "Activation workspace reserved once for a full batch.", registry=r)
        self.graph_pool_bytes = Gauge(
            p + "graph_pool_bytes", "Device memory the CUDA graphs' private pools hold (--compile on CUDA; "
            "measured after the warm-up, reserved like the batch workspace).", registry=r)
        self.weights_bytes = Gauge(p + "weights_bytes", "Device memory held by the model weights.", registry=r)
        self.sessions_detached = Gauge(
            p + "sessions_detached", "Sessions whose stream broke, kept for their resume window.", registry=r)
        self.session_resumes = Counter(
            p + "session_resumes", "Resume attempts (SessionOpen.resume_token), by outcome.", ["outcome"],
            registry=r)
        for outcome in RESUME_OUTCOMES:
            self.session_resumes.labels(outcome=outcome)
        self.snapshot_bytes = Counter(
            p + "snapshot_bytes", "Bytes of sessions saved to the snapshot store by drains.", registry=r)
        self.snapshot_latency = Histogram(
            p + "snapshot_seconds", "Time to snapshot one session and write it to the store.",
            buckets=LATENCY_BUCKETS, registry=r)
        self.snapshot_store_errors = Counter(
            p + "snapshot_store_errors", "Snapshot-store operations that failed (the store unreachable), by "
            "operation: save (a drain could not save a session) or restore (a resume could not look one up).",
            ["operation"], registry=r)
        for operation in ("save", "restore"):
            self.snapshot_store_errors.labels(operation=operation)
        self._compiled_passes = _CompiledStepPasses()
        r.register(self._compiled_passes)
        r.register(_DeprecatedGaugeAliases({"xstreamvggt_cache_bytes_reserved": self.cache_reserved_bytes,
                                            "xstreamvggt_cache_bytes_in_use": self.cache_in_use_bytes}))
        # process_cpu_seconds_total, process_resident_memory_bytes, process_open_fds, ... (from /proc; the
        # collector exports nothing where /proc is missing)
        ProcessCollector(registry=r)
        # Every labelled series exists from the start (alerts on rate() need the zero).
        for reason in REJECTION_REASONS:
            self.admission_rejections.labels(reason=reason)
        for reason in END_REASONS:
            self.sessions_ended.labels(reason=reason)

    def reject(self, reason: str) -> None:
        if reason not in REJECTION_REASONS:
            raise ValueError(f"unknown rejection reason {reason!r}")
        self.admission_rejections.labels(reason=reason).inc()

    def ended(self, reason: str) -> None:
        if reason not in END_REASONS:
            raise ValueError(f"unknown end reason {reason!r}")
        self.sessions_ended.labels(reason=reason).inc()

    def follow_compiled_step(self, step: Callable[[], Any]) -> None:
        """Export the pass counts of the `CompiledStep` that `step()` returns (None: none yet):
        `xstreamvggt_compiled_passes_total{path}` and `xstreamvggt_split_batches_total`."""
        self._compiled_passes.step = step

    def exposition(self) -> bytes:
        """The text format, as served on /metrics."""
        return generate_latest(self.registry)


def start_metrics_http(metrics: Metrics, host: str, port: int):
    """Serve /metrics on `host:port` (0 = any free port). Returns (server, bound_port)."""
    from prometheus_client import start_http_server

    server, _thread = start_http_server(port, addr=host, registry=metrics.registry)
    return server, server.server_port
