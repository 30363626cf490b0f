"""Typed server configuration, validated once when the server starts.

`ServerConfig` is what `xstreamvggt serve` builds from its flags and `XSV_*` environment
variables; the rest of the server reads only this object.
"""

from __future__ import annotations

import ssl
from dataclasses import dataclass, field, replace
from pathlib import Path

from xstreamvggt.cache.config import CacheConfig
from xstreamvggt.compile_cache import check_cache_dir
from xstreamvggt.images import DEFAULT_MAX_FRAME_PIXELS, check_target
from xstreamvggt.weights import ModelSource  # ServerConfig.model (importable from here, as before)

MiB = 1 << 20
GiB = 1 << 30

# Default --max-session-bytes: this fraction of the session capacity (no session takes the whole device).
MAX_SESSION_FRACTION = 0.25
# gRPC handler threads kept for unary calls (GetServerInfo, health, refusals): streams never take them.
UNARY_THREADS = 8
# Longest batch delay accepted: beyond it the delay would be the latency, not a top-up.
MAX_BATCH_DELAY_MS = 1000.0

DTYPES = {"float32": 4, "float16": 2, "bfloat16": 2}  # compute dtype -> bytes per element
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")
# Settings whose flag is not `--` + the name with dashes (and `_s`, seconds, dropped)
_FLAGS = {"default_target_size": "--size"}


def flag_of(name: str) -> str:
    """The `serve` flag that sets the ServerConfig field `name`, for messages (e.g. idle_timeout_s ->
    --idle-timeout)."""
    return _FLAGS.get(name) or "--" + name.removesuffix("_s").replace("_", "-")


@dataclass(frozen=True)
class TLSConfig:
    """Server certificate and key (PEM); with `client_ca`, clients must present a certificate
    signed by it (mutual TLS)."""

    cert: Path
    key: Path
    client_ca: Path | None = None

    def validate(self) -> None:
        """ValueError naming the flag of a missing or unreadable file, a certificate or key that is not
        PEM, or a key that does not belong to the certificate (grpcio would only fail to bind the port)."""
        for flag, p in (("--tls-cert", self.cert), ("--tls-key", self.key), ("--tls-client-ca", self.client_ca)):
            if p is not None and not Path(p).is_file():
                raise ValueError(f"{flag}: TLS file not found: {p}")
        ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        try:
            ctx.load_cert_chain(self.cert, self.key)
        except (ssl.SSLError, OSError) as e:
            raise ValueError(f"--tls-cert {self.cert} / --tls-key {self.key}: not a PEM certificate and the "
                             f"private key that belongs to it ({_ssl_reason(e)})") from None
        if self.client_ca is not None:
            try:
                ctx.load_verify_locations(cafile=str(self.client_ca))
            except (ssl.SSLError, OSError) as e:
                raise ValueError(f"--tls-client-ca {self.client_ca}: not a PEM CA bundle ({_ssl_reason(e)})") from None


def _ssl_reason(e: OSError) -> str:
    """OpenSSL's short reason (e.g. KEY_VALUES_MISMATCH), or the OS error's."""
    return getattr(e, "reason", None) or e.strerror or str(e)


