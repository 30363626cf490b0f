"""The client's command-line flags, shared with the `xstreamvggt` command (one parser for each).

`xstreamvggt-client` and `xstreamvggt stream` / `bench-client` are the same code: the library's
`xstreamvggt.cli.options` takes the cache and size flags, `CLIError` and `HelpFormatter` from here,
so that `--cache xstream --cache-tokens 2048` means the same `CacheConfig` in every subcommand.
Each `add_*` function takes `add=`, the callable that creates one flag: by default
`group.add_argument`; `serve` passes its adder that also reads `XSV_*` environment variables.
Torch-free (this module ships in the client distribution).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from dataclasses import asdict, replace
from pathlib import Path

from xstreamvggt_client.cache_config import KV_BITS, POLICIES, CacheConfig
from xstreamvggt_client.images import INPUT_MODES as RESIZE_MODES, MAX_TARGET_SIZE, PATCH_SIZE, check_target

__all__ = ["ADD", "CACHE_FLAGS", "KV_BITS", "POLICIES", "RESIZE_MODES", "SIZE_HELP", "ArgparseAdder", "CLIError",
           "HelpFormatter", "add_cache_options", "add_resize_options", "add_size_option", "bearer_token",
           "cache_config_from_args", "cache_settings_from_args", "default_kv_bits", "output_file", "output_folder",
           "run_command", "size_from_args", "write_output_text"]


class CLIError(Exception):
    """A user-facing error: printed as one line, exit status 2, no traceback."""


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Keeps the description's line breaks and appends '(default: X)' unless the help already says
    its default or there is none to show (None, or an off store_true flag)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        help = action.help or ""
        off_flag = isinstance(action, argparse._StoreTrueAction) and action.default is False
        if "default" in help or action.default is None or action.default is argparse.SUPPRESS or off_flag:
            return help
        return super()._get_help_string(action) or ""


class ArgparseAdder:
    """Adds one flag with `group.add_argument`; the interface of serve's env-aware adder."""

    def __call__(self, group, flag: str, *, type=str, default=None, help: str = "", **kw) -> None:
        group.add_argument(flag, type=type, default=default, help=help, **kw)

    def switch(self, group, flag: str, *, default: bool | None, help: str) -> None:
        """A `--flag/--no-flag` pair; `default=None` tells "not given" apart from an explicit no."""
        group.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=help)


ADD = ArgparseAdder()



# ---------------------------------------------------------------- KV cache

def default_kv_bits(policy: str) -> int:
    """Bits per stored K/V value when --kv-bits is not given: 16 for the full (StreamVGGT) cache,
    4 for the bounded policies (the paper's XStreamVGGT setting)."""
    return 16 if policy == "full" else 4


def add_cache_options(group, defaults: CacheConfig | None, add: ArgparseAdder = ADD) -> None:
    """--cache, --cache-tokens, --pool-size, --kv-bits, --group-size, --[no-]quantize-camera.

    `defaults` are the command's own; None (clients) leaves every flag not given to the server."""
    d = defaults
    server = "" if d else " (default: the server's)"
    add(group, "--cache", default=d.policy if d else None, choices=POLICIES,
        help="cache policy: xstream (the paper's query-guided pruning), sliding or random (baselines), "
             "full (StreamVGGT, grows without bound)" + server)
    add(group, "--cache-tokens", type=int, default=d.max_tokens if d else None, metavar="N",
        help="L_max, tokens kept per global layer (bounded policies)" + server)
    add(group, "--pool-size", type=int, default=d.pool_size if d else None, metavar="G",
        help="patch queries averaged per pooled query (xstream scoring)" + server)
    add(group, "--kv-bits", type=int, default=None, metavar="{" + ",".join(map(str, KV_BITS)) + "}",
        help="bits per stored K/V value, 16 = unquantized (default: " + ("the server's; " if not d else "")
             + "16 with --cache full, 4 with a bounded --cache)")
    add(group, "--group-size", type=int, default=d.group_size if d else None, metavar="G",
        help="quantization group size" + server)
    add.switch(group, "--quantize-camera", default=d.quantize_camera if d else None,
               help="also quantize the camera-trunk caches" + server)


def cache_settings_from_args(args: argparse.Namespace) -> dict:
    """The cache fields the flags set, as `CacheConfig` field names; with --cache and no --kv-bits,
    kv_bits follows `default_kv_bits`."""
    given = {field: getattr(args, flag.removeprefix("--").replace("-", "_")) for field, flag in CACHE_FLAGS.items()}
    out = {k: v for k, v in given.items() if v is not None}
    if "policy" in out and "kv_bits" not in out:
        out["kv_bits"] = default_kv_bits(out["policy"])
    return out


def cache_config_from_args(args: argparse.Namespace, defaults: CacheConfig | None = None) -> CacheConfig:
    """The validated `CacheConfig` of the cache flags over `defaults` (fields no flag set; the
    library's defaults if None)."""
    base = CacheConfig(**asdict(defaults)) if defaults else CacheConfig()
    values = cache_settings_from_args(args)
    values.setdefault("kv_bits", default_kv_bits(values.get("policy", base.policy)))
    try:
        return replace(base, **values)
    except ValueError as e:
        message = str(e)
        field = next((f for f in CACHE_FLAGS if message.startswith(f"{f} ")), None)
        raise CLIError(f"{CACHE_FLAGS[field]}: {message}" if field else message) from None


