#!/usr/bin/env python3
"""The README's main job: start `xstreamvggt serve`, stream a sample sequence through it with
`xstreamvggt stream`, print what came back, and stop the server with SIGTERM (a graceful drain).

    python scripts/demo.py [--checkpoint PATH_OR_HUB_ID] [--out demo_out]

Without a checkpoint the server runs a tiny *randomly initialised* model: the pipeline is real,
the geometry is not. The sample is `../shared/data/example_building` when it exists, else a short
synthetic sequence rendered here.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
from PIL import Image

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO.parent / "shared" / "data" / "example_building"
UNTRAINED_BANNER = """
  ************************************************************************
  *  DEMO MODEL IS UNTRAINED: a tiny, randomly initialised StreamVGGT.    *
  *  Depth, points and poses below are meaningless. For real geometry:   *
  *      make demo CHECKPOINT=lch01/StreamVGGT                           *
  ************************************************************************
"""


def synthetic_sequence(folder: Path, frames: int = 8, size: tuple[int, int] = (392, 518)) -> Path:
    """Render `frames` PNGs of a textured scene seen by a slowly panning camera."""
    folder.mkdir(parents=True, exist_ok=True)
    h, w = size
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    for i in range(frames):
        x = xx + 6.0 * i
        r = 0.5 + 0.5 * np.sin(x / 23.0) * np.cos(yy / 31.0)
        g = 0.5 + 0.5 * np.sin((x + yy) / 41.0)
        b = np.clip(1.0 - yy / h + 0.2 * np.cos(x / 17.0), 0, 1)
        rgb = (np.stack([r, g, b], -1) * 255).astype(np.uint8)
        Image.fromarray(rgb).save(folder / f"{i:03d}.png")
    return folder


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=os.environ.get("CHECKPOINT") or None,
                        help="checkpoint path or Hugging Face repo id (default: the untrained tiny model)")
    parser.add_argument("--out", type=Path, default=REPO / "demo_out")
    parser.add_argument("--size", type=int, default=224, help="model input width (multiple of 14)")
    args = parser.parse_args(argv)

    from xstreamvggt_server.launcher import ServerProcess, ServerStartError

    model_args = ["--checkpoint", args.checkpoint] if args.checkpoint else ["--random-model", "tiny"]
    if not args.checkpoint:
        print(UNTRAINED_BANNER, file=sys.stderr)
    sample = EXAMPLE if EXAMPLE.is_dir() else synthetic_sequence(args.out / "sample")
    print(f"sample sequence: {sample}")

    from xstreamvggt.cli import main as cli

    try:
        server = ServerProcess.start([*model_args, "--device", "auto", "--metrics-port", "0"],
                                     log_path=args.out / "server.log")
    except ServerStartError as e:
        last = [line for line in str(e).splitlines() if line.strip()][-1]
        print(f"demo: the server did not start: {last}", file=sys.stderr)
        return 2
    with server:
        print(f"server ready on {server.address} (log: {args.out / 'server.log'})")
        rc = cli(["stream", str(sample), "--server", server.address, "--out", str(args.out),
                  "--size", str(args.size), "--progress-every", "2"])
        if rc != 0:
            print(f"stream failed (exit {rc}); server log: {args.out / 'server.log'}", file=sys.stderr)
            return rc
    s = json.loads((args.out / "summary.json").read_text())
    lat = s["latency_ms"]
    print(f"\nstreamed {s['frames']} frames of {s['frame_size'][1]}x{s['frame_size'][0]} px "
          f"(model input {s['input_size'][1]}x{s['input_size'][0]}) at {s['fps']:.1f} fps; "
          f"latency p50 {lat['p50']:.0f} ms, p95 {lat['p95']:.0f} ms")
    print(f"session budget granted {s['granted_budget_bytes'] / 2**20:.1f} MiB "
          f"(cache {s['cache_budget_bytes'] / 2**20:.1f} MiB + workspace), "
          f"peak cache {s['peak_cache_bytes'] / 2**20:.1f} MiB; frames dropped {s['frames_dropped']}")
    from xstreamvggt_client.preview import compose_preview

    preview = compose_preview(args.out, args.out / "preview.png")
    print("\noutputs in", args.out)
    for p in sorted(args.out.iterdir()):
        print("  ", p.name + ("/" if p.is_dir() else ""))
    print(f"\npreview picture (input | depth | point cloud): {preview}")
    if not args.checkpoint:
        print(UNTRAINED_BANNER, file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
