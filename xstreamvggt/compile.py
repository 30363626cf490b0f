"""Graph capture of the streaming step: `torch.compile(StreamVGGT.step)`, one graph per bucket and fill level.

A bucket is (batch size, frame height, frame width): the input's dimensions are marked static, so every
bucket gets graphs of its own. The steady-state step of a bounded cache has no graph break (the whole
step is one graph: tests/test_cache_graph.py), and its buffers are allocated once, at their bound. While
a bucket's caches fill, a few frames recompile: the first (the buffers are allocated inside it), the
second (token counts turn from constants into symbols: dynamo's automatic dynamic shapes), and each
layer kind's first two prunes (global layers fill at `tokens_per_frame` tokens a frame, camera-trunk
layers at 4); after `steady_state_frames` frames a bucket runs without recompiling
(tests/test_compile.py). On CUDA the mode is "reduce-overhead" (inductor kernels replayed as CUDA
graphs, the cache buffers marked as static addresses); on CPU inductor's "default" (fused C++ kernels).
`warm_up` pays the compiles once, e.g. at server start, with throw-away sessions.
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
# before the steady state (about 5 per bucket) is one entry. Beyond the limit dynamo runs the step
# eagerly.
RECOMPILE_LIMIT = 32
# Frames of a stream during which `mark_cache_buffers_static` looks for new cache buffers (CUDA graphs).
MARK_STATIC_FRAMES = 16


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
        bucket = self.buckets.get((b, h, w))
        if bucket is None:
            bucket = self.buckets[(b, h, w)] = Bucket(b, h, w)
        if bucket.frames == 0:
            self.model.aggregator.prepare(h, w)  # RoPE tables built here, not inside the graph
        bucket.frames += 1
        if self.mode == "reduce-overhead":
            # buffers are allocated in a stream's first frames (at their bound); later frames skip the walk
            mark_cache_buffers_static([c for c in caches if c.frames_seen < MARK_STATIC_FRAMES])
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


def steady_state_frames(model_cfg: Any, cache_config: CacheConfig, height: int, width: int,
                        camera: bool = True) -> int:
    """Frames after which every layer of a bounded cache holds L_max tokens and has pruned at least
    twice, i.e. the frames a compiled step needs before it stops recompiling (3 for an unbounded
    cache, whose shapes change every frame anyway).

    Two kinds of layer fill at different rates: a global layer gains `tokens_per_frame(H, W)` tokens
    a frame, a camera-trunk layer one per refinement iteration (4), so at small frames or large L_max
    the camera cache is the last to fill. A layer's first prune and the frame after it each recompile
    once (its token count and its prune counter turn from constants into symbols), hence the + 2.
    camera=False counts the global layers only: while a camera layer fills it reuses one graph (its
    length is a symbol from its second frame), so a benchmark may measure before it is full."""
    if not cache_config.bounded:
        return 3
    per_frame = [model_cfg.tokens_per_frame(height, width)]
    if camera and model_cfg.camera_head is not None:
        per_frame.append(model_cfg.camera_head.num_iterations)
    return max(math.ceil(cache_config.max_tokens / n) for n in per_frame) + 2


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


def cache_buffers(caches: Sequence[Any]) -> list[torch.Tensor]:
    """Every tensor the stream caches hold (K/V and code arenas, scales, bookkeeping, workspaces,
    cached index ranges), found by walking their storages, policies and workspaces."""
    found: dict[int, torch.Tensor] = {}

    def visit(obj: Any) -> None:
        for value in vars(obj).values():
            if isinstance(value, dict):
                value = list(value.values())
            for t in value if isinstance(value, (list, tuple)) else (value,):
                if isinstance(t, torch.Tensor):
                    found.setdefault(id(t), t)

    for cache in caches:
        for layer in [*cache.global_layers, *cache.camera_layers]:
            visit(layer.storage)
            visit(layer.policy)
            ws = getattr(layer.storage, "ws", None)
            if ws is not None:
                visit(ws)
    return list(found.values())


def mark_cache_buffers_static(caches: Sequence[Any]) -> int:
    """`torch._dynamo.mark_static_address` on the caches' tensors not yet marked (returns how many).

    CUDA graphs (mode 'reduce-overhead') replay fixed addresses: a graph input that is not static is
    copied into the graph's own buffer at every replay, and one the graph mutates in place (every
    cache buffer) makes cudagraph trees skip the graph altogether. A bounded cache allocates its
    buffers once, so from its first frames on they can be marked static like parameters."""
    n = 0
    for t in cache_buffers(caches):
        if getattr(t, "_dynamo_static_input_type", None) is None:
            torch._dynamo.mark_static_address(t, guard=False)
            n += 1
    return n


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
