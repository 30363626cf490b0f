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

__all__ = ["CLIError", "RENAMED_FLAGS", "SUBCOMMANDS", "build_parser", "main"]

# module name in xstreamvggt.cli -> subcommand(s) it provides
SUBCOMMANDS = ("reconstruct", "budget", "serve", "stream", "bench_client", "eval", "ui")
# Flags renamed since the first release, per command: old -> new. The old names are refused with the new
# one named (serve's XSV_* variables too, `serve.config_from_args`), not parsed as aliases.
RENAMED_FLAGS = {
    "serve": {"--cache-policy": "--cache", "--max-tokens": "--cache-tokens", "--target-size": "--size",
              "--resize-mode": "--resize"},
    "reconstruct": {"--resolution": "--size", "--mode": "--resize", "--random-tiny": "--random-model tiny"},
    "eval": {"--image-size": "--size", "--preprocess": "--resize"},
}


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


def renamed_flag(argv: list[str]) -> str | None:
    """The message for the first renamed flag in `argv` (`RENAMED_FLAGS`), or None."""
    renamed = RENAMED_FLAGS.get(argv[0], {}) if argv else {}
    for arg in argv[1:]:
        if arg == "--":
            break
        old = arg.split("=", 1)[0]
        if old in renamed:
            return f"{old} was renamed {renamed[old]}"
    return None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    message = renamed_flag(argv)
    if message:
        print(f"xstreamvggt {argv[0]}: error: {message}", file=sys.stderr)
        return 2
    return run_command(build_parser(), argv, "xstreamvggt")


if __name__ == "__main__":
    sys.exit(main())
