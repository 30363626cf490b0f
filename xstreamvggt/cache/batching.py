"""The cache steps of one layer for the B streams of a batch, and running per-stream cache code batched.

The model calls `update_all` (what the batch attends to: `K`, `V` `[B, H, T, D]` and a padding mask) and,
after attention, `after_attention_all`. They go through each cache class's `update_batch` /
`after_attention_batch`, which by default loop over the streams (`stack_windows` pads and stacks).

The packed cache code (window dequantization, eviction, appends, key-group merges) is written for one
layer of one stream, a few hundred small ops; in a batch of B sessions every layer would run it B times,
which in eager mode on a GPU is launch-bound and grows with B. When the B storages of a layer have the
same shapes and sizes (bounded caches at steady state always do) and there are at least
`VMAP_MIN_BATCH` of them (`vmapped`), `batched_update` runs the code once for all of them:

1. their state tensors are stacked along a new leading dim (one op per tensor);
2. the update runs once, under `torch.func.vmap`, on the first storage, its tensors swapped for the
   per-stream slices for the duration, so every op dispatches once for the batch;
3. the results are copied back into each storage's own tensors (one multi-tensor copy per dtype), so the
   allocations, and the bytes the budget counts, stay each stream's own. The stack is scratch of one
   layer for the duration of the update.

`batched_read` is the same without step 3, for code that only reads the state (the window).

The result is bit-identical to B separate updates: the cache ops are gathers, scatters, integer
bookkeeping and elementwise quantization, and none of them changes with a batch dim. The per-stream code
must therefore use out-of-place ops on tensors it creates (`torch.zeros(M).scatter_add(...)`, not
`scatter_add_`): vmap cannot write a batched result into an unbatched tensor. Under `torch.compile`
the same pass is traced into the graph, from 2 streams on (`vmapped`), so the graph
holds the cache code once for the batch, not once per stream; step 3 writes every stream's tensors in
place, as CUDA graphs need.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import torch
import torch.nn.functional as F
from torch import Tensor

from .base import LayerCache

# Fewest streams an eager vmapped pass is used for. vmap dispatches each op with more overhead than a plain
# op, so for 2 or 3 streams their plain passes one after another cost less (bench/results/cache_batching.md:
# on a CPU, vmapped from 2 INT4 sessions on: 0.82-0.86x the speed at 2, 1.01x at 4, 1.10-1.20x at 8).
VMAP_MIN_BATCH = 4


def vmapped(streams: int) -> bool:
    """Whether `streams` storages of one layout run their cache code as one vmapped pass. Eagerly from
    `VMAP_MIN_BATCH` on. Under torch.compile from 2 on: vmap's dispatch cost is paid once, when the pass is
    traced, and the graph then holds the cache code once for the batch instead of once per stream, so it
    and its compile time grow far less with the batch (bench/results/compile_time.md)."""
    return streams >= (2 if torch.compiler.is_compiling() else VMAP_MIN_BATCH)


def group_equal(keys: Sequence[Any]) -> list[list[int]]:
    """The indices of `keys` grouped by equal keys, groups and members in first-seen order.

    Compares with `==` and never hashes: under torch.compile a key may hold symbolic ints (the length of a
    cache that still grows), and hashing one makes dynamo specialize it to its value, so a growing cache
    would recompile the step every frame. An equality is a guard between two streams' lengths instead,
    which holds while they grow in step."""
    groups: list[tuple[Any, list[int]]] = []
    for i, key in enumerate(keys):
        for first, rows in groups:
            if first == key:
                rows.append(i)
                break
        else:
            groups.append((key, [i]))
    return [rows for _, rows in groups]


T = TypeVar("T")
R = TypeVar("R")


def _vmapped(objs: Sequence[T], names: Sequence[str], fn: Callable[..., R],
             args: Sequence[Tensor]) -> tuple[tuple[Tensor, ...], R]:
    """`fn(objs[0], *args_b)` under vmap, `objs[0]`'s tensors `names` being, for the duration, the per-stream
    slices of all the objects' stacked tensors: returns those tensors after `fn` and `fn`'s result, both
    batched `[B, ...]`. `objs[0]` gets its own tensors back (also if `fn` raises); its other attributes keep
    what `fn` set. No scratch copy of the object: dynamo does not trace `copy.copy` (torch 2.11 breaks the
    graph there) and cannot list the attributes of an object the step has already changed."""
    first = objs[0]
    own = [getattr(first, n) for n in names]

    def one(tensors: list[Tensor], xs: list[Tensor]) -> tuple[tuple[Tensor, ...], Any]:
        for n, t in zip(names, tensors, strict=True):
            setattr(first, n, t)
        result = fn(first, *xs)
        # vmap returns tensors only: an update's None travels as an empty tuple
        return tuple(getattr(first, n) for n in names), (() if result is None else result)

    try:
        # autocast off: the cache code casts explicitly, and autocast refuses to stack float16 scales under bfloat16
        with torch.autocast(own[0].device.type, enabled=False):
            stacked = [torch.stack([getattr(o, n) for o in objs]) for n in names]
            state, result = torch.func.vmap(one)(stacked, list(args))
    finally:
        for n, t in zip(names, own, strict=True):
            setattr(first, n, t)  # and the object does not keep the stack alive
    return state, result


def batched_read(objs: Sequence[T], names: Sequence[str], fn: Callable[[T], R]) -> R:
    """`fn(obj)` for every `obj` of `objs` as one vmapped pass; `fn` reads the tensors `names` (and must
    not change them) and returns tensors, here stacked `[B, ...]` (row b: objs[b])."""
    return _vmapped(objs, names, fn, [])[1]


def batched_update(objs: Sequence[T], names: Sequence[str], fn: Callable[..., None],
                   args: Sequence[Tensor]) -> None:
    """Run `fn(obj, *args_b)` for every `obj` of `objs` as one vmapped pass.

    names: the tensor attributes `fn` reads and writes (it may rebind them, at the same shape and dtype).
    args: tensors `[B, ...]`, row b for objs[b]. Every object must hold tensors of the same shapes
    under `names` and the same Python-side state: `fn` runs once, on `objs[0]`, so afterwards the
    non-tensor attributes it changes are `objs[0]`'s, what every object's must become (the caller
    copies them). Each object's tensors `names` are written in place.
    """
    out, _ = _vmapped(objs, names, fn, args)
    # one multi-tensor copy per dtype: CUDA's takes its fast route (a few kernels for the whole list) only
    # for lists of one dtype, and launches a kernel per tensor for mixed ones
    by_dtype: dict[torch.dtype, tuple[list[Tensor], list[Tensor]]] = {}
    for n, new in zip(names, out, strict=True):
        dst, src = by_dtype.setdefault(new.dtype, ([], []))
        for o, row in zip(objs, new.unbind(0), strict=True):
            old = getattr(o, n)
            if old.shape != row.shape or old.dtype != row.dtype:
                raise RuntimeError(f"batched update changed {n} from {tuple(old.shape)} {old.dtype} to "
                                   f"{tuple(row.shape)} {row.dtype}")
            dst.append(old)
            src.append(row)
    for dst, src in by_dtype.values():
        torch._foreach_copy_(dst, src)


def stack_windows(windows: Sequence[tuple[Tensor, Tensor]]) -> tuple[Tensor, Tensor, Tensor | None]:
    """Windows `[1, H, T_b, D]` as one batch `(K, V, mask)` (see `LayerCache.update_batch`); a single
    window is returned as it is (no copy)."""
    if len(windows) == 1:
        K, V = windows[0]
        return K, V, None
    lengths = [K.shape[2] for K, _ in windows]
    longest = max(lengths)
    mask = None
    if min(lengths) != longest:
        windows = [(F.pad(K, (0, 0, 0, longest - n)), F.pad(V, (0, 0, 0, longest - n)))
                   for (K, V), n in zip(windows, lengths, strict=True)]
        keys = torch.arange(longest, device=windows[0][0].device)
        mask = torch.stack([keys < n for n in lengths])[:, None, None, :]  # [B, 1, 1, T]
    return torch.cat([K for K, _ in windows]), torch.cat([V for _, V in windows]), mask


def update_all(caches: Sequence[LayerCache], k: Tensor, v: Tensor) -> tuple[Tensor, Tensor, Tensor | None]:
    """`update` of one layer's caches for a batch (`LayerCache.update_batch`, through the caches' own
    class when they share one)."""
    classes = {type(cache) for cache in caches}
    cls = classes.pop() if len(classes) == 1 else LayerCache
    return cls.update_batch(caches, k, v)


def after_attention_all(caches: Sequence[LayerCache], q: Tensor) -> None:
    """`after_attention` of one layer's caches for a batch, `q` `[B, H, N, D]` (row b: caches[b]'s
    stream), through each cache class's `after_attention_batch`."""
    by_class: dict[type[LayerCache], list[int]] = {}
    for b, cache in enumerate(caches):
        by_class.setdefault(type(cache), []).append(b)
    for cls, rows in by_class.items():
        cls.after_attention_batch([caches[b] for b in rows], [q[b:b + 1] for b in rows])
