"""Graph capture of the streaming step: `torch.compile(StreamVGGT.step)`, one graph per bucket.

A bucket is (batch size, frame height, frame width): the input's dimensions are marked static, so every
bucket gets graphs of its own. Other sizes that change from frame to frame (a KV cache that is still
filling, the camera-head cache that grows 4 tokens per frame) become symbolic after their first change
(dynamo's automatic dynamic shapes) instead of recompiling every frame; a cache with static buffers
compiles once per bucket. On CUDA the mode is "reduce-overhead" (inductor kernels replayed as CUDA graphs,
which removes the per-kernel launch cost); on CPU it is inductor's "default" (fused C++ kernels, no
graphs). Code that dynamo cannot trace (host syncs and Python bookkeeping in the KV cache) is a graph
break: it runs eagerly between compiled pieces, so the step is correct with breaks and gets faster as
they disappear. The first frames of a bucket compile (seconds to minutes); `warm_up` pays that once,
e.g. at server start, with throw-away sessions.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from .cache import CacheConfig

# Attribute of the model under which its CompiledStep lives (one per model, shared by its sessions).
_ATTR = "_xsv_compiled_step"
# Graphs kept per compiled code object (torch's default is 8): every bucket and every cache fill level
# before the steady state is one entry. Beyond the limit dynamo runs that code eagerly, which is what
# happens today to cache code whose Python-side state (lists of groups) changes every frame.
RECOMPILE_LIMIT = 32


def default_mode(device: torch.device) -> str:
    """torch.compile mode for a device: 'reduce-overhead' (CUDA graphs) on CUDA, else 'default'."""
    return "reduce-overhead" if device.type == "cuda" else "default"


@dataclass
class Bucket:
    """One compiled shape bucket: frames run through it and the time its warm-up took."""

    batch_size: int
    height: int
    width: int
    frames: int = 0
    warmup_s: float | None = None


class CompiledStep:
    """`model.step` through `torch.compile`, with the buckets it has seen.

    Call it like `StreamVGGT.step(images [B, 3, H, W], caches, dtype=...)`; `return_tokens` runs eagerly
    (debug outputs are not worth a graph of their own)."""

    def __init__(self, model: Any, mode: str | None = None, backend: str = "inductor") -> None:
        self.model = model
        self.backend = backend
        self.mode = (mode or default_mode(model.device)) if backend == "inductor" else "-"
        _raise_recompile_limit(RECOMPILE_LIMIT)
        self._fn = torch.compile(model.step, backend=backend, dynamic=None,
                                 mode=self.mode if backend == "inductor" else None)
        self.buckets: dict[tuple[int, int, int], Bucket] = {}

    def __call__(self, images: torch.Tensor, caches: Sequence[Any], return_tokens: bool = False,
                 dtype: torch.dtype = torch.float32) -> Any:
        if return_tokens:
            return self.model.step(images, caches, return_tokens=True, dtype=dtype)
        b, _, h, w = images.shape
        bucket = self.buckets.setdefault((b, h, w), Bucket(b, h, w))
        bucket.frames += 1
        torch._dynamo.mark_static(images)  # the bucket's shape stays a constant of its graphs
        return self._fn(images, caches, dtype=dtype)

    def warm_up(self, cache_config: CacheConfig, shapes: Iterable[tuple[int, int, int]],
                frames: int | None = None) -> list[Bucket]:
        """Compile each (batch size, height, width) bucket by streaming random frames through
        throw-away sessions until their caches reach the steady state (or `frames` frames).
        Returns the buckets with `warmup_s` (wall seconds) set."""
        from .session import StreamingSession, step_sessions

        done = []
        for b, h, w in shapes:
            n = frames if frames is not None else steady_state_frames(self.model.cfg, cache_config, h, w)
            sessions = [StreamingSession(self.model, cache_config) for _ in range(b)]
            images = torch.rand(n, b, 3, h, w, generator=torch.Generator().manual_seed(0))
            t0 = time.perf_counter()
            try:
                for i in range(n):
                    step_sessions(self.model, sessions, list(images[i]))
                _synchronize(self.model.device)
            finally:
                for s in sessions:
                    s.close()
            bucket = self.buckets.setdefault((b, h, w), Bucket(b, h, w))
            bucket.warmup_s = time.perf_counter() - t0
            done.append(bucket)
        return done


def steady_state_frames(model_cfg: Any, cache_config: CacheConfig, height: int, width: int) -> int:
    """Frames after which a bounded cache holds L_max tokens per layer, plus two steady-state frames
    (3 for an unbounded cache, whose shapes change every frame anyway)."""
    if not cache_config.bounded:
        return 3
    return math.ceil(cache_config.max_tokens / model_cfg.tokens_per_frame(height, width)) + 2


def compile_step(model: Any, mode: str | None = None, backend: str = "inductor") -> CompiledStep:
    """The model's `CompiledStep` (created on first call; `step_sessions` uses it from then on).

    mode: torch.compile mode (default: `default_mode(model.device)`); backend: 'inductor', or a
    tracing-only backend such as 'eager'/'aot_eager' (checks the capture without generating kernels)."""
    compiled = getattr(model, _ATTR, None)
    if compiled is None:
        compiled = CompiledStep(model, mode, backend)
        object.__setattr__(model, _ATTR, compiled)  # a plain attribute, not a submodule
    elif mode is not None and mode != compiled.mode:
        raise ValueError(f"the model is already compiled with mode {compiled.mode!r}, not {mode!r}")
    return compiled


def compiled_step_of(model: Any) -> CompiledStep | None:
    """The model's `CompiledStep`, or None if `compile_step` was never called for it."""
    return getattr(model, _ATTR, None)


def _raise_recompile_limit(limit: int) -> None:
    cfg = torch._dynamo.config
    for name in ("recompile_limit", "cache_size_limit"):  # renamed in torch 2.6
        if hasattr(cfg, name) and getattr(cfg, name) < limit:
            setattr(cfg, name, limit)


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def warm_up_server(model: Any, cache_config: CacheConfig, frame_hw: tuple[int, int],
                   max_batch_size: int) -> dict[str, Any]:
    """Compile `model`'s step for batch sizes 1 and `max_batch_size` at `frame_hw` (H, W); returns the
    fields of the server's `compile_warmup` log event (mode, per-bucket and total seconds)."""
    compiled = compile_step(model)
    h, w = frame_hw
    shapes = sorted({(1, h, w), (max(1, max_batch_size), h, w)})
    t0 = time.perf_counter()
    buckets = compiled.warm_up(cache_config, shapes)
    return {"mode": compiled.mode, "seconds": round(time.perf_counter() - t0, 3),
            "buckets": [{"batch_size": b.batch_size, "height": b.height, "width": b.width,
                         "seconds": round(b.warmup_s or 0.0, 3)} for b in buckets]}
