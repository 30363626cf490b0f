"""`xstreamvggt stream SOURCE --server HOST:PORT --out DIR`: the client's `xstreamvggt-client stream`.

One implementation, in `xstreamvggt_client.cli` (torch-free, shipped by the client distribution):
this module registers its parser under the library's command.
"""

from __future__ import annotations

import argparse

from xstreamvggt_client.cli import (  # noqa: F401  (re-exported: bench-client and tests use them)
    add_connection_args,
    add_session_args,
    add_stream_parser,
    make_client,
    run_stream as run,
    session_config,
)


def register(subparsers: argparse._SubParsersAction) -> None:
    add_stream_parser(subparsers)
