"""The torch-free XStreamVGGT client: stream frames through a server, load-generate, or ask what it serves.

`xstreamvggt-client stream` streams a camera, video, image folder or .npz and writes the outputs;
`bench` load-generates sessions; `info` prints a server's GetServerInfo. `xstreamvggt stream` and
`xstreamvggt bench-client` are these same parsers and functions (the library's CLI registers them),
so both commands take the same flags and write the same outputs.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from xstreamvggt_client.cli_options import (
    CLIError,
    HelpFormatter,
    add_cache_options,
    add_resize_options,
    bearer_token,
    cache_config_from_args,
    cache_settings_from_args,
    output_file,
    output_folder,
    run_command,
    size_from_args,
    write_output_text,
)
from xstreamvggt_client.images import DEFAULT_MAX_FRAME_PIXELS, PATCH_SIZE

STREAM_DOC = ("Stream a camera, video, image folder or .npz through a running server and write the results\n"
              "in standard 3D formats.\n\n"
              "SOURCE: a folder of images, a video file, a webcam index (0, 1, ...) or an .npz with `images`\n"
              "[S, 3, H, W]. DIR receives results.npz, scene.ply, scene.glb, depth/*.png|npy, trajectory.txt\n"
              "(TUM), colmap/ and summary.json (see docs/client.md).")
BENCH_DOC = ("N concurrent sessions x M frames at a target FPS against a server: prints a markdown table\n"
             "(aggregate throughput, latency percentiles, refusals) and exits 1 unless every session got\n"
             "every frame back exactly once and in order.")
INFO_DOC = "Ask a server what it serves (model, device, capacity, limits, default cache) and print it as JSON."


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
    c.add_argument("--cache-frames", type=int, default=None, metavar="N",
                   help="most frames the session will send: the server refuses frames beyond it, and it sizes a "
                        "full cache's reservation (default: the source's frame count, when known, for --cache full "
                        "or a server whose default is full; 0 = no limit, which a full cache refuses)")
    c.add_argument("--precision", choices=("float16", "float32"), default="float32", help="output array precision")
    add_resize_options(c, default_size=None, allow_none=True, default_resize=None,
                       resize_help="how frames become model input: crop, pad or none (default: the server's "
                                   f"--resize; none for an .npz of model input whose sides are multiples of "
                                   f"{PATCH_SIZE})")
    c.add_argument("--backpressure", choices=("wait", "drop_oldest"), default=None,
                   help="server queue policy (drop_oldest for live cameras)")
    c.add_argument("--wait", action="store_true", help="wait in the server's admission queue when it is full")
    c.add_argument("--admission-timeout", type=float, default=0.0, help="longest admission wait, seconds")
    c.add_argument("--label", default="xstreamvggt-stream", help="client label in the server's logs")


def add_stream_parser(subparsers: argparse._SubParsersAction) -> None:
    """The `stream` subcommand (of `xstreamvggt-client` and of `xstreamvggt`)."""
    p = subparsers.add_parser("stream", help="stream a camera/video/folder to a server and write 3D outputs",
                              description=STREAM_DOC, formatter_class=HelpFormatter)
    p.add_argument("source", metavar="SOURCE", help="image folder, video file, webcam index, or .npz")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="output folder (created; an earlier run's outputs in it are replaced, other files kept)")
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
    o.add_argument("--rosbag", metavar="DIR", help="write a rosbag2 (MCAP) folder (ROS 2 conventions)")
    o.add_argument("--foxglove", nargs="?", const="127.0.0.1:8765", default=None, metavar="HOST:PORT",
                   help="live view in Foxglove: a WebSocket server on HOST:PORT (no value: 127.0.0.1:8765), "
                        "recorded to DIR/foxglove.mcap")
    o.add_argument("--no-progress", action="store_true", help="no progress bar or progress lines")
    o.add_argument("--progress-every", type=float, default=None, metavar="S",
                   help="when stderr is not a terminal, a progress line every S seconds (default: 10)")
    p.set_defaults(func=run_stream)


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

    size = 0 if args.size is None else size_from_args(args)  # 0: the server's --size
    cache_config_from_args(args)  # the same checks as every subcommand, before anything is sent
    cache = cache_settings_from_args(args)  # only what was given: the server fills in the rest
    resize = args.resize
    if resize is None:
        fits = frame_size is not None and frame_size[0] % PATCH_SIZE == 0 and frame_size[1] % PATCH_SIZE == 0
        resize = "none" if source_kind == "npz" and fits else None  # None: the server's --resize
    if args.cache_frames is not None and args.cache_frames < 0:
        raise CLIError(f"--cache-frames must be >= 0 (0 = no limit), got {args.cache_frames}")
    # Not given: the source's count for --cache full; with no --cache, `runner.with_frame_count` adds it
    # once GetServerInfo says the server's default is full (nothing is sent that nothing needs).
    max_frames = args.cache_frames if args.cache_frames is not None else \
        (frame_count or 0) if args.cache == "full" else 0
    if not args.admission_timeout >= 0:
        raise CLIError(f"--admission-timeout must be >= 0 seconds, got {args.admission_timeout:g}")
    if args.cache == "full" and not max_frames:
        if args.cache_frames == 0:
            raise CLIError("--cache full needs a frame count, and --cache-frames 0 means no limit")
        raise CLIError("--cache full needs the number of frames: pass --cache-frames or --max-frames")
    return SessionConfig(
        frame_size=frame_size,
        cache=CacheRequest(**cache, max_frames=max_frames),
        precision=args.precision,
        resize=resize,
        target_size=size,
        backpressure=args.backpressure,
        wait_for_admission=args.wait,
        admission_timeout_s=args.admission_timeout,
        label=args.label,
    )


def run_stream(args: argparse.Namespace) -> int:
    """`stream`: open the source, stream it, write the outputs; one line on stderr."""
    from xstreamvggt_client import XStreamError
    from xstreamvggt_client.export import ExportOptions
    from xstreamvggt_client.runner import PROGRESS_EVERY_S, StreamJob, partial_outputs, run_stream as run_job
    from xstreamvggt_client.sources import SourceError, open_source

    out = Path(args.out)
    if args.rosbag and Path(args.rosbag).exists():
        raise CLIError(f"--rosbag {args.rosbag} exists; rosbag2 writes a new folder")
    if args.max_frames is not None and args.max_frames < 1:
        raise CLIError(f"--max-frames must be >= 1, got {args.max_frames}")
    if args.fps is not None and not args.fps > 0:
        raise CLIError("--fps must be > 0")
    if args.progress_every is not None and not args.progress_every > 0:
        raise CLIError(f"--progress-every must be > 0 seconds, got {args.progress_every:g}")
    if args.foxglove is not None:
        from xstreamvggt_client.sinks.foxglove_sink import parse_address

        try:
            parse_address(args.foxglove)
        except ValueError as e:
            raise CLIError(str(e)) from None
    if args.voxel_size is not None and not args.voxel_size >= 0:
        raise CLIError("--voxel-size must be >= 0")
    if not args.conf_threshold >= 0:  # NaN too; 0 and 1 both keep every point
        raise CLIError(f"--conf-threshold must be >= 0 (confidences are >= 1), got {args.conf_threshold:g}")
    if not 0 <= args.conf_percentile < 100:
        raise CLIError("--conf-percentile must be in [0, 100)")
    try:
        source = open_source(args.source, fps=args.fps, max_frames=args.max_frames)
        frame_size = source.frame_size
    except SourceError as e:
        raise CLIError(str(e)) from None
    config = session_config(args, source.kind, source.num_frames, frame_size)
    output_folder(out, "--out")  # before connecting: a run must not end in an unwritable folder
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
        size_full_cache=args.cache_frames is None,  # --cache-frames 0: no limit, even for a full default
        progress=not args.no_progress and sys.stderr.isatty(),
        progress_lines=None if args.no_progress else (args.progress_every or PROGRESS_EVERY_S),
        timeout=args.timeout,
        server=args.server,
        foxglove=args.foxglove,
    )
    try:
        summary = run_job(job)
    except (XStreamError, SourceError) as e:
        # run_stream wrote what arrived before the failure, if anything did (the folder may hold an older run's)
        partial = f" (partial outputs in {out})" if partial_outputs(e) is not None else ""
        raise CLIError(f"{e}{partial}") from None
    except (RuntimeError, ValueError) as e:
        raise CLIError(str(e)) from None
    except BrokenPipeError:  # a closed stdout/stderr: run_command's to handle
        raise
    except OSError as e:  # writing an output (a full disk, a folder removed under the run)
        raise CLIError(f"cannot write {e.filename or out}: {e.strerror or e}") from None
    finally:
        client.close()
    lat = summary["latency_ms"]
    print(f"wrote {out}: {summary['frames']} frames at {summary['fps']} FPS, latency p50 {lat['p50']} ms "
          f"p95 {lat['p95']} ms, {summary['outputs'].get('points', 0)} points, "
          f"peak cache {summary['peak_cache_bytes'] / 2**20:.2f} MiB of {summary['granted_budget_bytes'] / 2**20:.2f} "
          f"MiB granted", file=sys.stderr)
    return 0


def add_bench_parser(subparsers: argparse._SubParsersAction, name: str = "bench") -> None:
    """The load generator (`xstreamvggt-client bench`, `xstreamvggt bench-client`)."""
    p = subparsers.add_parser(name, help="load-generate concurrent streaming sessions",
                              description=BENCH_DOC, formatter_class=HelpFormatter)
    add_connection_args(p)
    g = p.add_argument_group("load")
    g.add_argument("--sessions", type=int, default=4, help="concurrent sessions (N)")
    g.add_argument("--frames", type=int, default=30, help="frames per session (M)")
    g.add_argument("--fps", type=float, default=None, help="target FPS per session (default: as fast as possible)")
    g.add_argument("--frame-size", default="210x280", metavar="HxW", help="synthetic frame size")
    g.add_argument("--source", default=None, help="use frames from this folder/.npz/video instead of synthetic ones")
    g.add_argument("--stagger", type=float, default=0.0, metavar="S", help="seconds between session starts")
    g.add_argument("--strict", action="store_true", help="also fail if the server dropped any frame")
    g.add_argument("--json", metavar="FILE", help="write the full report as JSON")
    add_session_args(p)
    p.set_defaults(func=run_bench, label="xstreamvggt-bench")


def _bench_frames(args: argparse.Namespace) -> tuple[list, str]:
    from xstreamvggt_client.bench import synthetic_frames
    from xstreamvggt_client.sources import SourceError, open_source

    if args.source:
        try:
            src = open_source(args.source, max_frames=args.frames)
            frames = [f.pixels if f.pixels is not None else f.rgb for f in src]
        except SourceError as e:
            raise CLIError(str(e)) from None
        if len(frames) < args.frames:
            raise CLIError(f"{args.source} has {len(frames)} frames, fewer than --frames {args.frames}")
        return frames, src.kind
    h, w = frame_size_from_arg(args.frame_size)
    if h * w > DEFAULT_MAX_FRAME_PIXELS:  # numpy's MemoryError traceback otherwise, before any server is asked
        raise CLIError(f"--frame-size {args.frame_size}: {h * w:,} pixels, more than a server takes by default "
                       f"(serve --max-frame-pixels {DEFAULT_MAX_FRAME_PIXELS:,}, i.e. 4096x4096)")
    return synthetic_frames(args.frames, h, w), "synthetic"


def frame_size_from_arg(value: str, flag: str = "--frame-size") -> tuple[int, int]:
    """(H, W) from "HxW", both sides positive; CLIError naming `flag` otherwise."""
    try:
        h, w = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise CLIError(f"{flag} must look like 392x518 (HxW), got {value!r}") from None
    if h < 1 or w < 1:
        raise CLIError(f"{flag} needs positive sides, got {value!r}")
    return h, w


def run_bench(args: argparse.Namespace) -> int:
    """`bench`: N sessions x M frames; prints the table; 1 unless every frame came back once, in order."""
    import asyncio

    from xstreamvggt_client import RetryPolicy, XStreamError
    from xstreamvggt_client.aio_client import AsyncXStreamClient
    from xstreamvggt_client.bench import format_report, run_bench_async
    from xstreamvggt_client.runner import with_frame_count

    if args.sessions < 1 or args.frames < 1:
        raise CLIError("--sessions and --frames must be >= 1")
    if args.fps is not None and not args.fps > 0:
        raise CLIError("--fps must be > 0")
    if not args.stagger >= 0:
        raise CLIError(f"--stagger must be >= 0 seconds, got {args.stagger:g}")
    if args.json:
        output_file(args.json, "--json")  # before the load test, not after it
    frames, kind = _bench_frames(args)
    size = tuple(frames[0].shape[:2])
    config = session_config(args, kind, args.frames, size)
    sync = make_client(args)  # validates the connection flags the same way as `stream`
    settings = sync.settings
    try:
        if args.cache_frames is None:  # a server whose default cache is full needs the count
            config = with_frame_count(sync, config, args.frames)
    except XStreamError as e:
        raise CLIError(str(e)) from None
    finally:
        sync.close()

    async def main() -> dict:
        client = AsyncXStreamClient(
            settings.target, tls=settings.tls, root_certificates=settings.root_certificates,
            client_certificate=settings.client_certificate, client_key=settings.client_key,
            server_name=settings.server_name, token=settings.token, retry=RetryPolicy(max_attempts=args.retries))
        try:
            return await run_bench_async(client, sessions=args.sessions, frames=frames, fps=args.fps, config=config,
                                         timeout=args.timeout, stagger_s=args.stagger, strict=args.strict)
        finally:
            await client.close()

    report = asyncio.run(main())
    report["server"] = args.server
    print(format_report(report))
    if args.json:
        write_output_text(args.json, json.dumps(report, indent=2) + "\n", "--json")
    if not report["all_frames_once_in_order"]:
        failed = [e for e in report["errors"] if e]
        why = (f"{len(failed)} of {args.sessions} session(s) failed (first: {failed[0]})" if failed
               else "some frames did not come back exactly once and in order (dropped or out of order)")
        print(f"{args.command}: {why}", file=sys.stderr)
        return 1
    return 0


def add_info_parser(subparsers: argparse._SubParsersAction) -> None:
    """`info`: the server's GetServerInfo as JSON (with --frame-size, what such a session would reserve)."""
    p = subparsers.add_parser("info", help="print what a server serves (GetServerInfo) as JSON",
                              description=INFO_DOC, formatter_class=HelpFormatter)
    add_connection_args(p)
    p.add_argument("--frame-size", default=None, metavar="HxW",
                   help="also ask what a session of frames this size would reserve")
    p.set_defaults(func=run_info)


