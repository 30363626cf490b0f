"""`xstreamvggt serve`: run the gRPC streaming service.

Every flag can also be set by an environment variable `XSV_<FLAG>` (upper case, dashes as
underscores, e.g. `--metrics-port` <- `XSV_METRICS_PORT`); a flag on the command line wins.
"""

from __future__ import annotations

import argparse
import difflib
import logging
import os
import re
from collections.abc import Mapping

from xstreamvggt.cli import RENAMED_FLAGS, CLIError
from xstreamvggt.cli.options import (
    ArgparseAdder,
    HelpFormatter,
    add_cache_options,
    add_model_options,
    add_resize_options,
    bearer_token,
    cache_config_from_args,
    cache_defaults,
    model_source_from_args,
    size_from_args,
)
from xstreamvggt.images import DEFAULT_MAX_FRAME_PIXELS

# What a session gets for the cache fields its client leaves unset: the paper's XStreamVGGT setting.
CACHE_DEFAULTS = cache_defaults(policy="xstream", max_tokens=2048, kv_bits=4)

_UNITS = {"": 1, "b": 1, "k": 10**3, "kb": 10**3, "kib": 2**10, "m": 10**6, "mb": 10**6, "mib": 2**20,
          "g": 10**9, "gb": 10**9, "gib": 2**30, "t": 10**12, "tb": 10**12, "tib": 2**40}


def parse_bytes(text: str) -> int:
    """'8GiB', '512M', '1e9', '4096' -> bytes."""
    m = re.fullmatch(r"\s*([0-9.eE+]+)\s*([a-zA-Z]*)\s*", str(text))
    if not m or m.group(2).lower() not in _UNITS:
        raise argparse.ArgumentTypeError(f"not a byte size: {text!r} (e.g. 8GiB, 512MiB, 4096)")
    try:
        return int(float(m.group(1)) * _UNITS[m.group(2).lower()])
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a byte size: {text!r}") from None


def _bool(text: str) -> bool:
    t = str(text).strip().lower()
    if t in ("1", "true", "yes", "on"):
        return True
    if t in ("0", "false", "no", "off", ""):
        return False
    raise argparse.ArgumentTypeError(f"not a boolean: {text!r}")


