"""`xstreamvggt bench-client`: the client's `xstreamvggt-client bench` (one implementation, in
`xstreamvggt_client.cli`): N concurrent sessions x M frames at a target FPS against a server.
"""

from __future__ import annotations

import argparse

from xstreamvggt_client.cli import add_bench_parser, add_connection_args, add_session_args, run_bench as run  # noqa: F401  # noqa: F401  (tests check the reuse)


def register(subparsers: argparse._SubParsersAction) -> None:
    add_bench_parser(subparsers, "bench-client")
