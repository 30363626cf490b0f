"""Checkpoint loading: `.pth/.pt` (never executing code), `.safetensors`, Hugging Face repo ids.

Loading is strict: the checkpoint must hold exactly the model's keys with the model's shapes.
The one tolerated difference is a checkpoint with `track_head.*` weights for a model built
without the track head (the default: streaming never runs it): those tensors are skipped and
reported (`model.unused_checkpoint_keys`, and a logged line with their parameter count).
"""

from __future__ import annotations

import logging
import os
import pickle
import re
import socket
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import torch
from torch import Tensor

from .config import ModelConfig
from .io import first_line
from .torch_support import check_torch

log = logging.getLogger(__name__)

# Hub repos whose checkpoint file name we know; other repo ids need "owner/name:file".
KNOWN_HUB_FILES = {"lch01/StreamVGGT": "checkpoints.pth", "facebook/VGGT-1B": "model.pt"}
DEFAULT_HUB_FILE = "checkpoints.pth"
_REPO_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+(:[\w./-]+)?$")
_WRAPPER_KEYS = ("model", "state_dict", "model_state_dict")
OPTIONAL_PREFIXES = ("track_head.",)


class WeightsError(ValueError):
    """A checkpoint that cannot be read or does not fit the model (message says why)."""


# ---------------------------------------------------------------- reading files

