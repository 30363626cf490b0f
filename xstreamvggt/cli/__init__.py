"""`xstreamvggt` command line: a thin dispatcher over one module per subcommand.

Each module in `SUBCOMMANDS` defines `register(subparsers)` (adds its parser and
sets `func`) and keeps its heavy imports inside the function it runs, so that
`xstreamvggt --help` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from xstreamvggt_client.cli_options import CLIError, run_command  # one class: client code raises it too

__all__ = ["CLIError", "SUBCOMMANDS", "build_parser", "main"]

# module name in xstreamvggt.cli -> subcommand(s) it provides
SUBCOMMANDS = ("reconstruct", "budget", "serve", "stream", "bench_client", "eval", "ui")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="xstreamvggt", description=__doc__.splitlines()[0])
    from xstreamvggt import __version__

    parser.add_argument("--version", action="version", version=f"xstreamvggt {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMANDS:
        try:
            module = importlib.import_module(f"xstreamvggt.cli.{name}")
        except ModuleNotFoundError as e:
            if e.name == f"xstreamvggt.cli.{name}":
                continue  # subcommand not part of this build
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    return run_command(build_parser(), argv, "xstreamvggt")


if __name__ == "__main__":
    sys.exit(main())
