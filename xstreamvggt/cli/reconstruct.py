"""`xstreamvggt reconstruct INPUT --out OUT.npz`: one streaming session over a recorded sequence.

INPUT is a folder of images, a video file, or an `.npz` with `images [S, 3, H, W]` in [0, 1].
OUT.npz holds per-frame arrays, frame axis first: depth [S,H,W,1], depth_conf [S,H,W],
world_points [S,H,W,3], world_points_conf [S,H,W], pose_enc [S,9], cache_len_global [S,L],
cache_len_camera [S,T], extrinsic [S,3,4], intrinsic [S,3,3], cache_bytes [S], images [S,3,H,W].
With `--export DIR`, DIR also gets the formats of `xstreamvggt stream` (scene.ply/.glb, depth/,
depth_vis/, trajectory.txt, colmap/, summary.json; see docs/client.md).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

from . import CLIError
from .options import (
    HelpFormatter,
    add_cache_options,
    add_model_options,
    add_resize_options,
    cache_config_from_args,
    cache_defaults,
    load_model_from_args,
    size_from_args,
)

if TYPE_CHECKING:
    from ..io import Frame

# StreamVGGT as published (keeps the reference parity command's outputs): every token, 16-bit.
CACHE_DEFAULTS = cache_defaults(policy="full", kv_bits=16)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("reconstruct", help="run one streaming session over a recorded sequence",
                              description=__doc__.split("\n\n")[0], formatter_class=HelpFormatter)
    p.add_argument("input", metavar="INPUT", help="folder of images, video file, or .npz with 'images' [S,3,H,W]")
    p.add_argument("--out", required=True, metavar="OUT.npz", help="output file")
    p.add_argument("--export", metavar="DIR", default=None,
                   help="also write the formats of `stream --out` (PLY, GLB, depth PNGs, TUM, COLMAP) into DIR")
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
    _check_writable_file(out, "--out", "out.npz")
    if args.max_frames is not None and args.max_frames < 1:
        raise CLIError(f"--max-frames must be >= 1, got {args.max_frames}")
    save_session = Path(args.save_session) if args.save_session else None
    if save_session is not None:
        _check_writable_file(save_session, "--save-session", "session.xsv")
    export_dir = Path(args.export) if args.export else None
    if export_dir is not None and export_dir.exists() and not export_dir.is_dir():
        raise CLIError(f"--export {export_dir} exists and is not a folder")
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
    names: list[str] = []
    frames: Iterable[Frame] = iter(sequence)
    lines = None
    if sys.stderr.isatty():
        from tqdm import tqdm

        frames = tqdm(frames, total=sequence.num_frames, unit="frame", desc="reconstruct")
    else:  # logs and CI: a line every 10 s (the stream command's progress lines)
        from xstreamvggt_client.runner import ProgressLines

        lines = ProgressLines(sequence.num_frames, label="reconstruct")
    start = time.perf_counter()
    snapshot: bytes | None = None
    try:
        for frame in frames:
            t_step = time.perf_counter()
            r = session.step(frame.image)
            if lines is not None:
                lines.update(time.perf_counter() - t_step, r.cache_bytes, force=not arrays["depth"])
            arrays["depth"].append(r.depth[..., None])
            for k in ("depth_conf", "world_points", "world_points_conf", "pose_enc", "extrinsic", "intrinsic"):
                arrays[k].append(getattr(r, k))
            arrays["cache_len_global"].append(r.cache_len_global)
            arrays["cache_len_camera"].append(r.cache_len_camera)
            arrays["cache_bytes"].append(r.cache_bytes)
            arrays["images"].append(frame.image.numpy())
            names.append(frame.name)
        # taken now, while the session is open; written after OUT.npz, so a failure there loses no frames
        if save_session is not None and arrays["depth"]:
            snapshot = session.snapshot()
    except (InputError, ValueError) as e:
        raise CLIError(str(e)) from None
    except torch.OutOfMemoryError:
        done = len(arrays["depth"])
        raise CLIError(f"out of memory on {device} at frame {done}: try a bounded --cache (e.g. --cache xstream), "
                       f"a smaller --size or --max-frames {max(done, 1)}") from None
    finally:
        session.close()
    if lines is not None:
        lines.close()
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
            np.savez(f, **result)  # type: ignore[arg-type]  # numpy's stub types **kwds as allow_pickle
        os.replace(tmp, out)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise CLIError(f"cannot write {out}: {e.strerror or e}") from None
    if snapshot is not None:
        assert save_session is not None  # the snapshot is taken only for --save-session
        _save_session(snapshot, save_session, written=out)
    if export_dir is not None:
        _export(export_dir, result, names, args)
    h, w = result["depth"].shape[1:3]
    print(f"wrote {out}: {n} frames of {h}x{w}, {1000 * elapsed / n:.0f} ms/frame on {device}, "
          f"final cache {result['cache_bytes'][-1] / 2**20:.1f} MiB ({cache_cfg.policy}, {cache_cfg.kv_bits}-bit)",
          file=sys.stderr)
    return 0


def _export(out_dir: Path, result: dict, names: list[str], args: argparse.Namespace) -> None:
    """Write the stream command's formats (client/export.py) for the in-process result."""
    import json

    import numpy as np

    from xstreamvggt_client.export import ExportOptions, write_outputs

    # No clock offline: a frame's timestamp (TUM, summary) is its index, in seconds.
    arrays = dict(result, timestamp=np.arange(len(result["depth"]), dtype=np.float64))
    try:
        written = write_outputs(out_dir, arrays, names, ExportOptions())
        summary = {"source": str(args.input), "frames": len(names), "outputs": written,
                   "peak_cache_bytes": int(result["cache_bytes"].max())}
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    except OSError as e:
        raise CLIError(f"--export {out_dir}: cannot write: {e.strerror or e}") from None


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


def _check_writable_file(path: Path, flag: str, example: str) -> None:
    """Refuse, before any frame runs, a file `flag` could not write at the end."""
    if path.is_dir():
        raise CLIError(f"{flag} {path} is a folder; give a file name such as {path / example}")
    if not path.parent.is_dir():
        raise CLIError(f"{flag} {path}: the output folder {path.parent} does not exist (or is not a folder)")
    if not os.access(path.parent, os.W_OK):
        raise CLIError(f"{flag} {path}: cannot write to the output folder {path.parent}")


def _save_session(snapshot: bytes, path: Path, written: Path) -> None:
    """Write the session's snapshot to `path` (`--save-session`), atomically."""
    tmp = path.with_name(path.name + ".partial")
    try:
        tmp.write_bytes(snapshot)
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise CLIError(f"--save-session {path}: {e.strerror or e} (the reconstruction itself was written to "
                       f"{written})") from None
