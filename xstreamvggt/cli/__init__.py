"""`xstreamvggt` command line: a thin dispatcher over one module per subcommand.

Each module in `SUBCOMMANDS` defines `register(subparsers)` (adds its parser and
sets `func`) and keeps its heavy imports inside the function it runs, so that
`xstreamvggt --help` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from xstreamvggt_client.cli_options import CLIError  # one class: client code raises it too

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
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except CLIError as e:
        print(f"xstreamvggt {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `xstreamvggt budget | head -1`: the reader left, nothing to report
        _silence_stdout()
        return 141


def _silence_stdout() -> None:
    """Point stdout at /dev/null so that Python's exit flush does not raise a second BrokenPipeError."""
    import os

    try:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except (OSError, ValueError):
        pass


if __name__ == "__main__":
    sys.exit(main())
