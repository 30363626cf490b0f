"""`xstreamvggt reconstruct INPUT --out OUT.npz`: one streaming session over a recorded sequence.

INPUT is a folder of images, a video file, or an `.npz` with `images [S, 3, H, W]` in [0, 1].
OUT.npz holds per-frame arrays, frame axis first: depth [S,H,W,1], depth_conf [S,H,W],
world_points [S,H,W,3], world_points_conf [S,H,W], pose_enc [S,9], cache_len_global [S,L],
cache_len_camera [S,T], extrinsic [S,3,4], intrinsic [S,3,3], cache_bytes [S], images [S,3,H,W].
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from . import CLIError
from .options import (HelpFormatter, add_cache_options, add_model_options, add_resize_options, cache_defaults,
                      cache_config_from_args, load_model_from_args, size_from_args)

# StreamVGGT as published (keeps the reference parity command's outputs): every token, 16-bit.
CACHE_DEFAULTS = cache_defaults(policy="full", kv_bits=16)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("reconstruct", help="run one streaming session over a recorded sequence",
                              description=__doc__.split("\n\n")[0], formatter_class=HelpFormatter)
    p.add_argument("input", metavar="INPUT", help="folder of images, video file, or .npz with 'images' [S,3,H,W]")
    p.add_argument("--out", required=True, metavar="OUT.npz", help="output file")
    add_model_options(p.add_argument_group("model (one of: --checkpoint, --model-config + --weights, "
                                           "--random-model PRESET)"))
    i = p.add_argument_group("input")
    i.add_argument("--max-frames", type=int, default=None, help="use at most this many frames")
    add_resize_options(i)
    add_cache_options(p.add_argument_group("KV cache"), CACHE_DEFAULTS)
    p.add_argument("--compile", action="store_true", help="torch.compile the streaming step (the first frames compile)")
    s = p.add_argument_group("session snapshots")
    s.add_argument("--save-session", metavar="FILE", help="after the last frame, write the session's state to FILE")
    s.add_argument("--resume-session", metavar="FILE",
                   help="continue the session saved in FILE (its cache settings apply; INPUT's frames follow "
                        "its frames)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from ..io import InputError, open_sequence
    from ..session import StreamingSession

    out = Path(args.out)
    if out.is_dir():
        raise CLIError(f"--out {out} is a folder; give a file name such as {out / 'out.npz'}")
    if not out.parent.is_dir():
        raise CLIError(f"output folder does not exist (or is not a folder): {out.parent}")
    if not os.access(out.parent, os.W_OK):
        raise CLIError(f"cannot write to the output folder {out.parent}")
    if args.max_frames is not None and args.max_frames < 1:
        raise CLIError(f"--max-frames must be >= 1, got {args.max_frames}")
    cache_cfg = cache_config_from_args(args, CACHE_DEFAULTS)
    try:
        sequence = open_sequence(args.input, target=size_from_args(args), mode=args.resize,
                                 max_frames=args.max_frames)
    except (InputError, ValueError) as e:
        raise CLIError(str(e)) from None
    model = load_model_from_args(args)
    device = model.device

    try:
        if args.resume_session:
            session = _resumed_session(model, args.resume_session, device)
            cache_cfg = session.cache_config
        else:
            session = StreamingSession(model, cache_cfg, device=device, dtype=args.dtype, compile=args.compile)
    except (ValueError, NotImplementedError) as e:
        raise CLIError(f"cannot open a session: {e}") from None

    keys = ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc", "cache_len_global",
            "cache_len_camera", "extrinsic", "intrinsic", "cache_bytes", "images")
    arrays: dict[str, list] = {k: [] for k in keys}
    frames = iter(sequence)
    if sys.stderr.isatty():
        from tqdm import tqdm

        frames = tqdm(frames, total=sequence.num_frames, unit="frame", desc="reconstruct")
    start = time.perf_counter()
    try:
        for frame in frames:
            r = session.step(frame.image)
            arrays["depth"].append(r.depth[..., None])
            for k in ("depth_conf", "world_points", "world_points_conf", "pose_enc", "extrinsic", "intrinsic"):
                arrays[k].append(getattr(r, k))
            arrays["cache_len_global"].append(r.cache_len_global)
            arrays["cache_len_camera"].append(r.cache_len_camera)
            arrays["cache_bytes"].append(r.cache_bytes)
            arrays["images"].append(frame.image.numpy())
        if args.save_session and arrays["depth"]:
            _save_session(session, Path(args.save_session))
    except (InputError, ValueError) as e:
        raise CLIError(str(e)) from None
    except torch.OutOfMemoryError:
        done = len(arrays["depth"])
        raise CLIError(f"out of memory on {device} at frame {done}: try a bounded --cache (e.g. --cache xstream), "
                       f"a smaller --size or --max-frames {max(done, 1)}") from None
    finally:
        session.close()
    elapsed = time.perf_counter() - start
    n = len(arrays["depth"])
    if n == 0:
        raise CLIError(f"{args.input}: no frames")

    result = {k: np.stack([np.asarray(v) for v in arrays[k]]) for k in keys}
    for k in ("cache_len_global", "cache_len_camera", "cache_bytes"):
        result[k] = result[k].astype(np.int64)
    tmp = out.with_name(out.name + ".partial")
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **result)
        os.replace(tmp, out)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise CLIError(f"cannot write {out}: {e.strerror or e}") from None
    h, w = result["depth"].shape[1:3]
    print(f"wrote {out}: {n} frames of {h}x{w}, {1000 * elapsed / n:.0f} ms/frame on {device}, "
          f"final cache {result['cache_bytes'][-1] / 2**20:.1f} MiB ({cache_cfg.policy}, {cache_cfg.kv_bits}-bit)",
          file=sys.stderr)
    return 0


def _resumed_session(model, path: str, device):
    """The session saved in `path` (`--resume-session`), on `model`."""
    from ..session import StreamingSession
    from ..snapshot import SnapshotError

    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise CLIError(f"--resume-session {path}: {e.strerror or e}") from None
    try:
        return StreamingSession.restore(model, data, device=device)
    except SnapshotError as e:
        raise CLIError(f"--resume-session {path}: {e}") from None


def _save_session(session, path: Path) -> None:
    """Write the session's snapshot to `path` (`--save-session`), atomically."""
    tmp = path.with_name(path.name + ".partial")
    try:
        tmp.write_bytes(session.snapshot())
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise CLIError(f"--save-session {path}: {e.strerror or e}") from None
