"""`xstreamvggt budget`: the per-session KV-cache memory bound for a model, frame size and cache.

    xstreamvggt budget --preset streamvggt-1b --height 392 --width 518 \
        --cache xstream --cache-tokens 2048 --kv-bits 4 [--json]
    xstreamvggt budget ... --capacity 80GiB   # + how many such sessions fit on an 80 GiB GPU
"""

from __future__ import annotations

import argparse

from ..images import PATCH_SIZE
from . import CLIError
from .options import HelpFormatter, add_cache_options, cache_config_from_args, cache_defaults

CACHE_DEFAULTS = cache_defaults(policy="xstream", max_tokens=2048)  # kv_bits: 4, or 16 with --cache full


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("budget", help="per-session KV-cache memory bound (bytes)",
                              description=__doc__.splitlines()[0], formatter_class=HelpFormatter)
    m = p.add_mutually_exclusive_group()
    m.add_argument("--preset", default=None, help="model preset (streamvggt-1b, tiny); default streamvggt-1b")
    m.add_argument("--model-config", metavar="FILE.json", help="model config file instead of a preset")
    p.add_argument("--height", type=int, default=392, help=f"model input height in pixels (multiple of {PATCH_SIZE})")
    p.add_argument("--width", type=int, default=518, help=f"model input width in pixels (multiple of {PATCH_SIZE})")
    add_cache_options(p.add_argument_group("KV cache (--pool-size does not change the bytes)"), CACHE_DEFAULTS)
    p.add_argument("--dtype-bytes", type=int, default=2, choices=(2, 4),
                   help="bytes per value of the model dtype (2: fp16/bf16, 4: float32)")
    p.add_argument("--max-frames", type=int, default=None,
                   help="bytes after this many frames (required for --cache full)")
    p.add_argument("--capacity", metavar="BYTES", default=None,
                   help="device memory (e.g. 80GiB): also print how many such sessions fit (sessions_fit) next to "
                        "the weights and the batch workspace of a CUDA server (--max-batch-size frames at "
                        "--slot-size), as `xstreamvggt serve` reserves them")
    p.add_argument("--max-batch-size", type=int, default=8, help="with --capacity: the server's --max-batch-size")
    p.add_argument("--slot-size", type=int, default=518,
                   help="with --capacity: the server's default --size (a batch slot holds one frame of size x size)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def _fit(args: argparse.Namespace, model_cfg, cache_cfg) -> dict:
    """sessions_fit on a CUDA server of `--capacity` bytes serving sessions of this configuration
    with this configuration as its default (imports torch and the server's sizing)."""
    from xstreamvggt.model.streamvggt import build_model
    from xstreamvggt.precision import cast_model
    from xstreamvggt_server.config import ServerConfig
    from xstreamvggt_server.sizing import estimate_batch_workspace, session_reservation, sessions_fit

    from .serve import parse_bytes

    try:
        capacity = parse_bytes(args.capacity)
    except argparse.ArgumentTypeError as e:
        raise CLIError(f"--capacity: {e}") from None
    if args.max_batch_size < 1:
        raise CLIError(f"--max-batch-size must be >= 1, got {args.max_batch_size}")
    if args.slot_size < 1 or args.slot_size % model_cfg.patch_size:
        raise CLIError(f"--slot-size must be a positive multiple of {model_cfg.patch_size}, got {args.slot_size}")
    dtype = "float32" if args.dtype_bytes == 4 else "bfloat16"
    server = ServerConfig(dtype=dtype, default_cache=cache_cfg, default_target_size=args.slot_size,
                          max_batch_size=args.max_batch_size, max_full_frames=args.max_frames or 1)
    # shapes only, stored as a server loads them (`--dtype bfloat16`: the aggregator's matmul weights in 16 bits)
    model = cast_model(build_model(model_cfg.with_(track_head=None), meta=True), dtype)
    weights = sum(t.numel() * t.element_size() for t in (*model.parameters(), *model.buffers()))
    workspace = estimate_batch_workspace(model_cfg, server)
    one = session_reservation(model_cfg, cache_cfg, (args.height, args.width), args.dtype_bytes, args.max_frames,
                              host_buffers=False, slot=workspace)
    return {"capacity_bytes": capacity, "weights_bytes": weights, "batch_workspace_bytes": workspace.total_bytes,
            "session_bytes": one.total_bytes, "sessions_fit": sessions_fit(capacity, weights, workspace, one)}


def _human(n: int) -> str:
    for unit, div in (("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if n >= div:
            return f"{n / div:.2f} {unit}"
    return f"{n} B"


def run(args: argparse.Namespace) -> int:
    import json

    from ..cache.budget import cache_budget
    from ..config import ModelConfig

    try:
        if args.model_config:
            model_cfg = ModelConfig.from_json_file(args.model_config)
        else:
            model_cfg = ModelConfig.preset(args.preset or "streamvggt-1b")
    except FileNotFoundError:
        raise CLIError(f"model config not found: {args.model_config}") from None
    except (ValueError, KeyError, TypeError) as e:
        raise CLIError(f"bad model config: {e}") from None
    cache_cfg = cache_config_from_args(args, CACHE_DEFAULTS)
    try:
        tpf = model_cfg.tokens_per_frame(args.height, args.width)
        b = cache_budget(model_cfg, cache_cfg, tpf, dtype_bytes=args.dtype_bytes, max_frames=args.max_frames)
    except ValueError as e:
        flag = next((f for key, f in (("max_frames", "--max-frames"), ("group_size", "--group-size")) if key in str(e)),
                    None)
        raise CLIError(f"{flag}: {e}" if flag else str(e)) from None

    fit = _fit(args, model_cfg, cache_cfg) if args.capacity is not None else {}
    if args.json:
        print(json.dumps({**fit, "total_bytes": b.total_bytes, "parts": b.parts, "tokens_per_frame": tpf,
                          "stored_tokens_per_layer": b.tokens, "cache": cache_cfg.policy,
                          "cache_tokens": cache_cfg.max_tokens, "kv_bits": cache_cfg.kv_bits,
                          "group_size": cache_cfg.group_size, "quantize_camera": cache_cfg.quantize_camera,
                          "dtype_bytes": args.dtype_bytes,
                          "max_frames": args.max_frames}, sort_keys=True))
        return 0
    frames = "any number of frames" if args.max_frames is None else f"{args.max_frames} frames"
    print(f"cache budget per session: {b.total_bytes} bytes ({_human(b.total_bytes)}) for {frames}")
    print(f"  {args.height}x{args.width} input -> {tpf} tokens per frame; policy {cache_cfg.policy}, "
          f"L_max {cache_cfg.max_tokens}, {cache_cfg.kv_bits}-bit, group {cache_cfg.group_size}"
          + (", camera trunk quantized too" if cache_cfg.quantize_camera and cache_cfg.kv_bits < 16 else ""))
    print("  stored tokens per layer: " + ", ".join(f"{k} {v}" for k, v in b.tokens.items()))
    if cache_cfg.policy in ("xstream", "random") and cache_cfg.max_tokens < 2 * tpf:
        print(f"  note: L_max {cache_cfg.max_tokens} < 2 x {tpf}: only the first and the current frame stay")
    width = max(len(k) for k in b.parts) if b.parts else 0
    for k, v in b.parts.items():
        print(f"  {k:<{width}}  {v:>14}  {_human(v)}")
    if fit:
        print(f"on {_human(fit['capacity_bytes'])}: weights {_human(fit['weights_bytes'])}, batch workspace "
              f"{_human(fit['batch_workspace_bytes'])} ({args.max_batch_size} x {args.slot_size}x{args.slot_size}, "
              f"estimated), {_human(fit['session_bytes'])} per session -> sessions_fit {fit['sessions_fit']}")
    return 0