def run_info(args: argparse.Namespace) -> int:
    from google.protobuf.json_format import MessageToDict

    from xstreamvggt_client import SessionConfig, XStreamError

    config = None
    if args.frame_size:
        config = SessionConfig(frame_size=frame_size_from_arg(args.frame_size))
    client = make_client(args)
    try:
        info = client.server_info(config, timeout=args.timeout or 10.0)
    except XStreamError as e:
        raise CLIError(str(e)) from None
    finally:
        client.close()
    print(json.dumps(_numbers_as_numbers(info, MessageToDict(info, preserving_proto_field_name=True)), indent=2))
    return 0


# FieldDescriptor.TYPE_INT64, TYPE_UINT64, TYPE_FIXED64, TYPE_SFIXED64, TYPE_SINT64
_INT64_TYPES = {3, 4, 6, 16, 18}


def _numbers_as_numbers(msg, doc: dict) -> dict:
    """`doc` (MessageToDict of `msg`) with 64-bit integers as JSON numbers: proto3's JSON mapping writes them
    as strings ("capacity_bytes": "2147483648"), which a shell user's jq would compare as text."""
    for field in msg.DESCRIPTOR.fields:
        name = field.name
        if name not in doc:
            continue
        repeated = field.is_repeated
        if field.type in _INT64_TYPES:
            doc[name] = [int(v) for v in doc[name]] if repeated else int(doc[name])
        elif field.type == field.TYPE_MESSAGE and not field.message_type.GetOptions().map_entry:
            values = getattr(msg, name)
            doc[name] = ([_numbers_as_numbers(m, d) for m, d in zip(values, doc[name], strict=True)] if repeated
                         else _numbers_as_numbers(values, doc[name]))
    return doc


def build_parser() -> argparse.ArgumentParser:
    from xstreamvggt_client import __version__

    parser = argparse.ArgumentParser(prog="xstreamvggt-client", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"xstreamvggt-client {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    add_stream_parser(sub)
    add_bench_parser(sub)
    add_info_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """The `xstreamvggt-client` command: a CLIError is one line on stderr and exit status 2."""
    parser = build_parser()
    return run_command(parser, argv, parser.prog)


if __name__ == "__main__":
    sys.exit(main())
