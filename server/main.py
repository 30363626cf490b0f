"""Assemble and run the server: model, capacity, admission, worker, gRPC, health, metrics, drain.

    server = XsvServer(cfg).start()   # binds; `server.port`, `server.metrics_port`, `server.health_port`
    server.wait()                      # until drained / stopped
    server.drain()                     # SIGTERM path: health NOT_SERVING, refuse, finish, exit

`serve(cfg)` does all of that with SIGTERM/SIGINT handlers (what `xstreamvggt serve` runs).
"""

from __future__ import annotations

import errno
import gc
import ipaddress
import logging
import math
import os
import signal
import socket
import threading
import time
from concurrent import futures
from pathlib import Path
from typing import Any

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from xstreamvggt.compile import compiled_step_of, graph_pool_bytes
from xstreamvggt.images import model_input_size
from xstreamvggt.torch_support import usable_cores
from xstreamvggt.v1 import reconstruction_pb2 as pb, reconstruction_pb2_grpc as pb_grpc
from xstreamvggt.weights import UNTRAINED_WARNING, resolve_device

from .admission import AdmissionController, Ledger
from .auth import BearerTokenInterceptor
from .concurrency import StreamSlots
from .config import MAX_SESSION_FRACTION, GiB, ServerConfig
from .decode import DecodePool, decode_reservation
from .logs import event, setup_logging
from .metrics import GRPC_CONCURRENCY, Metrics, start_metrics_http
from .reflection import enable_reflection
from .service import ReconstructionService
from .sessions import SessionRegistry
from .sizing import (
    BatchWorkspace,
    Sizer,
    check_default_session,
    estimate_batch_workspace,
    graph_slot_bytes,
    slot_size,
)
from .worker import BatchingWorker

log = logging.getLogger("xstreamvggt.server")

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["Reconstruction"].full_name
CPU_DEFAULT_SESSION_BYTES = 2 * GiB  # CPU without --capacity-bytes: this much for sessions, on top
HEALTH_THREADS = 4  # the probe-only health server's pool: health calls return in microseconds


def load_model_from(cfg: ServerConfig, device) -> Any:
    """Load the configured model onto `device` in eval mode (weights loaded once, shared)."""
    model = cfg.model.load(device, dtype=cfg.dtype)
    if cfg.model.untrained:
        event("model_untrained", level=logging.WARNING, model=cfg.model.name, warning=UNTRAINED_WARNING)
    return model


def device_description(device) -> str:
    import platform

    import torch

    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return platform.processor() or platform.machine()


def weights_bytes(model) -> int:
    """Bytes of the model's parameters and buffers."""
    return sum(t.numel() * t.element_size() for t in (*model.parameters(), *model.buffers()))


def measure_capacity(cfg: ServerConfig, device, weights: int, workspace: int) -> int:
    """The server's device memory (weights + `workspace`, the fixed parts: batch workspace and, on
    CPU, decode pool + sessions), in bytes.

    CUDA: what this process holds now (the weights) + the free memory - the reserve, capped by
    --capacity-bytes. Elsewhere: --capacity-bytes, default weights + workspace + 2 GiB."""
    import torch

    if device.type == "cuda":
        torch.cuda.empty_cache()  # blocks cached from loading count as free: the plan covers what is reserved
        free, _total = torch.cuda.mem_get_info(device)
        measured = max(0, free + int(torch.cuda.memory_allocated(device)) - cfg.memory_reserve_bytes)
        return min(measured, cfg.capacity_bytes) if cfg.capacity_bytes else measured
    return cfg.capacity_bytes or weights + workspace + CPU_DEFAULT_SESSION_BYTES


def host_memory_bytes() -> int | None:
    """This machine's memory as this process may use it, bytes: the physical memory, or a container's cgroup
    limit where that is lower (None where neither can be read)."""
    sizes = []
    try:
        sizes.append(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):  # not a POSIX system
        pass
    try:
        sizes.append(int(Path("/sys/fs/cgroup/memory.max").read_text().strip()))
    except (OSError, ValueError):  # no cgroup v2, or "max" (no limit)
        pass
    return min(sizes) if sizes else None