def _batch_sizes(text: str) -> tuple[int, ...]:
    """'1,4,8' -> (1, 4, 8)."""
    try:
        sizes = tuple(int(part) for part in str(text).split(",") if part.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a list of batch sizes: {text!r} (e.g. 1,4,8)") from None
    if not sizes:
        raise argparse.ArgumentTypeError(f"not a list of batch sizes: {text!r} (e.g. 1,4,8)")
    return sizes


def _port_or_off(text: str) -> int | None:
    if str(text).lower() in ("off", "none", "-1"):
        return None
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port: {text!r} (a number, or off)") from None


def env_name(flag: str) -> str:
    return "XSV_" + flag.lstrip("-").replace("-", "_").upper()


class _Adder(ArgparseAdder):
    """Adds flags whose default comes from XSV_* (parsed with the flag's type)."""

    def __init__(self, parser: argparse.ArgumentParser) -> None:
        self.parser = parser
        self.env_errors: list[str] = []
        self.env_names: set[str] = set()  # every XSV_* variable serve reads

    def __call__(self, group, flag: str, *, type=str, default=None, help: str = "", **kw) -> None:
        env = env_name(flag)
        self.env_names.add(env)
        if env in os.environ:
            try:
                default = type(os.environ[env])
            except argparse.ArgumentTypeError as e:
                self.env_errors.append(f"{env}: {e}")
            except ValueError as e:  # int() / float(): say what was expected, not Python's wording
                kind = {int: "an integer", float: "a number"}.get(type)
                self.env_errors.append(f"{env}={os.environ[env]!r}: not {kind}" if kind else f"{env}: {e}")
        shown = "" if default is None or default == () else f" (default: {default})"
        group.add_argument(flag, type=type, default=default, help=f"{help}{shown} [env {env}]", **kw)

    def switch(self, group, flag: str, *, default: bool | None, help: str) -> None:
        env = env_name(flag)
        self.env_names.add(env)
        if env in os.environ:
            try:
                default = _bool(os.environ[env])
            except argparse.ArgumentTypeError as e:
                self.env_errors.append(f"{env}: {e}")
        group.add_argument(flag, action=argparse.BooleanOptionalAction, default=default,
                           help=f"{help} (default: {default}) [env {env}]")


def register(subparsers) -> None:
    p = subparsers.add_parser("serve", help="run the gRPC streaming reconstruction service",
                              description=__doc__, formatter_class=HelpFormatter)
    add = _Adder(p)
    add_model_options(p.add_argument_group("model (one of: --checkpoint, --model-config + --weights, "
                                           "--random-model PRESET)"), add)

    g = p.add_argument_group("network")
    add(g, "--host", default="0.0.0.0", help="gRPC listen address")
    add(g, "--port", type=int, default=50051, help="gRPC port (0 = any free port)")
    add(g, "--metrics-host", default="0.0.0.0",
        help="Prometheus /metrics listen address (all interfaces so that Prometheus in Docker/k8s reaches it; "
             "127.0.0.1 keeps it local)")
    add(g, "--metrics-port", type=_port_or_off, default=9100, help="/metrics port (0 = any, off = none)")
    add(g, "--health-port", type=_port_or_off, default=None,
        help="also serve grpc.health.v1 alone on this port, with its own threads, for probes that must never "
             "wait behind streams (off = the main port only, where health is served too)")
    add(g, "--max-message-bytes", type=parse_bytes, default=64 << 20,
        help="largest gRPC message in either direction")
    add(g, "--grpc-threads", type=int,
        help="gRPC handler threads (default: max sessions + queue + 8); streams may take all but 8, kept for "
             "unary calls (GetServerInfo, health, refusals)")
    add(g, "--tls-cert", help="server certificate (PEM); enables TLS")
    add(g, "--tls-key", help="server private key (PEM)")
    add(g, "--tls-client-ca", help="CA bundle (PEM) that client certificates must chain to (mutual TLS)")
    add(g, "--auth-token", help="require `authorization: Bearer TOKEN` on every call (health excepted)")
    add(g, "--auth-token-file", help="read the bearer token from this file")

    g = p.add_argument_group("capacity and admission")
    add(g, "--capacity-bytes", type=parse_bytes,
        help="the server's device memory: weights + batch workspace + sessions (CPU: default all that + "
             "2GiB for sessions; CUDA: a cap on the measured memory)")
    add(g, "--memory-reserve-bytes", type=parse_bytes, default=1 << 30,
        help="CUDA memory kept free after loading the weights")
    add(g, "--max-sessions", type=int, default=16, help="most concurrent sessions")
    add(g, "--target-fps", type=float, default=0.0,
        help="frames/s each session should get; limits sessions to measured_fps / target (0 = off)")
    add(g, "--calibrate-frames", type=int, default=8, help="frames timed at startup for --target-fps")
    add.switch(g, "--compile", default=False,
               help="torch.compile the streaming step (CUDA graphs on CUDA), warmed up at start (logged)")
    add(g, "--compile-batch-sizes", type=_batch_sizes, default=(),
        help="with --compile: the batch sizes compiled at start, e.g. 1,4,8 (default: 1 and --max-batch-size); "
             "a batch of another size runs as the fewest compiled ones that add up to it (nothing compiles "
             "inside live frames: a compile would stall them)")
    add(g, "--compile-cache-dir",
        help="with --compile: keep torch.compile's artifacts (generated kernels, traced graphs, Triton binaries) "
             "in this directory, so that a restarted server's warm-up loads them instead of compiling again "
             "(a volume that outlives the container; default: torch's, under the temp directory)")
    add(g, "--admission-queue-size", type=int, default=16, help="sessions that may wait for admission")
    add(g, "--admission-timeout", type=float, default=30.0, help="default admission wait, seconds")
    add(g, "--max-admission-timeout", type=float, default=300.0, help="longest admission wait, seconds")
    add(g, "--retry-after", type=float, default=1.0, help="RetryInfo hint on RESOURCE_EXHAUSTED, seconds")
    add(g, "--max-session-bytes", type=parse_bytes,
        help="largest reservation of one session (default: 25%% of the session capacity)")
    add(g, "--max-sessions-per-client", type=int, default=0,
        help="sessions one bearer token (or peer address without auth) may hold at once (0 = no quota)")

    g = p.add_argument_group("session defaults (for what a client leaves unset) and limits")
    add_cache_options(g, CACHE_DEFAULTS, add)
    add(g, "--max-cache-tokens", type=int, default=16384, help="largest max_tokens a client may ask for")
    add.switch(g, "--allow-full", default=True,
               help="accept the unbounded full policy (always with the client's max_frames)")
    add(g, "--max-full-frames", type=int, default=512, help="largest max_frames for the full policy")
    add_resize_options(g, allow_none=True, add=add)
    add(g, "--max-frame-pixels", type=int, default=DEFAULT_MAX_FRAME_PIXELS,
        help="largest frame, width*height")
    add(g, "--max-pending-frames", type=int, default=4, help="frame queue per session")
    add(g, "--decode-threads", type=int, default=0,
        help="frames decoded at once, all sessions (0 = 1 on CPU, 4 on CUDA); on CPU each reserves "
             "48 B x --max-frame-pixels of the capacity")
    add(g, "--idle-timeout", type=float, default=60.0, help="end a session after this many idle seconds")
    add(g, "--open-timeout", type=float, default=5.0, help="seconds a stream has to send its SessionOpen")
    add(g, "--max-unopened-streams", type=int, default=0,
        help="streams waiting for their SessionOpen at once; more are refused (0 = a quarter of --grpc-threads)")
    add(g, "--drain-grace", type=float, default=30.0, help="seconds SIGTERM waits for sessions to finish")
    add(g, "--resume-window", type=float, default=30.0,
        help="seconds a resumable session whose stream broke waits for its client to resume it (0 = off)")
    add(g, "--resume-replay-frames", type=int, default=8,
        help="results kept per session for a client that resumes without having received them")
    add(g, "--snapshot-store", default=None, metavar="URL",
        help="file:///dir or redis://host:port/db: a drain saves resumable sessions there, any replica "
             "sharing it resumes them")

    g = p.add_argument_group("worker")
    add.switch(g, "--batching", default=True, help="batch same-size frames of different sessions")
    add(g, "--max-batch-size", type=int, default=8, help="most frames per forward pass")
    add(g, "--max-batch-delay-ms", type=float, default=2.0,
        help="a pass that is not full waits up to this long for the frames of other live sessions "
             "(0 = never wait)")
    add(g, "--torch-threads", type=int, default=0,
        help="torch intra-op threads (0 = on a CPU all cores but one, leaving one to gRPC and decoding; "
             "else torch's default)")
    add(g, "--log-level", default="INFO", help="DEBUG, INFO, WARNING, ERROR")
    p.set_defaults(func=run, _env_errors=add.env_errors, _env_names=frozenset(add.env_names))


def config_from_args(args):
    """argparse namespace -> validated ServerConfig (raises CLIError naming the problem)."""
    from pathlib import Path

    from xstreamvggt_server.config import ServerConfig, TLSConfig

    if args._env_errors:
        raise CLIError("bad environment variable: " + "; ".join(args._env_errors))
    for old, new in RENAMED_FLAGS["serve"].items():
        if env_name(old) in os.environ:
            raise CLIError(f"{env_name(old)} was renamed {env_name(new)} (as {old} was renamed {new})")
    token = bearer_token(args.auth_token, args.auth_token_file, "--auth-token-file")
    if bool(args.tls_cert) != bool(args.tls_key):
        raise CLIError("--tls-cert and --tls-key go together")
    if args.tls_client_ca and not args.tls_cert:
        raise CLIError("--tls-client-ca needs --tls-cert and --tls-key")
    tls = TLSConfig(Path(args.tls_cert), Path(args.tls_key),
                    Path(args.tls_client_ca) if args.tls_client_ca else None) if args.tls_cert else None
    model = model_source_from_args(args)
    cache = cache_config_from_args(args, CACHE_DEFAULTS)
    size = size_from_args(args)
    try:
        cfg = ServerConfig(
            model=model,
            device=args.device, dtype=args.dtype, host=args.host, port=args.port,
            metrics_host=args.metrics_host, metrics_port=args.metrics_port, health_port=args.health_port,
            capacity_bytes=args.capacity_bytes, memory_reserve_bytes=args.memory_reserve_bytes,
            max_sessions=args.max_sessions, target_fps=args.target_fps, calibrate_frames=args.calibrate_frames,
            compile=args.compile, compile_batch_sizes=args.compile_batch_sizes,
            compile_cache_dir=Path(args.compile_cache_dir) if args.compile_cache_dir else None,
            admission_queue_size=args.admission_queue_size, admission_timeout_s=args.admission_timeout,
            max_admission_timeout_s=args.max_admission_timeout, retry_after_s=args.retry_after,
            max_session_bytes=args.max_session_bytes, max_sessions_per_client=args.max_sessions_per_client,
            default_cache=cache, max_cache_tokens=args.max_cache_tokens, allow_full_policy=args.allow_full,
            max_full_frames=args.max_full_frames, default_target_size=size,
            default_resize_mode=args.resize, max_frame_pixels=args.max_frame_pixels,
            max_pending_frames=args.max_pending_frames, decode_threads=args.decode_threads,
            idle_timeout_s=args.idle_timeout,
            open_timeout_s=args.open_timeout, max_unopened_streams=args.max_unopened_streams,
            drain_grace_s=args.drain_grace, resume_window_s=args.resume_window,
            resume_replay_frames=args.resume_replay_frames, snapshot_store=args.snapshot_store,
            batching=args.batching, max_batch_size=args.max_batch_size,
            max_batch_delay_ms=args.max_batch_delay_ms, torch_threads=args.torch_threads,
            max_message_bytes=args.max_message_bytes, grpc_threads=args.grpc_threads, tls=tls,
            auth_token=token or None, log_level=args.log_level)
        return cfg.validate()
    except ValueError as e:
        raise CLIError(str(e)) from None


def misspelt_env_names(known: frozenset[str], environ: Mapping[str, str] = os.environ) -> dict[str, str]:
    """XSV_* variables serve does not read that look like one it does (a typo in a manifest would otherwise
    be ignored without a word): {set name: the known name it resembles}. Other tools' XSV_* names (the
    client's XSV_TOKEN, the benchmarks') resemble none closely, so they are left alone."""
    renamed = {env_name(old) for old in RENAMED_FLAGS["serve"]}
    found = {}
    for name in environ:
        if name.startswith("XSV_") and name not in known and name not in renamed:
            close = difflib.get_close_matches(name, known, n=1, cutoff=0.85)
            if close:
                found[name] = close[0]
    return found


def run(args) -> int:
    cfg = config_from_args(args)
    from xstreamvggt_server.logs import event, setup_logging
    from xstreamvggt_server.main import serve

    setup_logging(cfg.log_level)
    for name, known in misspelt_env_names(args._env_names).items():
        event("environment_variable_unknown", level=logging.WARNING, variable=name, did_you_mean=known,
              warning=f"{name} is not a serve setting, and is ignored: did you mean {known}?")

    try:
        return serve(cfg)
    except OSError as e:
        raise CLIError(f"cannot start the server: {e}") from None
    except ValueError as e:  # bad weights, unknown preset, CUDA missing
        raise CLIError(str(e)) from None