def load_state_dict(path: str | os.PathLike) -> dict[str, Tensor]:
    """Read a checkpoint file into a flat ``{key: tensor}`` (CPU).

    ``.pth``/``.pt``/``.bin`` go through ``torch.load(weights_only=True)``: a pickle that would
    build anything but tensors and plain containers is refused without running it.
    Wrappers ``{"model": sd}`` / ``{"state_dict": sd}`` and a ``module.`` prefix are undone.
    """
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"checkpoint file not found: {path}")
    if path.suffix == ".safetensors":
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        try:
            raw: Any = load_file(str(path), device="cpu")
        except (SafetensorError, OSError, ValueError) as e:
            raise WeightsError(f"cannot read safetensors file {path}: {e}") from None
    else:
        try:
            with warnings.catch_warnings():
                # torch's own remark on a pickle protocol other than 2 (printed before our refusal or result)
                warnings.filterwarnings("ignore", message=r"Detected pickle protocol", category=UserWarning)
                raw = torch.load(str(path), map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as e:
            lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
            detail = next((ln for ln in lines if "Unsupported" in ln or "GLOBAL" in ln), lines[0] if lines else "")
            detail = detail.split(" Please")[0].rstrip(".")
            raise WeightsError(
                f"refusing to load {path}: it is not a plain tensor checkpoint (unpickling it would run code or "
                f"build arbitrary objects; only weights_only pickles are accepted: {detail}). If it is a training "
                f"checkpoint you trust, re-save just its state_dict (or as .safetensors) on a trusted machine"
            ) from None
        except EOFError:
            raise WeightsError(f"cannot read checkpoint {path}: the file is empty or truncated") from None
        except (RuntimeError, OSError, ValueError) as e:
            raise WeightsError(f"cannot read checkpoint {path}: {first_line(e)}") from None
        except Exception as e:  # torch's legacy reader fails on junk with KeyError, IndexError, ...
            raise WeightsError(f"cannot read checkpoint {path}: not a PyTorch checkpoint (the file is corrupt "
                               f"or of another kind; {type(e).__name__}: {first_line(e)})") from None
    return _unwrap(raw, path)


def _unwrap(raw: Any, path: Path) -> dict[str, Tensor]:
    sd = raw
    for _ in range(2):  # e.g. {"model": {"state_dict": ...}} is not expected, but one level more is cheap
        if isinstance(sd, Mapping):
            inner = next((sd[k] for k in _WRAPPER_KEYS if k in sd and isinstance(sd[k], Mapping)), None)
            if inner is not None and not any(isinstance(v, Tensor) for v in sd.values()):
                sd = inner
    if not isinstance(sd, Mapping) or not sd:
        raise WeightsError(f"{path} holds no state_dict (got {type(sd).__name__})")
    bad = [k for k, v in sd.items() if not isinstance(v, Tensor)]
    if bad:
        raise WeightsError(f"{path}: entry {bad[0]!r} is not a tensor ({type(sd[bad[0]]).__name__})")
    keys = list(sd)
    if all(k.startswith("module.") for k in keys):
        sd = {k[len("module."):]: v for k, v in sd.items()}
    return dict(sd)


# ---------------------------------------------------------------- the hub

def is_hub_id(spec: str) -> bool:
    """True for ``owner/name`` or ``owner/name:file`` that is not an existing local path."""
    if Path(spec).exists() or not _REPO_ID.match(spec):
        return False
    return ":" in spec or not spec.endswith((".pth", ".pt", ".bin", ".safetensors"))


def download_from_hub(spec: str) -> Path:
    """Fetch ``owner/name[:file]`` into the standard Hugging Face cache; return the local file."""
    repo_id, _, filename = spec.partition(":")
    filename = filename or KNOWN_HUB_FILES.get(repo_id, DEFAULT_HUB_FILE)
    from huggingface_hub import constants as hf_constants, hf_hub_download
    from huggingface_hub.errors import (
        EntryNotFoundError,
        HfHubHTTPError,
        LocalEntryNotFoundError,
        RepositoryNotFoundError,
    )

    url = f"https://huggingface.co/{repo_id}/resolve/main/{filename}"
    # Without a route to the hub, huggingface_hub retries for about 25 s before it falls back to its cache
    # (or fails): a host name that does not resolve skips straight to the cache, or to our message.
    local_only = not hub_resolves(hf_constants.ENDPOINT)
    if local_only:
        log.info("%s does not resolve: looking for %s in the local Hugging Face cache only",
                 urlparse(hf_constants.ENDPOINT).hostname, filename)
    try:
        return Path(hf_hub_download(repo_id=repo_id, filename=filename, local_files_only=local_only))
    except (RepositoryNotFoundError, EntryNotFoundError) as e:
        if isinstance(e, LocalEntryNotFoundError):
            raise _offline_error(repo_id, filename, url, hf_constants.HF_HUB_CACHE) from None
        raise WeightsError(f"{filename} not found in Hugging Face repo {repo_id} ({type(e).__name__})") from None
    except (LocalEntryNotFoundError, HfHubHTTPError, OSError) as e:
        if isinstance(e, HfHubHTTPError) and getattr(getattr(e, "response", None), "status_code", None) in (401, 403):
            raise WeightsError(f"access to {repo_id} denied; log in with `hf auth login` ({e})") from None
        raise _offline_error(repo_id, filename, url, hf_constants.HF_HUB_CACHE) from None


_PROXY_VARIABLES = ("HTTPS_PROXY", "https_proxy", "HTTP_PROXY", "http_proxy", "ALL_PROXY", "all_proxy")


def hub_resolves(endpoint: str) -> bool:
    """Whether the hub endpoint's host name resolves here (True behind a proxy: the proxy resolves it)."""
    if any(os.environ.get(v) for v in _PROXY_VARIABLES):
        return True
    host = urlparse(endpoint).hostname
    if not host:
        return True  # not ours to judge: huggingface_hub reports a bad endpoint itself
    try:
        socket.getaddrinfo(host, 443, type=socket.SOCK_STREAM)
    except OSError:
        return False
    return True


def _offline_error(repo_id: str, filename: str, url: str, cache_dir: str) -> WeightsError:
    return WeightsError(
        f"cannot download {filename} from Hugging Face repo {repo_id} (offline or unreachable, and not in "
        f"the cache {cache_dir}). Download {url} on a machine with internet access and pass its path with "
        f"--checkpoint /path/to/{filename} (or put it into that cache with "
        f"`hf download {repo_id} {filename}`)"
    )


def resolve_checkpoint(spec: str | os.PathLike) -> Path:
    """A checkpoint argument (local path or hub id) -> a local file path."""
    s = str(spec)
    if is_hub_id(s):
        return download_from_hub(s)
    path = Path(s).expanduser()
    if not path.is_file():
        raise WeightsError(f"checkpoint not found: {s} (a .pth/.pt/.safetensors file or a Hugging Face repo id "
                           f"such as lch01/StreamVGGT)")
    return path


# ---------------------------------------------------------------- matching the model

def check_state_dict(expected: Mapping[str, Any], got: Mapping[str, Tensor], source: str = "checkpoint",
                     optional_prefixes: tuple[str, ...] = ()) -> list[str]:
    """Compare keys and shapes; raise one `WeightsError` naming the first missing, unexpected and
    mis-shaped keys. Unexpected keys under ``optional_prefixes`` are returned (unused), not errors."""
    missing = [k for k in expected if k not in got]
    extra = [k for k in got if k not in expected]
    unused = [k for k in extra if k.startswith(optional_prefixes)]
    unexpected = [k for k in extra if not k.startswith(optional_prefixes)]
    misshaped = [k for k in expected if k in got and tuple(got[k].shape) != tuple(expected[k].shape)]
    if missing or unexpected or misshaped:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing (first: {missing[0]})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected (first: {unexpected[0]})")
        if misshaped:
            k = misshaped[0]
            parts.append(f"{len(misshaped)} with the wrong shape (first: {k}: checkpoint "
                         f"{list(got[k].shape)}, model {list(expected[k].shape)})")
        raise WeightsError(f"{source} does not match the model: " + "; ".join(parts))
    return unused


def apply_state_dict(model: torch.nn.Module, sd: Mapping[str, Tensor], source: str = "checkpoint") -> list[str]:
    """Strictly load ``sd`` into ``model`` (assigning tensors, so a model built with meta parameters
    gets real ones); returns the unused optional keys (logged with their parameter count)."""
    expected = model.state_dict()
    optional = tuple(p for p in OPTIONAL_PREFIXES if not any(k.startswith(p) for k in expected))
    unused = check_state_dict(expected, sd, source, optional)
    if unused:
        n = sum(sd[k].numel() for k in unused)
        log.info("%s: %d tensors (%s parameters) are not used by this model: %s* (it was built without them)",
                 source, len(unused), f"{n:,}", ", ".join(sorted({k.split('.')[0] for k in unused})))
    used = {}
    for k, ref in expected.items():
        t = sd[k]
        used[k] = t.to(ref.dtype) if t.dtype != ref.dtype and ref.dtype != torch.bool else t
    model.load_state_dict(used, strict=True, assign=True)
    # a plain attribute, not a parameter or buffer (mypy types nn.Module attributes as tensors)
    setattr(model, "unused_checkpoint_keys", unused)  # noqa: B010
    return unused


# ---------------------------------------------------------------- the one entry point

def load_model(checkpoint: str | os.PathLike | None = None, model_config: ModelConfig | str | os.PathLike | None = None,
               weights: str | os.PathLike | None = None, device: str | torch.device = "cpu",
               track_head: bool = False, dtype: str | torch.dtype = "float32"):
    """Build a StreamVGGT and load its weights.

    Either ``checkpoint`` (a ``.pth/.pt/.safetensors`` path or a hub id like ``lch01/StreamVGGT``;
    the model is the official ``streamvggt-1b`` unless ``model_config`` says otherwise), or
    ``model_config`` (a `ModelConfig`, preset name or json file) with ``weights`` (a file).
    Parameters are allocated once, from the checkpoint (no random init of a second copy).
    The track head is built only with ``track_head=True`` (streaming never runs it): by default
    its checkpoint weights are skipped (listed in ``model.unused_checkpoint_keys``) and ~66M
    parameters stay off the device.
    ``dtype`` ('float32', 'bfloat16', 'float16') is the compute dtype the weights are stored for:
    in half precision the aggregator's linear/conv weights are half, the rest float32
    (see `xstreamvggt.precision`).
    """
    from .model.streamvggt import build_model
    from .precision import cast_model, parse_dtype

    if checkpoint is not None and weights is not None:
        raise WeightsError("give either a checkpoint or model_config + weights, not both")
    if checkpoint is None and weights is None:
        raise WeightsError("no weights given: pass a checkpoint (path or hub id) or model_config + weights")
    cfg = _config(model_config)
    if not track_head and cfg.track_head is not None:
        cfg = cfg.with_(track_head=None)
    if checkpoint is not None:
        path = resolve_checkpoint(checkpoint)
    else:
        if model_config is None:
            raise WeightsError("weights need a model_config (json file or preset name) to build the model")
        assert weights is not None  # one of checkpoint / weights, checked above
        path = Path(weights).expanduser()
    target = parse_dtype(dtype)
    sd = load_state_dict(path)
    model = build_model(cfg, device="cpu", meta="params")
    apply_state_dict(model, sd, source=str(path))
    del sd
    cast_model(model, target)  # on the CPU, before the move: the device only ever holds the final dtype
    return model.to(device).eval()


def _config(model_config: ModelConfig | str | os.PathLike | None) -> ModelConfig:
    if model_config is None:
        return ModelConfig.preset("streamvggt-1b")
    if isinstance(model_config, ModelConfig):
        return model_config
    s = str(model_config)
    if Path(s).is_file():
        try:
            return ModelConfig.from_json_file(s)
        except (ValueError, KeyError, TypeError) as e:
            raise WeightsError(f"cannot read model config {s}: {e}") from None
    if s.endswith(".json"):
        raise WeightsError(f"model config file not found: {s}")
    try:
        return ModelConfig.preset(s)
    except ValueError as e:
        raise WeightsError(str(e)) from None


# ---------------------------------------------------------------- where the model comes from

UNTRAINED_WARNING = ("WARNING: --random-model builds an UNTRAINED model with random weights: the depth, points "
                     "and cameras it produces are meaningless (pipeline, speed and memory checks only).")


def resolve_device(spec: str | torch.device) -> torch.device:
    """'auto' (CUDA when available, else CPU), 'cpu', 'cuda', 'cuda:N' -> a usable `torch.device`.

    Raises ValueError for a malformed name or a CUDA device this machine does not have."""
    if str(spec) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(spec)
    except (RuntimeError, TypeError) as e:
        raise ValueError(f"bad --device {spec!r} (auto, cpu, cuda or cuda:N): {e}") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"--device {spec}: CUDA is not available on this machine")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"--device {spec}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return device