def measure_batch_workspace(model, cfg: ServerConfig, device) -> BatchWorkspace:
    """The batch workspace: on CUDA measured, elsewhere `sizing.estimate_batch_workspace`.

    The CUDA pass streams a full batch of default sessions at the slot size until their caches
    hold their bound (bounded policies; at most 8 frames) and takes the largest step's peak
    `torch.cuda.max_memory_allocated` above what stays allocated around it: the larger of before and
    after the step, since the caches the first step allocates are the sessions' own reservations, not
    workspace. The full policy is not streamed to its `max_full_frames` at start: it keeps the estimate."""
    import torch

    estimate = estimate_batch_workspace(model.cfg, cfg)
    if device.type != "cuda" or not cfg.default_cache.bounded:
        return estimate
    from xstreamvggt.cache.policy import max_stored_tokens
    from xstreamvggt.session import StreamingSession, step_sessions

    h, w = slot_size(cfg)
    tpf = model.cfg.tokens_per_frame(h, w)
    stored = max_stored_tokens(cfg.default_cache.policy, cfg.default_cache.max_tokens, tpf) or tpf
    steps = min(8, 2 + -(-stored // tpf))
    n = estimate.batch_size
    sessions = [StreamingSession(model, cache_config=cfg.default_cache, dtype=cfg.dtype) for _ in range(n)]
    frames = [torch.rand(3, h, w, device=device) for _ in range(n)]
    peak = 0
    try:
        with torch.no_grad():
            for _ in range(steps):
                torch.cuda.synchronize(device)
                before = torch.cuda.memory_allocated(device)
                torch.cuda.reset_peak_memory_stats(device)
                step_sessions(model, sessions, frames)
                torch.cuda.synchronize(device)
                after = torch.cuda.memory_allocated(device)
                peak = max(peak, torch.cuda.max_memory_allocated(device) - max(before, after))
    finally:
        for s in sessions:
            s.close()
        del frames
        torch.cuda.empty_cache()
    return BatchWorkspace(slot_hw=(h, w), cached_tokens=estimate.cached_tokens,
                          slot_bytes=-(-peak // n), batch_size=n, measured=True)


def bind(server: grpc.Server, address: str, flag: str, creds: grpc.ServerCredentials | None = None) -> int:
    """Bind `server` to `address` ("host:port"; TLS with `creds`) and return the port bound; OSError naming
    `flag` where it cannot (the port is taken, or the host is no address of this machine). grpcio returns 0
    for that in some releases and raises RuntimeError in others."""
    try:
        port = server.add_secure_port(address, creds) if creds else server.add_insecure_port(address)
    except RuntimeError:
        port = 0
    if port == 0:
        raise OSError(f"{flag}: cannot bind {address} (the port is in use, or the host is not an address of "
                      f"this machine)")
    return port


def is_loopback(host: str) -> bool:
    """True for a loopback listen address (127.0.0.0/8, ::1, localhost)."""
    if host.strip("[]").lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class CheckOnlyHealth(health_pb2_grpc.HealthServicer):  # type: ignore[misc]  # grpc_health has no stubs
    """grpc.health.v1 with `Check` only (what probes call); `Watch` answers UNIMPLEMENTED."""

    def __init__(self, servicer: health.HealthServicer) -> None:
        self._servicer = servicer

    def Check(self, request: health_pb2.HealthCheckRequest, context: grpc.ServicerContext) -> Any:
        return self._servicer.Check(request, context)


# HTTP/2 keepalive of the serving port: the server pings a silent client every KEEPALIVE_TIME_S and
# drops the connection when an ack takes over KEEPALIVE_TIMEOUT_S (a vanished client's session then
# ends as cancelled within seconds, not at the idle timeout); it accepts client pings as often as
# every MIN_CLIENT_PING_INTERVAL_S, which must not exceed the client's keepalive time
# (xstreamvggt_client.channel.KEEPALIVE_TIME_S = 10 s), or the server would answer them with GOAWAY.
KEEPALIVE_TIME_S = 20.0
KEEPALIVE_TIMEOUT_S = 5.0
MIN_CLIENT_PING_INTERVAL_S = 5.0


def grpc_server_options(max_message_bytes: int) -> list[tuple[str, int]]:
    """Channel arguments of the serving port: message limits, keepalive, no port sharing."""
    return [("grpc.max_receive_message_length", max_message_bytes),
            ("grpc.max_send_message_length", max_message_bytes),
            ("grpc.keepalive_time_ms", int(KEEPALIVE_TIME_S * 1000)),
            ("grpc.keepalive_timeout_ms", int(KEEPALIVE_TIMEOUT_S * 1000)),
            ("grpc.http2.ping_timeout_ms", int(KEEPALIVE_TIMEOUT_S * 1000)),  # what times out a ping ack now
            ("grpc.keepalive_permit_without_calls", 1),
            ("grpc.http2.min_ping_interval_without_data_ms", int(MIN_CLIENT_PING_INTERVAL_S * 1000)),
            ("grpc.http2.max_pings_without_data", 0),
            ("grpc.so_reuseport", 0)]


def cpu_serving_threads() -> int:
    """torch intra-op threads for serving on the CPU: the cores this process may use, but one.

    The model's OpenMP threads spin between ops; on every core they starve the gRPC, decode and encode
    threads that feed them (`bench/results/server_threads.md`: 2 cores, tiny model at 98x70, a lock-step
    client: 41 ms a frame on 1 thread, 73 ms on 2)."""
    return max(1, usable_cores() - 1)


class XsvServer:
    """One server process: one device, one model, one worker."""

    def __init__(self, cfg: ServerConfig, model: Any = None) -> None:
        self.cfg = cfg.validate()
        import torch

        if cfg.torch_threads > 0:
            torch.set_num_threads(cfg.torch_threads)

        self.device = resolve_device(cfg.device) if model is None else next(model.parameters()).device
        self.model = model if model is not None else load_model_from(cfg, self.device)
        check_default_session(self.model.cfg, cfg)
        # Device memory: weights + one batch workspace (placed once) + the sessions' ledger.
        self.weights_bytes = weights_bytes(self.model)
        self.workspace = measure_batch_workspace(self.model, cfg, self.device)
        # The decode pool works in host memory: counted in the device memory when the device is the host.
        self.decode_pool = DecodePool(decode_reservation(cfg, cuda=self.device.type == "cuda"))
        self.decode_bytes = self.decode_pool.reservation.total_bytes if self.device.type != "cuda" else 0
        # --compile on CUDA: the CUDA graphs replay on a copy of one cache per batch row (graph slots)
        self.graph_slot_bytes = (graph_slot_bytes(self.model.cfg, cfg) if cfg.compile and self.device.type == "cuda"
                                 else 0)
        # and their private memory pools hold the graphs' activations: measured after the warm-up (`start`)
        self.graph_pool_bytes = 0
        self.device_bytes = measure_capacity(cfg, self.device, self.weights_bytes, self.fixed_bytes())
        self.sizer = Sizer(self.model.cfg, cfg.dtype_bytes, cfg.max_pending_frames, self.workspace,
                           host_buffers=self.device.type != "cuda")
        self.metrics = Metrics()
        if cfg.compile:  # the step's pass counts, read at scrape time (the step exists after the warm-up)
            self.metrics.follow_compiled_step(lambda: compiled_step_of(self.model))
        self.registry = SessionRegistry()
        self.measured_fps = 0.0
        self._plan_sessions()
        self.worker = BatchingWorker(self.model, self.registry, self.metrics, batching=cfg.batching,
                                     max_batch_size=cfg.max_batch_size,
                                     max_batch_delay_s=cfg.max_batch_delay_ms / 1000)
        self._description = device_description(self.device)
        self._torch = torch
        self._stopped = threading.Event()  # stop() began: background threads end
        self._executor: futures.ThreadPoolExecutor | None = None
        self._finished = threading.Event()  # stop() (and drain, if draining) completed
        self._drain_lock = threading.Lock()
        self._draining = False
        self.grpc_server: grpc.Server | None = None
        self.health_server: grpc.Server | None = None
        self.health = health.HealthServicer()
        self.port = 0
        self.health_port: int | None = None
        self.metrics_port: int | None = None
        self._metrics_http = None
        self._reaper = threading.Thread(target=self._reap, name="xsv-reaper", daemon=True)
        self._wire_metrics()

    # ---- numbers ----
    def fixed_bytes(self) -> int:
        """Device memory placed once besides the weights, in bytes: the batch workspace, the decode pool
        (CPU), and with --compile on CUDA the CUDA-graph slots and the graphs' memory pools."""
        return self.workspace.total_bytes + self.decode_bytes + self.graph_slot_bytes + self.graph_pool_bytes

    def _plan_sessions(self) -> None:
        """Share out what the weights and the fixed parts leave of the device: the sessions' capacity and
        the admission controller that reserves it. Raises ValueError when nothing is left."""
        cfg = self.cfg
        self.capacity = self.device_bytes - self.weights_bytes - self.fixed_bytes()
        if self.capacity <= 0:
            pool = self.decode_pool.reservation
            raise ValueError(f"--capacity-bytes {self.device_bytes} leaves nothing for sessions: the weights take "
                             f"{self.weights_bytes}, the batch workspace ({self.workspace.batch_size} x "
                             f"{self.workspace.slot_bytes} at {self.workspace.slot_hw[1]}x{self.workspace.slot_hw[0]}) "
                             f"{self.workspace.total_bytes} bytes and the decode pool "
                             f"({pool.slots} x {pool.slot_bytes}) "
                             f"{self.decode_bytes}"
                             + (f", and the CUDA-graph slots {self.graph_slot_bytes}" if self.graph_slot_bytes else "")
                             + (f", and the CUDA graphs' memory pools {self.graph_pool_bytes}"
                                if self.graph_pool_bytes else "")
                             + "; give more, or lower "
                             "--max-batch-size / --size / --decode-threads / --max-frame-pixels")
        max_session = cfg.max_session_bytes or int(self.capacity * MAX_SESSION_FRACTION)
        self.admission = AdmissionController(
            Ledger(self.capacity), cfg.max_sessions, cfg.admission_queue_size, cfg.retry_after_s,
            compute_limit=self._compute_limit, max_session_bytes=min(max_session, self.capacity),
            max_per_client=cfg.max_sessions_per_client)
        self.metrics.capacity_bytes.set(self.capacity)

    def _compute_limit(self) -> float:
        if self.cfg.target_fps <= 0 or self.measured_fps <= 0:
            return math.inf
        return max(1, math.floor(self.measured_fps / self.cfg.target_fps))

    def device_memory_allocated(self) -> int:
        if self.device.type == "cuda":
            return int(self._torch.cuda.memory_allocated(self.device))
        return self.weights_bytes + self.registry.cache_bytes_in_use()

    def device_memory_reserved(self) -> int:
        """Bytes the device's allocator holds for this process: on CUDA `torch.cuda.memory_reserved` (the CUDA
        graphs' pools and the freed blocks it keeps for reuse included), which must stay within
        `device_bytes`; elsewhere `device_memory_allocated`."""
        if self.device.type == "cuda":
            return int(self._torch.cuda.memory_reserved(self.device))
        return self.device_memory_allocated()

    def _wire_metrics(self) -> None:
        m = self.metrics
        m.sessions_active.set_function(lambda: self.admission.active)
        m.sessions_capacity.set_function(lambda: self.admission.session_limit)
        m.batch_workspace_bytes.set(self.workspace.total_bytes)
        m.weights_bytes.set(self.weights_bytes)
        m.cache_reserved_bytes.set_function(lambda: self.admission.ledger.reserved)
        m.cache_in_use_bytes.set_function(self.registry.cache_bytes_in_use)
        m.device_memory_allocated_bytes.set_function(self.device_memory_allocated)
        m.device_memory_reserved_bytes.set_function(self.device_memory_reserved)
        m.device_bytes.set(self.device_bytes)
        m.pending_frames.set_function(self.registry.pending_frames)

    def info_extra(self) -> dict:
        return {"device_description": self._description, "measured_fps": self.measured_fps,
                "device_memory_allocated": self.device_memory_allocated(),
                "weights_bytes": self.weights_bytes, "batch_workspace_bytes": self.workspace.total_bytes,
                "device_bytes": self.device_bytes}

    def warm_up_compiled(self) -> None:
        """--compile: compile the step for the warm batch sizes (`ServerConfig.warm_batch_sizes`) at the
        default frame size and log the time as a `compile_warmup` event; other buckets then run eagerly
        (`warm_up_server`)."""
        from xstreamvggt.compile import warm_up_server
        from xstreamvggt.compile_cache import use_compile_cache

        if self.cfg.compile_cache_dir is not None:
            try:
                use_compile_cache(self.cfg.compile_cache_dir)
            except ValueError as e:  # one the start-up check could not see: the flag named, as there
                raise ValueError(f"--compile-cache-dir: {e}") from None
        hw = self._default_hw()
        # the warm-up is long and otherwise silent (minutes for the 1B model on a GPU, more on a CPU)
        event("compile_warmup_started", batch_sizes=list(self.cfg.warm_batch_sizes), frame_hw=list(hw))
        event("compile_warmup", **warm_up_server(self.model, self.cfg.default_cache, hw,
                                                 self.cfg.warm_batch_sizes,
                                                 max_slot_bytes=self.graph_slot_bytes or None))

    def _set_aside_graph_pools(self) -> None:
        """After the compile warm-up: the memory the CUDA graphs' private pools now hold stays theirs while
        the server runs (no other allocation can use it, and a replay's activations live there, unseen by
        `torch.cuda.memory_allocated`), so it leaves the sessions' capacity before the first one is
        admitted. Eager batches still need the batch workspace beside it. Nothing on CPU."""
        self.graph_pool_bytes = graph_pool_bytes(self.device).held
        self.metrics.graph_pool_bytes.set(self.graph_pool_bytes)
        if self.graph_pool_bytes:
            self._plan_sessions()

    def _default_hw(self) -> tuple[int, int]:
        """(H, W) of the documented default session's model input: a 4:3 landscape camera (any resolution)
        at the default --resize and --size, by the one size rule (518 x 392 in crop mode; pad, and none
        taken as pad: a square). The compile warm-up's buckets and the calibration use it."""
        mode = self.cfg.default_resize_mode if self.cfg.default_resize_mode != "none" else "pad"
        return model_input_size(3, 4, mode, self.cfg.default_target_size, self.model.cfg.patch_size)

    def calibrate(self) -> float:
        """Measure aggregate frames/s at the default session config (for the compute limit)."""
        from xstreamvggt.session import StreamingSession, step_sessions

        h, w = self._default_hw()
        n = max(1, min(4, self.cfg.max_sessions, self.cfg.largest_batch))
        sessions = [StreamingSession(self.model, cache_config=self.cfg.default_cache, dtype=self.cfg.dtype)
                     for _ in range(n)]
        frames = [self._torch.rand(3, h, w) for _ in range(n)]
        with self._torch.no_grad():
            step_sessions(self.model, sessions, frames)  # warm-up
            t0 = time.perf_counter()
            for _ in range(max(1, self.cfg.calibrate_frames)):
                step_sessions(self.model, sessions, frames)
            dt = time.perf_counter() - t0
        for s in sessions:
            s.close()
        self.measured_fps = n * max(1, self.cfg.calibrate_frames) / dt
        return self.measured_fps

    # ---- lifecycle ----
    def start(self) -> XsvServer:
        cfg = self.cfg
        if cfg.compile:
            self.warm_up_compiled()
            self._set_aside_graph_pools()
        if cfg.target_fps > 0:
            self.calibrate()
        self.stream_slots = StreamSlots(cfg.stream_slots, cfg.retry_after_s,
                                        on_refuse=lambda: self.metrics.reject(GRPC_CONCURRENCY))
        interceptors: list[grpc.ServerInterceptor] = [self.stream_slots]
        if cfg.auth_token:
            interceptors.insert(0, BearerTokenInterceptor(cfg.auth_token))  # unauthenticated: no slot taken
        options = grpc_server_options(cfg.max_message_bytes)
        self._executor = futures.ThreadPoolExecutor(max_workers=cfg.handler_threads, thread_name_prefix="xsv-grpc")
        # StreamSlots keeps streams below the pool size; gRPC's own limit is only a backstop (calls
        # beyond the pool wait for a thread: unary calls take milliseconds).
        server = grpc.server(self._executor, interceptors=interceptors, options=options,
                             maximum_concurrent_rpcs=2 * cfg.handler_threads)
        self.service = ReconstructionService(cfg, self.model, str(self.device), self.admission, self.registry,
                                             self.metrics, self.registry.wake, info_extra=self.info_extra,
                                             sizer=self.sizer, decode_pool=self.decode_pool)
        pb_grpc.add_ReconstructionServicer_to_server(self.service, server)
        health_pb2_grpc.add_HealthServicer_to_server(self.health, server)
        enable_reflection((SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name), server)
        address = f"{cfg.host}:{cfg.port}"
        if cfg.tls:
            creds = grpc.ssl_server_credentials(
                [(cfg.tls.key.read_bytes(), cfg.tls.cert.read_bytes())],
                root_certificates=cfg.tls.client_ca.read_bytes() if cfg.tls.client_ca else None,
                require_client_auth=cfg.tls.client_ca is not None)
            self.port = bind(server, address, "--port", creds)
        else:
            self.port = bind(server, address, "--port")
        if cfg.health_port is not None:
            self.health_server, self.health_port = self._start_health_server()
        if cfg.metrics_port is not None:
            try:
                self._metrics_http, self.metrics_port = start_metrics_http(self.metrics, cfg.metrics_host,
                                                                           cfg.metrics_port)
            except OSError as e:
                if self.health_server is not None:  # started above: it would answer for a server that is not
                    self.health_server.stop(0)
                # the host is not this machine's (or no address at all), else the port is taken
                bad_host = isinstance(e, socket.gaierror) or e.errno == errno.EADDRNOTAVAIL
                raise OSError(f"{'--metrics-host' if bad_host else '--metrics-port'}: cannot bind "
                              f"{cfg.metrics_host}:{cfg.metrics_port} ({e.strerror or e})") from None
        self.worker.start()
        self._reaper.start()
        server.start()
        self.grpc_server = server
        for name in ("", SERVICE_NAME):
            self.health.set(name, health_pb2.HealthCheckResponse.SERVING)
        default_budget = self._default_budget()
        event("server_start", address=f"{cfg.host}:{self.port}", metrics_port=self.metrics_port,
              health_port=self.health_port,
              device=str(self.device), device_description=self._description, model=cfg.model.name,
              dtype=cfg.dtype, capacity_bytes=self.capacity, device_bytes=self.device_bytes,
              weights_bytes=self.weights_bytes, batch_workspace_bytes=self.workspace.total_bytes,
              batch_workspace_measured=self.workspace.measured, decode_pool_bytes=self.decode_bytes,
              graph_slot_bytes=self.graph_slot_bytes, graph_pool_bytes=self.graph_pool_bytes,
              decode_threads=self.decode_pool.reservation.slots, max_session_bytes=self.admission.max_session_bytes,
              max_sessions=cfg.max_sessions,
              session_limit=self.admission.session_limit, measured_fps=round(self.measured_fps, 2),
              tls=bool(cfg.tls), mtls=bool(cfg.tls and cfg.tls.client_ca), auth=bool(cfg.auth_token),
              batching=cfg.batching, default_budget_bytes=default_budget,
              default_sessions_fit=self.admission.sessions_fit(default_budget))
        self._warn_if_exposed()
        self._warn_if_host_memory_short()
        return self

    def _start_health_server(self) -> tuple[grpc.Server, int]:
        """The probe-only gRPC server: Check of the same HealthServicer (so a drain shows there too) on
        its own port and thread pool, never starved by streams. Plain text, no token: probes send
        neither. No Watch: a watcher holds a thread for as long as it likes."""
        cfg = self.cfg
        server = grpc.server(futures.ThreadPoolExecutor(max_workers=HEALTH_THREADS, thread_name_prefix="xsv-health"),
                             options=[("grpc.so_reuseport", 0)])
        health_pb2_grpc.add_HealthServicer_to_server(CheckOnlyHealth(self.health), server)
        address = f"{cfg.host}:{cfg.health_port}"
        port = bind(server, address, "--health-port")
        server.start()
        return server, port

    def _warn_if_exposed(self) -> None:
        """One warning when the service listens beyond loopback without TLS or a token (or /metrics
        does: it carries no secrets but tells the load and the sizing to anyone)."""
        cfg = self.cfg
        open_grpc = not is_loopback(cfg.host) and not cfg.tls and not cfg.auth_token
        open_metrics = self.metrics_port is not None and not is_loopback(cfg.metrics_host)
        if open_grpc:
            event("insecure_listen", level=logging.WARNING, address=f"{cfg.host}:{self.port}",
                  metrics=f"{cfg.metrics_host}:{self.metrics_port}" if open_metrics else None,
                  warning=f"serving on {cfg.host}, beyond loopback, with no TLS and no bearer token: anyone who "
                          f"reaches this port can open sessions. Set --tls-cert/--tls-key and/or --auth-token[-file], "
                          f"or --host 127.0.0.1 behind a proxy that authenticates")

    def _warn_if_host_memory_short(self) -> None:
        """One warning where the plan's host part (all of it on a CPU device; the decode pool with CUDA) exceeds
        the machine's memory (`host_memory_bytes`): admission then no longer keeps the process within it."""
        host = host_memory_bytes()
        on_host = self.device.type != "cuda"
        planned = self.device_bytes if on_host else self.decode_pool.reservation.total_bytes
        if host is None or planned <= host:
            return
        what = "the weights, batch workspace, decode pool and sessions" if on_host else "the decode pool"
        event("host_memory_short", level=logging.WARNING, planned_bytes=planned, host_bytes=host,
              warning=f"{what} may take {planned} bytes of host memory, more than the {host} this machine has: "
                      f"lower --capacity-bytes, or --max-frame-pixels / --decode-threads, or the host may run out "
                      f"of memory under load")

    def _default_budget(self) -> int:
        """The reservation of a default session at the slot size (`check_default_session` made sure it sizes)."""
        return self.sizer.reservation(self.cfg.default_cache, slot_size(self.cfg), self.cfg.max_full_frames).total_bytes

    def _reap(self) -> None:
        period = min(1.0, max(0.05, self.cfg.idle_timeout_s / 4)) if self.cfg.idle_timeout_s else 1.0
        while not self._stopped.wait(period):
            self.registry.reap_idle(self.cfg.idle_timeout_s)
            if not self.worker.alive and not self._stopped.is_set():
                log.error("the batching worker died; draining")
                threading.Thread(target=self.drain, daemon=True).start()
                return

    def drain(self, grace_s: float | None = None) -> None:
        """Graceful shutdown: health NOT_SERVING, refuse new sessions (UNAVAILABLE), finish the
        frames already queued, end every session with DRAIN, then stop within the grace period."""
        with self._drain_lock:
            if self._draining:
                return
            self._draining = True
        grace = self.cfg.drain_grace_s if grace_s is None else grace_s
        deadline = time.monotonic() + grace
        active = len(self.registry)
        event("drain_start", sessions=active, grace_s=grace)
        self.health.enter_graceful_shutdown()  # every service NOT_SERVING
        self.admission.start_drain()
        self.registry.drain()
        while len(self.registry) and time.monotonic() < deadline:
            time.sleep(0.02)
        left = self.registry.snapshot()
        for s in left:  # grace expired: end what is left
            from grpc import StatusCode

            s.end(pb.END_REASON_DRAIN, StatusCode.UNAVAILABLE, "drain grace period expired")
        event("drain_end", sessions_forced=len(left))  # before stop's "server_stop": the drain ends first
        self.stop(max(0.5, deadline - time.monotonic()))
        self._finished.set()

    def stop(self, grace_s: float = 0.5) -> None:
        """Stop serving now (in-flight RPCs get `grace_s`), stop the worker and metrics server."""
        if self._stopped.is_set():
            return
        if self.grpc_server is not None:
            self.grpc_server.stop(grace_s).wait(grace_s + 5)
        if self.health_server is not None:
            self.health_server.stop(0).wait(5)
        self._stopped.set()
        self.worker.stop()
        if self._metrics_http is not None:
            self._metrics_http.shutdown()
            self._metrics_http.server_close()
            self._metrics_http = None
        event("server_stop")
        if not self._draining:
            self._finished.set()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the server has stopped (after a drain: until the drain finished)."""
        return self._finished.wait(timeout)

    def close(self) -> None:
        """After `stop`/`drain`: wait for the handler threads and drop the gRPC server object, so that
        no gRPC thread outlives the process's orderly exit."""
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)
            deadline = time.monotonic() + 5.0  # bounded: a stuck handler must not hang the exit
            for t in list(getattr(self._executor, "_threads", ())):
                t.join(max(0.0, deadline - time.monotonic()))
        self.grpc_server = None
        gc.collect()


def serve(cfg: ServerConfig) -> int:
    """Run until SIGTERM/SIGINT, then drain. Returns the exit status.

    The process's torch threads: `--torch-threads`, or with 0 on a CPU device all cores but one
    (`cpu_serving_threads`); an XsvServer made in a library process leaves torch's setting alone."""
    setup_logging(cfg.log_level)
    auto_threads = cfg.torch_threads == 0 and resolve_device(cfg.device).type == "cpu"
    if auto_threads:
        cfg = cfg.with_(torch_threads=cpu_serving_threads())
    server = XsvServer(cfg).start()
    if auto_threads:  # said once the server runs (a setup error stays the one line on stderr)
        event("torch_threads", threads=cfg.torch_threads, reason="cpu device: all cores but one")

    drainer = threading.Thread(target=server.drain, name="xsv-drain", daemon=True)

    def on_signal(signum, _frame):
        event("signal", signal=signal.Signals(signum).name)
        if not drainer.is_alive() and not drainer.ident:
            drainer.start()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    while not server.wait(0.5):
        pass
    # Return only once gRPC's threads are gone: exiting while its C++ threads still run can abort
    # the process ("terminate called without an active exception") after an otherwise clean drain.
    if drainer.ident:
        drainer.join(10)
    server.close()
    return 0