# CacheConfig field -> the flag that sets it (`add_cache_options` adds them; error messages name both)
CACHE_FLAGS = {"policy": "--cache", "max_tokens": "--cache-tokens", "pool_size": "--pool-size",
               "kv_bits": "--kv-bits", "group_size": "--group-size", "quantize_camera": "--quantize-camera"}


# ---------------------------------------------------------------- model input size

SIZE_HELP = (f"model input width in crop mode, long side in pad mode; pixels, a multiple of {PATCH_SIZE} "
             f"up to {MAX_TARGET_SIZE}")


def add_size_option(group, default: int | None = 518, add: ArgparseAdder = ADD, help: str = SIZE_HELP) -> None:
    """--size N alone (for commands without a resize mode)."""
    add(group, "--size", type=int, default=default, metavar="N", help=help)


def add_resize_options(group, default_size: int | None = 518, allow_none: bool = False, add: ArgparseAdder = ADD,
                       default_resize: str | None = "crop", resize_help: str = "") -> None:
    """--size N and --resize {crop,pad[,none]} (`none`: frames already are model input)."""
    add_size_option(group, default_size, add)
    modes = RESIZE_MODES if allow_none else RESIZE_MODES[:2]
    add(group, "--resize", default=default_resize, choices=modes,
        help=resize_help or ("how frames become model input: crop (width to --size, centre-crop the height) or "
                             "pad (long side to --size, pad to a square)"
                             + (f"; none: frames are model input already (sides multiples of {PATCH_SIZE})"
                                if allow_none else "")))


def size_from_args(args: argparse.Namespace, flag: str = "--size") -> int:
    """--size, checked: a positive multiple of the patch size, at most `images.MAX_TARGET_SIZE`."""
    try:
        check_target(args.size, name=flag)
    except ValueError as e:
        raise CLIError(str(e)) from None
    return args.size


def bearer_token(token: str | None, token_file: str | None, file_flag: str) -> str | None:
    """The bearer token given inline or read from `token_file` (which wins); CLIError naming
    `file_flag` when the file cannot be read or holds no token (an empty file must not mean "no auth":
    a Secret mounted before it was filled looks like that)."""
    if not token_file:
        return token
    try:
        text = Path(token_file).read_text().strip()
    except (OSError, UnicodeDecodeError) as e:
        raise CLIError(f"cannot read {file_flag}: {e}") from None
    if not text:
        raise CLIError(f"{file_flag} {token_file} is empty: it must hold the bearer token")
    return text


# ---------------------------------------------------------------- output paths

def _reason(e: OSError) -> str:
    return e.strerror or str(e)  # strerror: the reason without the path, which the message names already


def output_folder(path: str | Path, flag: str) -> Path:
    """Create the folder `path` (and its parents) and check that a file can be written in it, so a
    long run does not fail at its end; CLIError naming `flag` otherwise."""
    folder = Path(path)
    if folder.exists() and not folder.is_dir():
        raise CLIError(f"{flag} {folder} exists and is not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CLIError(f"{flag} {folder}: cannot create the folder: {_reason(e)}") from None
    try:
        with tempfile.TemporaryFile(dir=folder):  # a read-only file system or no permission shows here
            pass
    except OSError as e:
        raise CLIError(f"{flag} {folder}: cannot write in the folder: {_reason(e)}") from None
    return folder


def output_file(path: str | Path, flag: str) -> Path:
    """Check that the file `path` can be written (its folder exists and takes it), before the work
    that produces it; CLIError naming `flag` otherwise. An existing file is left as it is."""
    file = Path(path)
    if file.is_dir():
        raise CLIError(f"{flag} {file} is a folder")
    if not file.parent.is_dir():
        raise CLIError(f"{flag} {file}: no such folder {file.parent}")
    existed = file.exists()
    try:
        with open(file, "ab"):  # append: probes the permission without truncating what is there
            pass
    except OSError as e:
        raise CLIError(f"{flag} {file}: cannot write there: {_reason(e)}") from None
    if not existed:
        file.unlink(missing_ok=True)
    return file


def write_output_text(path: str | Path, text: str, flag: str) -> None:
    """Write `text` to `path`; CLIError naming `flag` when that fails (a full disk, a removed folder)."""
    try:
        Path(path).write_text(text)
    except OSError as e:
        raise CLIError(f"{flag} {path}: cannot write: {_reason(e)}") from None


def run_command(parser: argparse.ArgumentParser, argv: list[str] | None, prog: str) -> int:
    """Parse `argv` and run the chosen subcommand's `func`: the exit status, with a CLIError as one line
    on stderr (status 2), Ctrl-C as 130 and a closed stdout (`... | head -1`) as 141, never a traceback."""
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except CLIError as e:
        print(f"{prog} {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader left: nothing to report
        _silence_stdout()
        return 141


def _silence_stdout() -> None:
    """Point stdout at /dev/null so that Python's exit flush does not raise a second BrokenPipeError."""
    try:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except (OSError, ValueError):
        pass
