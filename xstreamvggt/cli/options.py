"""The flags several subcommands share: one name, one meaning and one parser for each.

Every subcommand adds its model, cache and resize flags through the `add_*_options` functions
here (the cache, size and token ones are the client's `xstreamvggt_client.cli_options`, re-exported:
the torch-free client distribution ships them) and turns them into typed objects with the matching
`*_from_args` function, so that
`--cache xstream --cache-tokens 2048` means the same `CacheConfig` in `reconstruct`, `serve`,
`stream`, `bench-client`, `eval` and `budget`. Each function takes `add=`, the callable that
creates one flag: by default `group.add_argument`; `serve` passes its adder that also reads
`XSV_*` environment variables. Nothing here imports torch at parse time (`--help` stays fast).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from xstreamvggt_client.cli_options import (  # re-exported (`__all__`): one parser for each flag
    ADD,
    CACHE_FLAGS,
    KV_BITS,
    POLICIES,
    RESIZE_MODES,
    SIZE_HELP,
    ArgparseAdder,
    CLIError,
    HelpFormatter,
    add_cache_options,
    add_resize_options,
    add_size_option,
    bearer_token,
    cache_config_from_args,
    cache_settings_from_args,
    default_kv_bits,
    size_from_args,
)

if TYPE_CHECKING:
    import torch

    from ..cache.config import CacheConfig
    from ..weights import ModelSource

__all__ = [
    "ADD",
    "CACHE_FLAGS",
    "DTYPES",
    "KV_BITS",
    "POLICIES",
    "RESIZE_MODES",
    "SIZE_HELP",
    "ArgparseAdder",
    "CLIError",
    "HelpFormatter",
    "add_cache_options",
    "add_model_options",
    "add_resize_options",
    "add_size_option",
    "bearer_token",
    "cache_config_from_args",
    "cache_defaults",
    "cache_settings_from_args",
    "default_kv_bits",
    "load_model_from_args",
    "model_source_from_args",
    "resolve_device",
    "size_from_args",
]

# The same values as server.config.DTYPES, written out so that building the parser does not
# import the server (tests/test_cli_options.py keeps them equal).
DTYPES = ("float32", "bfloat16", "float16")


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
    add(group, "--seed", type=int, default=None, help="seed of the --random-model weights (default 0)")
    add(group, "--device", default="auto", help="auto (CUDA when available), cpu, cuda or cuda:N")
    add(group, "--dtype", default="float32", choices=DTYPES,
        help="weights and compute dtype of the aggregator (the heads stay float32); half precision is "
             "meant for CUDA but also runs on CPU")


def model_source_from_args(args: argparse.Namespace) -> ModelSource:
    """The validated `ModelSource` of the model flags (CLIError says which flags to change)."""
    from ..weights import ModelSource

    if args.seed is not None and not args.random_model:  # it would be ignored: trained weights have no seed
        raise CLIError("--seed sets the weights of --random-model; it has no effect on --checkpoint or --weights")
    source = ModelSource(checkpoint=args.checkpoint, model_config=args.model_config,
                         weights=Path(args.weights) if args.weights else None,
                         random_preset=args.random_model, seed=0 if args.seed is None else args.seed)
    try:
        return source.validate()
    except ValueError as e:
        raise CLIError(str(e)) from None


def resolve_device(spec: str) -> torch.device:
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

def cache_defaults(**fields) -> CacheConfig:
    """A command's default `CacheConfig(**fields)` for its parser (importing it needs no torch)."""
    from ..cache.config import CacheConfig

    return CacheConfig(**fields)