@dataclass(frozen=True)
class ServerConfig:
    """Everything the server needs. Sizes in bytes, times in seconds."""

    model: ModelSource = field(default_factory=ModelSource)
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    dtype: str = "float32"
    host: str = "0.0.0.0"
    port: int = 50051
    metrics_host: str = "0.0.0.0"
    metrics_port: int | None = 9100  # None: no metrics HTTP server
    health_port: int | None = None  # a separate gRPC server for health probes only; None: main port only

    # capacity
    capacity_bytes: int | None = None  # CPU: required limit (default below); CUDA: overrides the measurement
    memory_reserve_bytes: int = 1 * GiB  # CUDA: kept free for the allocator / fragmentation
    max_sessions: int = 16
    target_fps: float = 0.0  # frames/s each session should get; 0 disables the compute limit
    calibrate_frames: int = 8  # frames run at startup to measure throughput (compute limit)
    compile: bool = False  # torch.compile the step (CUDA graphs on CUDA), warmed up at start
    compile_cache_dir: Path | None = None  # torch.compile's artifacts, kept across restarts; None: torch's
    # --compile: the batch sizes compiled at start (others run eagerly); empty: 1 and max_batch_size
    compile_batch_sizes: tuple[int, ...] = ()

    # admission queue
    admission_queue_size: int = 16
    admission_timeout_s: float = 30.0  # default wait when a client asks to wait
    max_admission_timeout_s: float = 300.0
    retry_after_s: float = 1.0  # RetryInfo hint on RESOURCE_EXHAUSTED

    # caps
    max_session_bytes: int | None = None  # largest reservation of one session; None: MAX_SESSION_FRACTION
    max_sessions_per_client: int = 0  # sessions per bearer token (or peer address without auth); 0 = no quota

    # session defaults and limits
    default_cache: CacheConfig = field(default_factory=CacheConfig)
    max_cache_tokens: int = 16384
    allow_full_policy: bool = True  # `full` is accepted only with max_frames <= max_full_frames
    max_full_frames: int = 512
    default_target_size: int = 518
    default_resize_mode: str = "crop"
    max_frame_pixels: int = DEFAULT_MAX_FRAME_PIXELS
    max_pending_frames: int = 4  # per-session frame queue
    decode_threads: int = 0  # frames decoded at once, all sessions (decode.py); 0 = 1 on CPU, 4 on CUDA
    idle_timeout_s: float = 60.0
    open_timeout_s: float = 5.0  # a stream must send its SessionOpen within this (0 = no limit)
    max_unopened_streams: int = 0  # streams not yet opened; more are refused (0 = a quarter of the handler threads)
    drain_grace_s: float = 30.0
    resume_window_s: float = 30.0  # a resumable session whose stream broke is kept this long (0 = no resume)
    resume_replay_frames: int = 8  # results kept per session for a client that resumes without them
    snapshot_store: str | None = None  # file:///dir or redis://...: drains save resumable sessions there

    # batching worker
    batching: bool = True  # cross-session batching of same-size frames
    max_batch_size: int = 8
    # a round that is not full waits up to this long for live sessions with no frame ready (worker docstring)
    max_batch_delay_ms: float = 2.0
    torch_threads: int = 0  # torch intra-op threads; 0: `serve` on a CPU uses all cores but one, else torch's default

    # transport
    max_message_bytes: int = 64 * MiB  # both directions; a 518x518 float32 result is ~6.5 MB
    grpc_threads: int | None = None  # handler pool size; default from max_sessions
    tls: TLSConfig | None = None
    auth_token: str | None = None

    log_level: str = "INFO"

    def validate(self) -> ServerConfig:
        """Check every value once; raise ValueError naming the bad setting."""
        self.model.validate()
        if self.tls:
            self.tls.validate()
        if self.dtype not in DTYPES:
            raise ValueError(f"--dtype must be one of {', '.join(DTYPES)}, got {self.dtype!r}")
        if not (self.device == "auto" or self.device == "cpu" or self.device.startswith("cuda")):
            raise ValueError(f"--device must be auto, cpu, cuda or cuda:N, got {self.device!r}")
        for name in ("port",):
            v = getattr(self, name)
            if not 0 <= v <= 65535:
                raise ValueError(f"--{name} must be a TCP port (0-65535), got {v}")
        if self.metrics_port is not None and not 0 <= self.metrics_port <= 65535:
            raise ValueError(f"--metrics-port must be a TCP port, got {self.metrics_port}")
        if self.health_port is not None and not 0 <= self.health_port <= 65535:
            raise ValueError(f"--health-port must be a TCP port, got {self.health_port}")
        if self.health_port and self.health_port == self.port:
            raise ValueError(f"--health-port {self.health_port} is the gRPC --port; choose another or off")
        if self.max_session_bytes is not None and self.max_session_bytes < 1:
            raise ValueError(f"--max-session-bytes must be >= 1, got {self.max_session_bytes}")
        if self.max_sessions_per_client < 0:
            raise ValueError(f"--max-sessions-per-client must be >= 0 (0 = no quota), got "
                             f"{self.max_sessions_per_client}")
        if self.grpc_threads is not None and self.grpc_threads <= UNARY_THREADS:
            raise ValueError(f"--grpc-threads must be > {UNARY_THREADS} (that many are kept for unary calls), "
                             f"got {self.grpc_threads}")
        positive = ("max_sessions", "max_pending_frames", "max_batch_size", "max_message_bytes",
                    "max_frame_pixels", "max_cache_tokens", "max_full_frames", "default_target_size")
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"{flag_of(name)} must be >= 1, got {getattr(self, name)}")
        non_negative = ("target_fps", "idle_timeout_s", "drain_grace_s", "admission_timeout_s",
                        "retry_after_s", "memory_reserve_bytes", "admission_queue_size", "calibrate_frames",
                        "open_timeout_s", "max_unopened_streams", "decode_threads", "resume_window_s",
                        "resume_replay_frames", "torch_threads")
        for name in non_negative:
            if getattr(self, name) < 0:
                raise ValueError(f"{flag_of(name)} must be >= 0, got {getattr(self, name)}")
        if self.log_level.upper() not in LOG_LEVELS:
            raise ValueError(f"--log-level must be one of {', '.join(LOG_LEVELS)}, got {self.log_level!r}")
        if not 0 <= self.max_batch_delay_ms <= MAX_BATCH_DELAY_MS:
            raise ValueError(f"--max-batch-delay-ms must be in [0, {MAX_BATCH_DELAY_MS:g}], "
                             f"got {self.max_batch_delay_ms}")
        if self.capacity_bytes is not None and self.capacity_bytes < 1:
            raise ValueError(f"--capacity-bytes must be >= 1, got {self.capacity_bytes}")
        check_target(self.default_target_size, name="--size")  # and against the model's img_size at start
        if self.compile and self.compile_cache_dir is not None:  # unused without --compile (images set it)
            try:
                check_cache_dir(self.compile_cache_dir)
            except ValueError as e:
                raise ValueError(f"--compile-cache-dir: {e}") from None
        bad = [n for n in self.compile_batch_sizes if not 1 <= n <= self.largest_batch]
        if bad:
            raise ValueError(f"--compile-batch-sizes must lie in [1, {self.largest_batch}] (the largest batch the "
                             f"worker forms: {'--max-batch-size' if self.batching else '1 without batching'}), got "
                             f"{', '.join(map(str, bad))}")
        if self.default_resize_mode not in ("crop", "pad", "none"):
            raise ValueError(f"--resize must be crop, pad or none, got {self.default_resize_mode!r}")
        if self.default_cache.bounded and self.default_cache.max_tokens > self.max_cache_tokens:
            raise ValueError("the default cache max_tokens exceeds --max-cache-tokens")
        if self.default_cache.policy == "full" and not self.allow_full_policy:
            raise ValueError("the default cache policy is full but --no-allow-full forbids it")
        return self

    @property
    def largest_batch(self) -> int:
        """Most frames the worker puts in one forward pass: --max-batch-size, or 1 without batching."""
        return self.max_batch_size if self.batching else 1

    @property
    def warm_batch_sizes(self) -> tuple[int, ...]:
        """The batch sizes `--compile` compiles at start, ascending: --compile-batch-sizes, else 1 and
        `largest_batch`."""
        sizes = self.compile_batch_sizes or (1, self.largest_batch)
        return tuple(sorted(set(sizes)))

    def with_(self, **changes) -> ServerConfig:
        return replace(self, **changes)

    @property
    def dtype_bytes(self) -> int:
        return DTYPES[self.dtype]

    @property
    def handler_threads(self) -> int:
        """gRPC handler pool: one thread per admitted or queued stream, plus UNARY_THREADS."""
        if self.grpc_threads:
            return self.grpc_threads
        return self.max_sessions + self.admission_queue_size + UNARY_THREADS

    @property
    def stream_slots(self) -> int:
        """Most Stream calls in flight at once (opened or not): the handler pool minus the threads
        kept for unary calls. Beyond it a Stream is refused (reason grpc_concurrency)."""
        return self.handler_threads - UNARY_THREADS

    @property
    def unopened_limit(self) -> int:
        """Streams that may wait for their SessionOpen at once (each holds a handler thread)."""
        return self.max_unopened_streams or max(1, self.handler_threads // 4)
