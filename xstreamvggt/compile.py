"""Graph capture of the streaming step: `torch.compile(StreamVGGT.forward_frame)`, one graph per bucket and
fill level.

A bucket is (batch size, frame height, frame width): the input's dimensions are marked static, so every
bucket gets graphs of its own. The steady-state step of a bounded cache has no graph break (the whole
step is one graph: tests/test_cache_graph.py), and its buffers are allocated once, at their bound. While
a bucket's caches fill, a few frames recompile: the first (the buffers are allocated inside it), the
second (token counts turn from constants into symbols: dynamo's automatic dynamic shapes), and each
layer kind's first prune (global layers fill at `tokens_per_frame` tokens a frame, camera-trunk
layers at 4); after `steady_state_frames` frames a bucket runs without recompiling
(tests/test_compile.py). On CUDA the mode is "reduce-overhead": batches of steady caches replay as CUDA
graphs on bucket-owned slots whose tensors are static addresses (`graph_slots`), the frames before that
run inductor's kernels without CUDA graphs; on CPU the mode is inductor's "default" (fused C++ kernels).
`warm_up` pays the compiles once, e.g. at server start, with throw-away sessions; `seal` then keeps
compiles out of live frames (a compile of the 1B model's step takes minutes, bench/results/compile_time.md):
what the warm-up did not compile runs eagerly, except where a batch splits into warmed ones
(`CompiledStep._parts`): a batch size between the warmed ones runs as a few warmed batches, and a batch
that mixes cache phases (a new stream beside steady ones) as warmed batches per phase.

What CUDA graphs need from the steady state, and tests/test_compile.py checks on the CPU: the graph reads
no count that changes every frame (cudagraph trees record a graph per distinct set of int inputs), so the
host counters (frames seen, prunes, tokens stored) advance outside it (`stream_step`,
`cache.base.FrameCounter`); and the step writes every cache tensor in place (one rebound to a graph
output would be overwritten by the next replay).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, fields
from typing import Any

import torch

from .cache import CacheConfig
from .compile_cache import CacheCounts, compile_cache_dir
from .graph_slots import GraphReplayError, GraphSlots
from .model.streamvggt import stream_step

log = logging.getLogger(__name__)

# Attribute of the model under which its CompiledStep lives (one per model, shared by its sessions).
_ATTR = "_xsv_compiled_step"
# Graphs kept per compiled code object (torch's default is 8): every bucket and every cache fill level
# before the steady state (about 5 per bucket) is one entry. Beyond the limit dynamo runs the step
# eagerly.
RECOMPILE_LIMIT = 32
# Steady frames a bucket's slots take to reach CUDA-graph replay: cudagraph trees run a graph's first
# call as a warm-up and record it on the second; the third replays.
GRAPH_WARM_UP_FRAMES = 3
# Most warmed batches a sealed step splits a batch into (`CompiledStep._parts`), each run as a pass of its own.
# Each further part costs one more replay or compiled pass (its guards and host bookkeeping, the replay
# itself asynchronous), against an eager pass of the whole batch: at the 1B model's depths about 6,100
# kernel launches, 30-60 ms of host time (bench/results/step_ops.md), as long as several batch-1 frames of
# GPU compute. A part holds one row at least, so this only bounds batches larger than the default
# --max-batch-size; whether many small parts beat one eager pass on a GPU is for the GPU run to show.
MAX_PARTS = 8
# Most parts of caches still filling (`CompiledStep._parts`): those run compiled kernels without CUDA graphs (a
# replay needs steady caches), each part a pass with all its launches, so beyond this the filling rows run as
# one eager pass instead, beside the steady rows' replays. At the 1B model's depths a compiled pass launches
# about 1,873 kernels and the eager step 6,100 (bench/results/compiled_ops.md, INT4): 3 compiled passes would
# launch about as many as one eager pass, 2 fewer.
MAX_FILLING_PARTS = 2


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
    graph_frames: int = 0  # of `frames`, those replayed on the bucket's slots (`graph_slots`)
    eager_frames: int = 0  # of `frames`, those run eagerly since the step was sealed (a bucket not warmed up)
    warmup_s: float | None = None

    @property
    def ran_compiled(self) -> bool:
        """Whether a frame of this bucket went through the compiled step (a sealed step compiles no other)."""
        return self.frames > self.eager_frames


class CompiledStep:
    """`model.step` through `torch.compile`, with the buckets it has seen.

    Call it like `StreamVGGT.step(images [B, 3, H, W], caches, dtype=...)`; `return_tokens` runs eagerly
    (debug outputs are not worth a graph of their own).

    graph_slots (default: on in mode "reduce-overhead"): batches of steady caches run on the slots of
    `graph_slots` (at most `max_slot_bytes` of them, None: no limit), so that CUDA graphs replay fixed
    addresses whichever sessions make up the batch; the other frames run through a second compiled step
    without CUDA graphs (mode "default"), so that no graph is recorded for a fill level, or for tensors the
    sessions keep.
    """

    def __init__(self, model: Any, mode: str | None = None, backend: str = "inductor",
                 graph_slots: bool | None = None, max_slot_bytes: int | None = None) -> None:
        self.model = model
        self.backend = backend
        self.mode = (mode or default_mode(model.device)) if backend == "inductor" else "-"
        _raise_recompile_limit(RECOMPILE_LIMIT)

        def compiled(mode: str) -> Any:
            # the device work only: `stream_step` runs the host part (frame-0 flags, counters) around it
            return torch.compile(model.forward_frame, backend=backend, dynamic=None,
                                 mode=mode if backend == "inductor" else None)

        self._fn = compiled("default" if self.mode == "reduce-overhead" else self.mode)
        self.slots: GraphSlots | None = None
        self.slots_error: str | None = None  # why the slots were turned off, if they were
        self._graphed: Any = None
        if self.mode == "reduce-overhead" if graph_slots is None else graph_slots:
            self.slots = GraphSlots(lambda slot: mark_cache_buffers_static([slot]), max_slot_bytes)
            self._graphed = compiled(self.mode)
        self.buckets: dict[tuple[int, int, int], Bucket] = {}
        self.sealed = False
        self.split_batches = 0  # batches a sealed step ran as warmed parts (`_parts`)
        self._passes = {"graph": 0, "compiled": 0, "eager": 0}  # see `pass_counts`

    def pass_counts(self) -> dict[str, int]:
        """Passes of the step so far (a batch is one, a split batch one per part), by how they ran:
        "graph" (replayed on the CUDA-graph slots), "compiled" (the compiled step without CUDA graphs; also a
        pass through a sealed bucket whose guards failed and that ran eagerly, which dynamo does not report)
        and "eager" (a sealed step's pass through a bucket the warm-up did not compile). A copy, safe to read
        from another thread (the metrics' scrape): each count only grows."""
        return dict(self._passes)

    def seal(self) -> None:
        """Compile nothing more: buckets that have not run yet run eagerly (`model.step`), and the others
        run their compiled graphs where the guards pass, else eagerly (a cache config or fill level the
        warm-up did not see). For a server after its warm-up: a compile inside live frames would stall
        every stream of the batch for as long as it takes."""
        self.sealed = True

    def __call__(self, images: torch.Tensor, caches: Sequence[Any], return_tokens: bool = False,
                 dtype: torch.dtype = torch.float32) -> Any:
        if return_tokens:
            return self.model.step(images, caches, return_tokens=True, dtype=dtype)
        b, _, h, w = images.shape
        if self.sealed:
            parts = self._parts(caches, h, w)
            if parts is not None:
                self.split_batches += 1
                return self._run_parts(parts, images, caches, dtype)
        bucket = self.buckets.get((b, h, w))
        if bucket is None:
            bucket = self.buckets[(b, h, w)] = Bucket(b, h, w)
            if self.sealed:
                log.info("batch size %d at %dx%d was not warmed up: it runs eagerly (no compile in live frames)",
                         b, h, w)
        if self.sealed and not bucket.ran_compiled:
            bucket.frames += 1
            bucket.eager_frames += 1
            out = self.model.step(images, caches, dtype=dtype)
            self._passes["eager"] += 1
            return out
        if bucket.frames == 0:
            self.model.aggregator.prepare(h, w)  # RoPE tables built here, not inside the graph
        bucket.frames += 1
        with _eager_on_recompile() if self.sealed else contextlib.nullcontext():
            return self._step(bucket, images, caches, dtype)

    def _parts(self, caches: Sequence[Any], h: int, w: int) -> list[list[int]] | None:
        """The batch's rows as warmed batches (lists of rows), where it is not a warmed batch itself but
        splits into them, at most `MAX_PARTS` parts; else None (it runs whole: through its bucket, or eagerly).
        Rows that no warmed batch takes form one last part, which runs eagerly; so do the filling rows when
        they would make more than `MAX_FILLING_PARTS` parts: the steady rows replay their graphs whatever
        joins them.

        The warm-up streams each bucket's sessions in lockstep, so a warmed graph serves a batch of its own
        size whose sessions share one cache phase (steady, or the frame count of caches still filling). Two
        kinds of batch miss them, and a sealed step would run them eagerly, off the CUDA graphs:
        - a batch size between the warmed ones (the worker batches whichever sessions have a frame ready, so
          most sizes up to --max-batch-size occur): it splits into the fewest warmed sizes (`split_sizes`);
        - a batch that mixes phases, e.g. a new stream beside steady ones (its camera-trunk caches fill for
          L_max / 4 frames, 514 at the 1B model's shapes), which fails every graph's guards until the
          newcomer is steady: each phase's rows split on their own, the steady ones running on the slots."""
        phases: dict[Any, list[int]] = {}
        for row, cache in enumerate(caches):
            phases.setdefault("steady" if cache.steady else cache.frames_seen, []).append(row)
        if len(phases) == 1:  # the common case, a lockstep batch: split only if its size was not warmed
            bucket = self.buckets.get((len(caches), h, w))
            if bucket is not None and bucket.ran_compiled:
                return None
        if not all(c.bounded for c in caches):  # an unbounded cache's shapes change every frame anyway
            return None
        warmed = tuple(sorted((b for (b, bh, bw), bucket in self.buckets.items()
                               if (bh, bw) == (h, w) and bucket.ran_compiled), reverse=True))
        steady = phases.pop("steady", [])
        parts = _split_rows(steady, warmed)
        eager = steady if parts is None else []  # rows that no warmed batch takes: one pass of their own
        parts = parts or []
        filling: list[list[int]] | None = []
        for rows in phases.values():
            split = _split_rows(rows, warmed)
            filling = None if split is None or filling is None else filling + split
        if filling is not None and len(filling) <= MAX_FILLING_PARTS:
            parts += filling
        else:
            eager += [row for rows in phases.values() for row in rows]
        if not parts:  # nothing would run compiled: the batch runs whole
            return None
        parts += [eager] if eager else []
        return parts if len(parts) <= MAX_PARTS else None

    def _run_parts(self, parts: list[list[int]], images: torch.Tensor, caches: Sequence[Any],
                   dtype: torch.dtype) -> Any:
        """Each part's rows as a batch of their own, outputs put back in the batch's row order.

        Each part's outputs are copied out before the next part runs: cudagraph trees start a new generation
        at every call of the compiled step and hand the previous graph outputs' memory back to the pool."""
        merged: dict[str, torch.Tensor | None] = {}
        out: Any = None
        for rows in parts:
            out = self(torch.stack([images[r] for r in rows]), [caches[r] for r in rows], dtype=dtype)
            by_dtype: dict[torch.dtype, tuple[list[torch.Tensor], list[torch.Tensor]]] = {}
            for f in fields(out):
                part = getattr(out, f.name)
                if part is None:
                    merged[f.name] = None
                    continue
                whole = merged.get(f.name)
                if whole is None:
                    whole = merged[f.name] = part.new_empty((len(caches), *part.shape[1:]))
                dst, src = by_dtype.setdefault(part.dtype, ([], []))
                dst += [whole[r] for r in rows]
                src += list(part.unbind(0))
            for dst, src in by_dtype.values():  # one multi-tensor copy per dtype, no index tensor
                torch._foreach_copy_(dst, src)
        return type(out)(**merged)

    def _step(self, bucket: Bucket, images: torch.Tensor, caches: Sequence[Any], dtype: torch.dtype) -> Any:
        h, w = images.shape[-2:]
        torch._dynamo.mark_static(images)  # the bucket's shape stays a constant of its graphs
        if self.slots is not None and self.slots.accepts((h, w), caches):
            try:
                out = stream_step(functools.partial(self.slots.run, self._graphed), images, caches, False, dtype)
                bucket.graph_frames += 1
                self._passes["graph"] += 1
                return out
            except GraphReplayError as e:  # the caches are untouched: serve on without CUDA graphs
                log.error("the CUDA-graph step failed (%s); this model runs without CUDA graphs from now on", e)
                self.slots, self.slots_error = None, str(e)
        out = stream_step(self._fn, images, caches, False, dtype)
        self._passes["compiled"] += 1
        return out

    def warm_up_frames(self, cache_config: CacheConfig, height: int, width: int) -> int:
        """Frames `warm_up` streams through a bucket: to the steady state, and with slots
        `GRAPH_WARM_UP_FRAMES` more on them."""
        n = steady_state_frames(self.model.cfg, cache_config, height, width)
        return n + GRAPH_WARM_UP_FRAMES if self.slots is not None and cache_config.bounded else n

    def warm_up(self, cache_config: CacheConfig, shapes: Iterable[tuple[int, int, int]],
                frames: int | None = None) -> list[Bucket]:
        """Compile each (batch size, height, width) bucket by streaming random frames through
        throw-away sessions until their caches reach the steady state, plus, with slots, the frames that
        record the CUDA graph (or `frames` frames). Returns the buckets with `warmup_s` (wall seconds) set."""
        from .session import StreamingSession, step_sessions

        done = []
        for b, h, w in shapes:
            n = frames if frames is not None else self.warm_up_frames(cache_config, h, w)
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


@functools.lru_cache(maxsize=1024)
def split_sizes(n: int, sizes: tuple[int, ...]) -> tuple[int, ...] | None:
    """The fewest batch sizes from `sizes` that add up to `n` (repeats allowed), largest first; None where
    none do (e.g. 3 from (2, 4)). For `sizes` (1, 8): n ones below 8; for (1, 2, 4, 8): the binary digits
    of n, at most 3 parts below 8."""
    best: list[tuple[int, ...] | None] = [()] + [None] * n
    for m in range(1, n + 1):
        for s in sizes:
            rest = best[m - s] if 0 < s <= m else None
            here = best[m]
            if rest is not None and (here is None or len(rest) + 1 < len(here)):
                best[m] = tuple(sorted((s, *rest), reverse=True))
    return best[n]


def _split_rows(rows: list[int], warmed: tuple[int, ...]) -> list[list[int]] | None:
    """`rows` cut into batches of the fewest warmed sizes (`split_sizes`), largest first; None where none add
    up to their count."""
    sizes = split_sizes(len(rows), warmed)
    if sizes is None:
        return None
    out, start = [], 0
    for n in sizes:
        out.append(rows[start:start + n])
        start += n
    return out


def steady_state_frames(model_cfg: Any, cache_config: CacheConfig, height: int, width: int,
                        camera: bool = True) -> int:
    """Frames after which every layer of a bounded cache holds L_max tokens and has pruned at least
    twice, i.e. the frames a compiled step needs before it stops recompiling (3 for an unbounded
    cache, whose shapes change every frame anyway).

    Two kinds of layer fill at different rates: a global layer gains `tokens_per_frame(H, W)` tokens
    a frame, a camera-trunk layer one per refinement iteration (4), so at small frames or large L_max
    the camera cache is the last to fill. A layer's first prune recompiles (its token count stops
    growing), and the + 2 leaves one frame more of margin.
    camera=False counts the global layers only: while a camera layer fills it reuses one graph (its
    length is a symbol from its second frame), so a benchmark may measure before it is full."""
    if not cache_config.bounded:
        return 3
    per_frame = [model_cfg.tokens_per_frame(height, width)]
    if camera and model_cfg.camera_head is not None:
        per_frame.append(model_cfg.camera_head.num_iterations)
    return max(math.ceil(cache_config.max_tokens / n) for n in per_frame) + 2


def compile_step(model: Any, mode: str | None = None, backend: str = "inductor",
                 graph_slots: bool | None = None, max_slot_bytes: int | None = None) -> CompiledStep:
    """The model's `CompiledStep` (created on first call; `step_sessions` uses it from then on).

    mode: torch.compile mode (default: `default_mode(model.device)`); backend: 'inductor', or a
    tracing-only backend such as 'eager'/'aot_eager' (checks the capture without generating kernels);
    graph_slots, max_slot_bytes: see `CompiledStep` (they apply when the step is created)."""
    compiled = getattr(model, _ATTR, None)
    if compiled is None:
        compiled = CompiledStep(model, mode, backend, graph_slots, max_slot_bytes)
        object.__setattr__(model, _ATTR, compiled)  # a plain attribute, not a submodule
    elif mode is not None and mode != compiled.mode:
        raise ValueError(f"the model is already compiled with mode {compiled.mode!r}, not {mode!r}")
    return compiled


def uncompile(model: Any) -> None:
    """Drop the model's `CompiledStep`, its graphs' buckets and CUDA-graph slots with it: `step_sessions` runs
    eagerly again until `compile_step` makes a new one (dynamo's own code cache is `torch._dynamo.reset()`'s)."""
    if getattr(model, _ATTR, None) is not None:
        object.__delattr__(model, _ATTR)


def compiled_step_of(model: Any) -> CompiledStep | None:
    """The model's `CompiledStep`, or None if `compile_step` was never called for it."""
    return getattr(model, _ATTR, None)


def batch_step(model: Any) -> Any:
    """What a batch of the model's sessions runs, called like `StreamVGGT.step`: its `CompiledStep` once
    `compile_step` made one, else `model.step`."""
    compiled = compiled_step_of(model)
    return model.step if compiled is None else compiled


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
        for layer in cache.layers:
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
    cache buffer) makes cudagraph trees skip the graph altogether. `graph_slots` marks its slots once,
    when it makes them."""
    n = 0
    for t in cache_buffers(caches):
        if getattr(t, "_dynamo_static_input_type", None) is None:
            torch._dynamo.mark_static_address(t, guard=False)
            n += 1
    return n


def _eager_on_recompile() -> contextlib.AbstractContextManager:
    """torch's "eager_on_recompile" stance (torch >= 2.6; before, a nullcontext: a warmed bucket whose guards
    fail may still compile)."""
    set_stance = getattr(torch.compiler, "set_stance", None)
    return contextlib.nullcontext() if set_stance is None else set_stance("eager_on_recompile")


def _raise_recompile_limit(limit: int) -> None:
    cfg = torch._dynamo.config
    for name in ("recompile_limit", "cache_size_limit"):  # renamed in torch 2.6
        if hasattr(cfg, name) and getattr(cfg, name) < limit:
            setattr(cfg, name, limit)


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


# The caching allocator's own pool; every other pool id is private (a CUDA graph's).
DEFAULT_POOL_ID = (0, 0)


@dataclass(frozen=True)
class GraphPoolBytes:
    """Device memory of the CUDA graphs' private memory pools, which cudagraph trees record into.

    held: bytes of the pools' segments, unusable by any other allocation while the graphs exist;
    allocated: the part live tensors occupy (the graphs' outputs), the only part that
    `torch.cuda.memory_allocated` and its peak count. The rest, the graphs' activations between replays,
    those counters never see: a replay does not go through the allocator."""

    held: int = 0
    allocated: int = 0

    @property
    def uncounted(self) -> int:
        """Held bytes that `torch.cuda.max_memory_allocated` leaves out."""
        return self.held - self.allocated


def graph_pool_bytes(device: torch.device, segments: Sequence[dict[str, Any]] | None = None) -> GraphPoolBytes:
    """What the CUDA-graph pools on `device` hold now (nothing off CUDA). segments: the allocator's
    segments as `torch.cuda.memory_snapshot()` lists them (its default on CUDA, after a synchronize)."""
    if segments is None:
        if device.type != "cuda":
            return GraphPoolBytes()
        torch.cuda.synchronize(device)
        segments = torch.cuda.memory_snapshot()
    index = device.index if device.index is not None else torch.cuda.current_device()
    held = allocated = 0
    for seg in segments:
        if seg["device"] == index and tuple(seg["segment_pool_id"]) != DEFAULT_POOL_ID:
            held += int(seg["total_size"])
            allocated += int(seg["allocated_size"])
    return GraphPoolBytes(held, allocated)


def warm_up_server(model: Any, cache_config: CacheConfig, frame_hw: tuple[int, int],
                   batch_sizes: Iterable[int], max_slot_bytes: int | None = None) -> dict[str, Any]:
    """Compile `model`'s step for `batch_sizes` at `frame_hw` (H, W), then seal it
    (`CompiledStep.seal`: nothing compiles inside live frames, other buckets run eagerly); returns the
    fields of the server's `compile_warmup` log event (mode, per-bucket and total seconds).
    max_slot_bytes: what the server reserved for the CUDA-graph slots (`graph_slots`).
    The event's `compile_cache` gives the directory of the compiled artifacts and how many graphs the
    warm-up found there (a restart that kept the directory) or compiled and stored
    (`xstreamvggt.compile_cache`)."""
    compiled = compile_step(model, max_slot_bytes=max_slot_bytes)
    h, w = frame_hw
    shapes = sorted({(b, h, w) for b in batch_sizes})
    before = CacheCounts.now()
    t0 = time.perf_counter()
    buckets = compiled.warm_up(cache_config, shapes)
    compiled.seal()
    return {"mode": compiled.mode, "seconds": round(time.perf_counter() - t0, 3),
            "buckets": [{"batch_size": b.batch_size, "height": b.height, "width": b.width,
                         "seconds": round(b.warmup_s or 0.0, 3)} for b in buckets],
            "compile_cache": {"dir": compile_cache_dir(), **CacheCounts.now().since(before).as_dict()}}
