"""`xstreamvggt stream SOURCE --server HOST:PORT --out DIR`: stream a camera, video, image folder
or .npz through a running server and write the results in standard 3D formats.

SOURCE: a folder of images, a video file, a webcam index (0, 1, ...) or an .npz with `images`
[S, 3, H, W]. DIR receives results.npz, scene.ply, scene.glb, depth/*.png|npy, trajectory.txt
(TUM), colmap/ and summary.json (see docs/client.md).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from ..images import PATCH_SIZE
from . import CLIError
from .options import (HelpFormatter, add_cache_options, add_resize_options, cache_config_from_args,
                      bearer_token, cache_settings_from_args, size_from_args)


def add_connection_args(p: argparse.ArgumentParser) -> None:
    """--server, TLS and token flags (shared with bench-client)."""
    g = p.add_argument_group("connection")
    g.add_argument("--server", default=os.environ.get("XSV_SERVER", "localhost:50051"),
                   help="server address HOST:PORT [env XSV_SERVER]")
    g.add_argument("--tls", action="store_true", help="connect with TLS")
    g.add_argument("--tls-ca", metavar="PEM", help="CA certificate to verify the server (implies --tls)")
    g.add_argument("--tls-cert", metavar="PEM", help="client certificate for mutual TLS (implies --tls)")
    g.add_argument("--tls-key", metavar="PEM", help="client private key for mutual TLS")
    g.add_argument("--tls-server-name", metavar="NAME", help="name to expect in the server certificate")
    g.add_argument("--token", default=os.environ.get("XSV_TOKEN"), help="bearer token [env XSV_TOKEN]")
    g.add_argument("--token-file", metavar="FILE", help="read the bearer token from FILE")
    g.add_argument("--retries", type=int, default=5, help="attempts to open a session (refusals, unavailable)")
    g.add_argument("--timeout", type=float, default=None, help="deadline in seconds for the whole session")
    g.add_argument("--reconnect-attempts", type=int, default=5, metavar="N",
                   help="reconnects to resume the session after its stream breaks (0 = never)")
    g.add_argument("--no-resume", action="store_true",
                   help="do not ask the server to keep the session when the stream breaks (no reconnects)")


def add_session_args(p: argparse.ArgumentParser) -> None:
    """Cache, precision and resize flags (shared with bench-client; the cache and resize flags are
    those of every subcommand, see options.py)."""
    c = p.add_argument_group("session")
    add_cache_options(c, None)  # flags not given: the server's defaults
    c.add_argument("--cache-frames", type=int, default=0,
                   help="frames the session will send (needed by --cache full; default: the source's count)")
    c.add_argument("--precision", choices=("float16", "float32"), default="float32", help="output array precision")
    add_resize_options(c, allow_none=True, default_resize=None,
                       resize_help="how frames become model input: crop, pad or none (default: crop; none for "
                                   f"an .npz of model input whose sides are multiples of {PATCH_SIZE})")
    c.add_argument("--backpressure", choices=("wait", "drop_oldest"), default=None,
                   help="server queue policy (drop_oldest for live cameras)")
    c.add_argument("--wait", action="store_true", help="wait in the server's admission queue when it is full")
    c.add_argument("--admission-timeout", type=float, default=0.0, help="longest admission wait, seconds")
    c.add_argument("--label", default="xstreamvggt-stream", help="client label in the server's logs")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("stream", help="stream a camera/video/folder to a server and write 3D outputs",
                              description=__doc__.split("\n\n")[0],
                              formatter_class=HelpFormatter)
    p.add_argument("source", metavar="SOURCE", help="image folder, video file, webcam index, or .npz")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    add_connection_args(p)
    s = p.add_argument_group("source")
    s.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    s.add_argument("--fps", type=float, default=None, help="send at most this many frames per second (live pacing)")
    add_session_args(p)
    o = p.add_argument_group("outputs")
    o.add_argument("--conf-threshold", type=float, default=1.0,
                   help="keep points/depth with confidence >= this (confidences are >= 1)")
    o.add_argument("--conf-percentile", type=float, default=0.0, help="also drop the lowest P%% of confidences")
    o.add_argument("--voxel-size", type=float, default=None,
                   help="voxel edge for downsampling the cloud, world units (0 = off; default: scene size / 512)")
    o.add_argument("--points-from", choices=("pointmap", "depth"), default="pointmap",
                   help="cloud from the point head, or from depth unprojected with the predicted cameras")
    o.add_argument("--rerun", nargs="?", const="spawn", default=None, metavar="FILE.rrd|URL",
                   help="log to Rerun: a .rrd file, a viewer URL, or (no value) a spawned viewer")
    o.add_argument("--rosbag", metavar="DIR", help="write a rosbag2 (MCAP) folder")
    o.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def make_client(args: argparse.Namespace):
    """An XStreamClient from the connection flags."""
    from xstreamvggt_client import NO_RESUME, ResumePolicy, RetryPolicy
    from xstreamvggt_client.sync_client import XStreamClient

    token = bearer_token(args.token, args.token_file, "--token-file")
    tls = bool(args.tls or args.tls_ca or args.tls_cert)
    for flag in ("tls_ca", "tls_cert", "tls_key"):
        value = getattr(args, flag)
        if value and not Path(value).is_file():
            raise CLIError(f"--{flag.replace('_', '-')} {value}: no such file")
    if args.retries < 1:
        raise CLIError("--retries must be >= 1")
    if args.timeout is not None and args.timeout <= 0:
        raise CLIError(f"--timeout must be > 0 seconds, got {args.timeout:g}")
    if args.reconnect_attempts < 0:
        raise CLIError(f"--reconnect-attempts must be >= 0 (0 = never), got {args.reconnect_attempts}")
    resume = NO_RESUME if args.no_resume or args.reconnect_attempts == 0 else \
        ResumePolicy(max_attempts=args.reconnect_attempts)
    try:
        return XStreamClient(args.server, tls=tls, root_certificates=args.tls_ca, client_certificate=args.tls_cert,
                             client_key=args.tls_key, server_name=args.tls_server_name, token=token,
                             retry=RetryPolicy(max_attempts=args.retries), resume=resume)
    except ValueError as e:
        raise CLIError(str(e)) from None


def session_config(args: argparse.Namespace, source_kind: str, frame_count: int | None, frame_size=None):
    """A SessionConfig from the session flags."""
    from xstreamvggt_client import CacheRequest, SessionConfig

    size = size_from_args(args)
    cache_config_from_args(args)  # the same checks as every subcommand, before anything is sent
    cache = cache_settings_from_args(args)  # only what was given: the server fills in the rest
    resize = args.resize
    if resize is None:
        fits = frame_size is not None and frame_size[0] % PATCH_SIZE == 0 and frame_size[1] % PATCH_SIZE == 0
        resize = "none" if source_kind == "npz" and fits else "crop"
    max_frames = args.cache_frames or (frame_count or 0)
    if args.admission_timeout < 0:
        raise CLIError(f"--admission-timeout must be >= 0 seconds, got {args.admission_timeout:g}")
    if args.cache == "full" and not max_frames:
        raise CLIError("--cache full needs the number of frames: pass --cache-frames or --max-frames")
    return SessionConfig(
        frame_size=frame_size,
        cache=CacheRequest(**cache, max_frames=max_frames if args.cache == "full" or args.cache_frames else 0),
        precision=args.precision,
        resize=resize,
        target_size=size,
        backpressure=args.backpressure,
        wait_for_admission=args.wait,
        admission_timeout_s=args.admission_timeout,
        label=args.label,
    )


def run(args: argparse.Namespace) -> int:
    from xstreamvggt_client import XStreamError
    from xstreamvggt_client.export import ExportOptions
    from xstreamvggt_client.runner import StreamJob, run_stream
    from xstreamvggt_client.sources import SourceError, open_source

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CLIError(f"--out {out} exists and is not a folder")
    if args.rosbag and Path(args.rosbag).exists():
        raise CLIError(f"--rosbag {args.rosbag} exists; rosbag2 writes a new folder")
    if args.fps is not None and args.fps <= 0:
        raise CLIError("--fps must be > 0")
    if args.voxel_size is not None and args.voxel_size < 0:
        raise CLIError("--voxel-size must be >= 0")
    if not 0 <= args.conf_percentile < 100:
        raise CLIError("--conf-percentile must be in [0, 100)")
    try:
        source = open_source(args.source, fps=args.fps, max_frames=args.max_frames)
        frame_size = source.frame_size
    except SourceError as e:
        raise CLIError(str(e)) from None
    config = session_config(args, source.kind, source.num_frames, frame_size)
    client = make_client(args)
    job = StreamJob(
        source=source,
        client=client,
        config=config,
        out_dir=out,
        export=ExportOptions(args.conf_threshold, args.conf_percentile, args.voxel_size, args.points_from),
        fps=args.fps,
        rerun=args.rerun,
        rosbag=Path(args.rosbag) if args.rosbag else None,
        progress=not args.no_progress and sys.stderr.isatty(),
        timeout=args.timeout,
        server=args.server,
    )
    try:
        summary = run_stream(job)
    except XStreamError as e:  # run_stream wrote what arrived before the failure (if anything)
        partial = f" (partial outputs in {out})" if (out / "summary.json").is_file() else ""
        raise CLIError(f"{e}{partial}") from None
    except (SourceError, RuntimeError, ValueError) as e:
        raise CLIError(str(e)) from None
    finally:
        client.close()
    lat = summary["latency_ms"]
    print(f"wrote {out}: {summary['frames']} frames at {summary['fps']} FPS, latency p50 {lat['p50']} ms "
          f"p95 {lat['p95']} ms, {summary['outputs'].get('points', 0)} points, "
          f"peak cache {summary['peak_cache_bytes'] / 2**20:.2f} MiB of {summary['granted_budget_bytes'] / 2**20:.2f} "
          f"MiB granted", file=sys.stderr)
    return 0
