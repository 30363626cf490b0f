"""`xstreamvggt ui --server HOST:PORT`: a web page (Gradio) that streams photos, a video or webcam
shots through a running server and shows the point cloud, depth, confidence, memory and FPS.
Needs the `ui` extra: pip install 'xstreamvggt[ui]'.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from . import CLIError
from .options import HelpFormatter


def register(subparsers: argparse._SubParsersAction) -> None:
    from xstreamvggt_client.cli import add_connection_args

    p = subparsers.add_parser("ui", help="web page: upload photos/video or use the webcam, see the 3D result",
                              description=__doc__.split("\n\n")[0], formatter_class=HelpFormatter)
    add_connection_args(p)
    w = p.add_argument_group("web page")
    w.add_argument("--host", default=os.environ.get("XSV_UI_HOST", "127.0.0.1"),
                   help="address the page listens on (loopback by default) [env XSV_UI_HOST]")
    w.add_argument("--port", type=int, default=int(os.environ.get("XSV_UI_PORT", "7860")),
                   help="port of the page [env XSV_UI_PORT]")
    w.add_argument("--work-dir", metavar="DIR", default=None,
                   help="where each run's outputs go (default: a new temporary folder)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        import gradio  # noqa: F401
    except ImportError:
        raise CLIError("the web page needs Gradio: pip install 'xstreamvggt[ui]'") from None
    from xstreamvggt_client.cli import make_client
    from xstreamvggt_client.ui import UIBackend, launch

    if not 0 < args.port < 65536:
        raise CLIError(f"--port must be in 1..65535, got {args.port}")
    make_client(args).close()  # the connection flags, checked once before the page starts
    backend = UIBackend(lambda: make_client(args), args.server, Path(args.work_dir) if args.work_dir else None)
    print(f"xstreamvggt ui: http://{args.host}:{args.port} (server {args.server}, runs in {backend.work_dir})",
          file=sys.stderr, flush=True)
    launch(backend, args.host, args.port)
    return 0
