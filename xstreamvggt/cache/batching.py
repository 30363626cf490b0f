"""One cache update for several streams at once: the per-stream code, run batched with `torch.func.vmap`.

The cache code (eviction, appends, key-group merges) is written for one layer of one stream. In a
batch of B sessions, every layer runs it B times, each a few hundred small ops: in eager mode on a GPU
that is launch-bound and grows with B. When the B storages of a layer have the same shapes and sizes
(bounded caches at steady state always do), `batched_update` runs the same code once for all of them:

1. their state tensors are stacked along a new leading dim (one op per tensor);
2. the update runs once, under `vmap`, on a scratch copy of the first storage whose tensors are the
   per-stream slices, so every op dispatches once for the batch;
3. the results are copied back into each storage's own tensors (one multi-tensor copy), so the
   allocations, and the bytes the budget counts, stay each stream's own. The stack is scratch of one
   layer for the duration of the update.

The result is bit-identical to B separate updates: the cache ops are gathers, scatters, integer
bookkeeping and elementwise quantization, and none of them changes with a batch dim. The per-stream code
must therefore use out-of-place ops on tensors it creates (`torch.zeros(M).scatter_add(...)`, not
`scatter_add_`): vmap cannot write a batched result into an unbatched tensor.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from typing import TypeVar

import torch
from torch import Tensor

T = TypeVar("T")


def batched_update(objs: Sequence[T], names: Sequence[str], fn: Callable[..., None],
                   args: Sequence[Tensor]) -> T:
    """Run `fn(obj, *args_b)` for every `obj` of `objs` as one vmapped pass.

    names: the tensor attributes `fn` reads and writes (it may rebind them, at the same shape and dtype).
    args: tensors `[B, ...]`, row b for objs[b]. Every object must hold tensors of the same shapes
    under `names` and the same Python-side state (`fn` runs once, on a copy of `objs[0]`). Returns
    that copy after the update: its non-tensor attributes are what every object's become.
    """
    scratch = copy.copy(objs[0])
    stacked = [torch.stack([getattr(o, n) for o in objs]) for n in names]

    def one(tensors: list[Tensor], xs: list[Tensor]) -> tuple[Tensor, ...]:
        for n, t in zip(names, tensors, strict=True):
            setattr(scratch, n, t)
        fn(scratch, *xs)
        return tuple(getattr(scratch, n) for n in names)

    out = torch.func.vmap(one)(stacked, list(args))
    dst, src = [], []
    for n, new in zip(names, out, strict=True):
        rows = new.unbind(0)
        for o, row in zip(objs, rows, strict=True):
            old = getattr(o, n)
            if old.shape != row.shape or old.dtype != row.dtype:
                raise RuntimeError(f"batched update changed {n} from {tuple(old.shape)} {old.dtype} to "
                                   f"{tuple(row.shape)} {row.dtype}")
            dst.append(old)
            src.append(row)
    torch._foreach_copy_(dst, src)
    for n in names:
        setattr(scratch, n, getattr(objs[0], n))  # the scratch must not keep the stack alive
    return scratch