_CHOOSE = "choose exactly one of --checkpoint, --model-config with --weights, or --random-model PRESET"


@dataclass(frozen=True)
class ModelSource:
    """Where a model comes from: exactly one of a checkpoint (path or hub id; `model_config`
    optionally overrides the streamvggt-1b architecture), a config json or preset name plus a
    weights file, or `random_preset` (a preset name or config json) with seeded random weights."""

    checkpoint: str | None = None
    model_config: Path | str | None = None
    weights: Path | None = None
    random_preset: str | None = None
    seed: int = 0

    @property
    def untrained(self) -> bool:
        return self.random_preset is not None

    def validate(self) -> ModelSource:
        """Check the combination (and that named files exist), and that this torch can run the model
        (`torch_support`); raise ValueError saying what to change."""
        check_torch()
        given = [name for name, v in (("--checkpoint", self.checkpoint), ("--weights", self.weights),
                                      ("--random-model", self.random_preset)) if v is not None]
        if not given and self.model_config is None:
            raise ValueError(f"no model: {_CHOOSE}")
        if len(given) > 1:
            raise ValueError(f"more than one model ({' and '.join(given)}): {_CHOOSE}")
        if self.weights is not None and self.model_config is None:
            raise ValueError("--weights needs --model-config (the config json the weights belong to)")
        if self.model_config is not None and not given:
            raise ValueError("--model-config needs --weights (or pass it to --random-model for random weights)")
        if self.random_preset is not None and self.model_config is not None:
            raise ValueError(f"--random-model builds its own config; drop --model-config ({_CHOOSE})")
        for p in (self.weights, self.model_config, self.random_preset):
            if p is not None and (p is self.weights or _is_json(p)) and not Path(p).is_file():
                raise ValueError(f"file not found: {p}")
        return self

    @property
    def name(self) -> str:
        """A short human name for logs and reports."""
        if self.checkpoint:
            return str(self.checkpoint)
        if self.random_preset:
            return f"{Path(self.random_preset).stem if _is_json(self.random_preset) else self.random_preset} " \
                   f"(random weights, seed {self.seed})"
        return Path(self.weights).name if self.weights else "?"

    def load(self, device: str | torch.device = "cpu", dtype: str | torch.dtype = "float32"):
        """The StreamVGGT in eval mode on `device`, weights stored for `dtype` (ValueError/WeightsError
        say what is wrong). Serving and the CLIs never track points: the track head is left out."""
        from .precision import cast_model, parse_dtype

        self.validate()
        target = parse_dtype(dtype)
        if self.random_preset is None:
            return load_model(checkpoint=self.checkpoint, model_config=self.model_config, weights=self.weights,
                              device=device, track_head=False, dtype=target)
        from .model.streamvggt import build_model

        cfg = _config(self.random_preset) if _is_json(self.random_preset) else ModelConfig.preset(self.random_preset)
        cfg = cfg.with_(track_head=None)
        torch.manual_seed(self.seed)
        return cast_model(build_model(cfg, device=device), target).eval()


def _is_json(spec: str | os.PathLike) -> bool:
    return str(spec).endswith(".json")
