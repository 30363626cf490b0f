"""The flags several subcommands share: one name, one meaning and one parser for each.

Every subcommand adds its model, cache and resize flags through the `add_*_options` functions
here and turns them into typed objects with the matching `*_from_args` function, so that
`--cache xstream --cache-tokens 2048` means the same `CacheConfig` in `reconstruct`, `serve`,
`stream`, `bench-client`, `eval` and `budget`. Each function takes `add=`, the callable that
creates one flag: by default `group.add_argument`; `serve` passes its adder that also reads
`XSV_*` environment variables. Nothing here imports torch at parse time (`--help` stays fast).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import asdict, replace
from pathlib import Path
from typing import TYPE_CHECKING

from ..cache.config import KV_BITS, POLICIES  # torch-free
from ..images import PATCH_SIZE
from . import CLIError

if TYPE_CHECKING:
    import torch

    from ..cache.config import CacheConfig
    from ..weights import ModelSource

# The same values as server.config.DTYPES, written out so that building the parser does not
# import the server (tests/test_cli_options.py keeps them equal).
DTYPES = ("float32", "bfloat16", "float16")
RESIZE_MODES = ("crop", "pad", "none")


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Keeps the description's line breaks and appends '(default: X)' unless the help already says
    its default or there is none to show (None, or an off store_true flag)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        help = action.help or ""
        off_flag = isinstance(action, argparse._StoreTrueAction) and action.default is False
        if "default" in help or action.default is None or action.default is argparse.SUPPRESS or off_flag:
            return help
        return super()._get_help_string(action)


class ArgparseAdder:
    """Adds one flag with `group.add_argument`; the interface of serve's env-aware adder."""

    def __call__(self, group, flag: str, *, type=str, default=None, help: str = "", **kw) -> None:
        group.add_argument(flag, type=type, default=default, help=help, **kw)

    def switch(self, group, flag: str, *, default: bool | None, help: str) -> None:
        """A `--flag/--no-flag` pair; `default=None` tells "not given" apart from an explicit no."""
        group.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=help)


ADD = ArgparseAdder()


# ---------------------------------------------------------------- model

def add_model_options(group, add: ArgparseAdder = ADD) -> None:
    """--checkpoint | --model-config + --weights | --random-model, --seed, --device, --dtype."""
    add(group, "--checkpoint", metavar="PATH_OR_HUB_ID",
        help="a .pth/.pt/.safetensors file or a Hugging Face repo id such as lch01/StreamVGGT "
             "(streamvggt-1b unless --model-config names another architecture)")
    add(group, "--model-config", metavar="FILE.json",
        help="model config: a json file (reference config.json format) or a preset name; with --weights")
    add(group, "--weights", metavar="FILE", help="weights file for --model-config")
    add(group, "--random-model", metavar="PRESET",
        help="an UNTRAINED model with random weights of a preset (tiny, streamvggt-1b) or config json: "
             "pipeline, speed and memory checks only")
    add(group, "--seed", type=int, default=0, help="seed of the --random-model weights")
    add(group, "--device", default="auto", help="auto (CUDA when available), cpu, cuda or cuda:N")
    add(group, "--dtype", default="float32", choices=DTYPES,
        help="weights and compute dtype of the aggregator (the heads stay float32); half precision is "
             "meant for CUDA but also runs on CPU")


def model_source_from_args(args: argparse.Namespace) -> "ModelSource":
    """The validated `ModelSource` of the model flags (CLIError says which flags to change)."""
    from ..weights import ModelSource

    source = ModelSource(checkpoint=args.checkpoint, model_config=args.model_config,
                         weights=Path(args.weights) if args.weights else None,
                         random_preset=args.random_model, seed=args.seed)
    try:
        return source.validate()
    except ValueError as e:
        raise CLIError(str(e)) from None


def resolve_device(spec: str) -> "torch.device":
    """--device value -> torch.device ('auto': CUDA when available); CLIError if bad or absent."""
    from ..weights import resolve_device as resolve

    try:
        return resolve(spec)
    except ValueError as e:
        raise CLIError(str(e)) from None


def load_model_from_args(args: argparse.Namespace):
    """The StreamVGGT the model flags name, in eval mode on --device (`model.device`).

    Prints the UNTRAINED warning on stderr for --random-model."""
    from ..weights import UNTRAINED_WARNING

    source = model_source_from_args(args)
    device = resolve_device(args.device)
    import torch

    try:
        model = source.load(device, dtype=args.dtype)
    except (ValueError, OSError) as e:  # WeightsError, unknown preset, unreadable file
        raise CLIError(str(e)) from None
    except torch.OutOfMemoryError:
        raise CLIError(f"not enough memory on {device} for the model {source.name}") from None
    if source.untrained:
        print(UNTRAINED_WARNING, file=sys.stderr)
    return model


# ---------------------------------------------------------------- KV cache

def default_kv_bits(policy: str) -> int:
    """Bits per stored K/V value when --kv-bits is not given: 16 for the full (StreamVGGT) cache,
    4 for the bounded policies (the paper's XStreamVGGT setting)."""
    return 16 if policy == "full" else 4


def cache_defaults(**fields) -> "CacheConfig":
    """A command's default `CacheConfig(**fields)` for its parser (importing it needs no torch)."""
    from ..cache.config import CacheConfig

    return CacheConfig(**fields)


def add_cache_options(group, defaults: "CacheConfig | None", add: ArgparseAdder = ADD) -> None:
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


def cache_config_from_args(args: argparse.Namespace, defaults: "CacheConfig | None" = None) -> "CacheConfig":
    """The validated `CacheConfig` of the cache flags over `defaults` (fields no flag set; the
    library's defaults if None)."""
    from ..cache.config import CacheConfig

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

SIZE_HELP = f"model input width in crop mode, long side in pad mode; pixels, a multiple of {PATCH_SIZE}"


def add_size_option(group, default: int = 518, add: ArgparseAdder = ADD, help: str = SIZE_HELP) -> None:
    """--size N alone (for commands without a resize mode)."""
    add(group, "--size", type=int, default=default, metavar="N", help=help)


def add_resize_options(group, default_size: int = 518, allow_none: bool = False, add: ArgparseAdder = ADD,
                       default_resize: str | None = "crop", resize_help: str = "") -> None:
    """--size N and --resize {crop,pad[,none]} (`none`: frames already are model input)."""
    add_size_option(group, default_size, add)
    modes = RESIZE_MODES if allow_none else RESIZE_MODES[:2]
    add(group, "--resize", default=default_resize, choices=modes,
        help=resize_help or ("how frames become model input: crop (width to --size, centre-crop the height) or "
                             "pad (long side to --size, pad to a square)"
                             + (f"; none: frames are model input already (sides multiples of {PATCH_SIZE})" if allow_none
                                else "")))


def size_from_args(args: argparse.Namespace, flag: str = "--size") -> int:
    """--size, checked: a positive multiple of the patch size."""
    size = args.size
    if size < PATCH_SIZE or size % PATCH_SIZE:
        raise CLIError(f"{flag} must be a positive multiple of {PATCH_SIZE}, got {size}")
    return size


def bearer_token(token: str | None, token_file: str | None, file_flag: str) -> str | None:
    """The bearer token given inline or read from `token_file` (which wins); CLIError naming
    `file_flag` when the file cannot be read."""
    if not token_file:
        return token
    try:
        return Path(token_file).read_text().strip()
    except OSError as e:
        raise CLIError(f"cannot read {file_flag}: {e}") from None
