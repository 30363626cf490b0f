"""Cache slots that the CUDA-graph step replays on: one per batch row and frame size.

A CUDA graph replays fixed addresses. If the compiled step ran on each session's own cache tensors, every
new set of sessions in a bucket (sessions join and leave, and a batch is whichever of them have a frame
ready) would have cudagraph trees record the graph again, and keep every recording. Instead each frame
size has one slot per batch row: a copy of a steady stream cache, made once, its tensors marked as
static addresses; a batch of B frames uses rows 0..B-1. A step copies its sessions' cache state into the
slots (one multi-tensor copy per dtype), runs the graph on the slots and copies the state back, so the
graph only ever sees the slots' tensors, and each session keeps its own memory (what its budget counts). The two
copies move a session's cache bytes twice per frame: on a GPU, microseconds against a frame's
milliseconds. The slots themselves hold one cache per row (the server reserves
`max_batch_size` x the default session's cache budget for them and passes it as `max_bytes`).

Only steady caches go through slots (`StreamCache.steady`: every layer has pruned twice, so their shapes
and lengths no longer change and the graph's int inputs stay the same), and only where a row's slot has
the cache's layout (or can be made within `max_bytes`); `CompiledStep` runs the other batches through
the compiled step without CUDA graphs, and so every batch once a step on the slots has failed
(`GraphReplayError`: the sessions' caches are untouched until the step is done).
"""

from __future__ import annotations

import copy
import operator
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, cast

import torch
from torch import Tensor

from .cache.base import FrameCounter, StreamCache
from .cache.layer import PolicyCache
from .cache.policy import PruneRecord
from .cache.storage import Storage


def _layers(cache: StreamCache) -> list[PolicyCache]:
    # slots only take steady caches, and only a PolicyCache layer is ever steady (`LayerCache.steady`)
    return cast("list[PolicyCache]", cache.layers)


class GraphReplayError(RuntimeError):
    """The step failed on the slots (a compile or capture error): the sessions' caches are untouched, so
    the caller may run the frame again without slots. A `torch.OutOfMemoryError` is raised as itself."""


class GraphSlots:
    """The slots of every frame size seen; `run` is a `forward` for `stream_step`.

    on_new_slot: called with each new slot (to mark its tensors as static addresses); max_bytes: most bytes
    all slots may hold (None: no limit)."""

    def __init__(self, on_new_slot: Callable[[StreamCache], Any] | None = None,
                 max_bytes: int | None = None) -> None:
        self._rows: dict[tuple[int, int], list[_Slot]] = {}  # (H, W) -> the slot of each batch row
        self._on_new_slot = on_new_slot
        self.max_bytes = max_bytes
        self.nbytes = 0   # held by all slots
        self.created = 0  # slots made so far

    def accepts(self, frame_hw: tuple[int, int], caches: Sequence[StreamCache]) -> bool:
        """Whether a batch of `frame_hw` (H, W) frames can run on slots: every cache steady, none calling back
        on a prune (the graph prunes the slot's layer, not the session's), and for every row a slot of the
        cache's layout, or room to make one within `max_bytes`."""
        if not all(c.steady and all(layer.on_prune is None for layer in _layers(c))
                   for c in caches):
            return False
        rows = self._rows.get(frame_hw, [])
        if not all(slot.layout == _layout(cache) for slot, cache in zip(rows, caches, strict=False)):
            return False
        more = sum(c.nbytes() for c in caches[len(rows):])
        return self.max_bytes is None or self.nbytes + more <= self.max_bytes

    def run(self, forward: Callable[..., Any], images: Tensor, caches: Sequence[StreamCache],
            first_frame: Sequence[bool], **kwargs: Any) -> Any:
        """`forward(images, slots, first_frame, **kwargs)` with the caches' state moved into the slots of
        rows 0..B-1 before and back after (the batch must be `accepts`ed); the caches end up exactly as if
        `forward` had run on them."""
        frame_hw = (int(images.shape[-2]), int(images.shape[-1]))
        rows = self._rows.setdefault(frame_hw, [])
        for cache in caches[len(rows):]:
            rows.append(self._new_slot(cache))
        slots = rows[:len(caches)]
        # the sessions' tensors, gathered once: the step runs on the slots and leaves them alone
        pairs = _tensor_pairs(slots, caches)
        for mine, theirs in pairs:
            torch._foreach_copy_(mine, theirs)
        for slot, cache in zip(slots, caches, strict=True):
            _copy_values(slot.cache, cache)
        try:
            out = forward(images, [s.cache for s in slots], first_frame, **kwargs)
            for slot in slots:
                slot.check_in_place()
        except Exception as e:
            # the slots hold part of a frame, the caches nothing of it (the next batch copies its own in)
            for slot in slots:
                _drop_frame_counts(slot.cache)
            if isinstance(e, torch.OutOfMemoryError):
                # the device was full, not the slot path broken: the caller fails this batch, as an eager
                # step's OOM would, and the next one replays again (turning CUDA graphs off for good would
                # slow every later batch, and a rerun without slots would meet the same full device)
                raise
            raise GraphReplayError(f"{type(e).__name__}: {e}") from e
        for mine, theirs in pairs:
            torch._foreach_copy_(theirs, mine)
        for slot, cache in zip(slots, caches, strict=True):
            _copy_values(cache, slot.cache)
        records: list[PruneRecord] = []
        for slot, cache in zip(slots, caches, strict=True):
            records += _hand_over(slot.cache, cache)
        _own_rows(records)
        return out

    def _new_slot(self, cache: StreamCache) -> _Slot:
        slot = copy.deepcopy(cache)
        for layer in _layers(slot):
            layer.last_prune = None
        self.created += 1
        self.nbytes += slot.nbytes()
        if self._on_new_slot is not None:
            self._on_new_slot(slot)
        return _Slot(slot)


@dataclass(frozen=True)
class _Fields:
    """How slots read the state of one storage class from an instance's `__dict__`: its tensors (a tuple
    in `TENSORS` order, None where unallocated) and the names and values of the rest of `STATE` that they
    assign (ints and None; not properties: `tokens_stored` is a host count, see `_hand_over`)."""

    tensors: Callable[[dict[str, Any]], tuple[Any, ...]]
    value_names: tuple[str, ...]
    values: Callable[[dict[str, Any]], tuple[Any, ...]]


def _picker(keys: Sequence[Any]) -> Callable[[Any], tuple[Any, ...]]:
    """`x -> tuple(x[k] for k in keys)` (x: a dict or a sequence), as one C call where there are two keys or
    more."""
    if len(keys) >= 2:
        return operator.itemgetter(*keys)
    return lambda x: tuple(x[k] for k in keys)


_FIELDS: dict[type[Storage], _Fields] = {}


def _fields(cls: type[Storage]) -> _Fields:
    fields = _FIELDS.get(cls)
    if fields is None:
        if not set(cls.TENSORS) <= set(cls.STATE):
            raise TypeError(f"{cls.__name__}.TENSORS names attributes outside its STATE")
        values = tuple(n for n in cls.STATE
                       if n not in cls.TENSORS and not isinstance(getattr(cls, n, None), property))
        fields = _FIELDS[cls] = _Fields(_picker(cls.TENSORS), values, _picker(values))
    return fields


# A stream cache's layout: per layer its storage class and the shape and dtype of each state tensor (None
# where it has none). Slots and caches of one layout copy into each other tensor by tensor.
Layout = tuple[tuple[type, tuple[tuple[torch.Size, torch.dtype] | None, ...]], ...]


def _layout(cache: StreamCache) -> Layout:
    out = []
    for layer in _layers(cache):
        storage = layer.storage
        tensors = _fields(type(storage)).tensors(storage.__dict__)
        out.append((type(storage), tuple(None if t is None else (t.shape, t.dtype) for t in tensors)))
    return tuple(out)


class _Slot:
    """One batch row's slot: a copy of a steady stream cache, its layout, and its state tensors (the static
    addresses the graph reads), which nothing rebinds (`check_in_place`).

    The copies go dtype by dtype: CUDA's multi-tensor copy takes its fast route (a few kernels for any number
    of tensors) only for lists of one dtype, and launches one kernel per tensor otherwise, which for the 1B
    model's 28 INT4 layers would be about 270 launches a session per copy."""

    def __init__(self, cache: StreamCache) -> None:
        self.cache = cache
        self.layout = _layout(cache)
        self.tensors = _cache_tensors(cache)
        rows: dict[torch.dtype, list[int]] = {}
        for i, t in enumerate(self.tensors):
            rows.setdefault(t.dtype, []).append(i)
        # per dtype: which of a same-layout cache's `_cache_tensors` it takes, and this slot's tensors of it
        self.by_dtype = {}
        for dtype, idx in rows.items():
            pick = _picker(idx)
            self.by_dtype[dtype] = (pick, pick(self.tensors))

    def check_in_place(self) -> None:
        """Raise if the step rebound a slot tensor instead of writing it in place: the graph would no longer
        read the addresses it was recorded with, nor the copies below the state the step left."""
        if not all(map(operator.is_, _cache_tensors(self.cache), self.tensors)):
            raise RuntimeError("the step rebound a cache tensor of a CUDA-graph slot instead of writing it in place")


def _cache_tensors(cache: StreamCache) -> list[Tensor]:
    """The cache's state tensors, layer by layer in `TENSORS` order, the unallocated ones left out."""
    out: list[Tensor] = []
    for layer in _layers(cache):
        out += [t for t in _fields(type(layer.storage)).tensors(layer.storage.__dict__) if t is not None]
    return out


def _copy_values(dst: StreamCache, src: StreamCache) -> None:
    """The int state and the policies' state of `src` into `dst` (same layout)."""
    for ld, ls in zip(_layers(dst), _layers(src), strict=True):
        fields = _fields(type(ls.storage))
        ld.storage.__dict__.update(zip(fields.value_names, fields.values(ls.storage.__dict__), strict=True))
        state = ls.policy.state_dict()
        if state:
            ld.policy.load_state_dict(state)


def _tensor_pairs(slots: Sequence[_Slot], caches: Sequence[StreamCache]) -> list[tuple[list[Tensor], list[Tensor]]]:
    """(slot tensors, cache tensors) of the whole batch, one pair of lists per dtype: one multi-tensor copy
    each, into the slots before the step and back after."""
    pairs: dict[torch.dtype, tuple[list[Tensor], list[Tensor]]] = {}
    for slot, cache in zip(slots, caches, strict=True):
        theirs = _cache_tensors(cache)
        for dtype, (pick, mine) in slot.by_dtype.items():
            to, frm = pairs.setdefault(dtype, ([], []))
            to += mine
            frm += pick(theirs)
    return list(pairs.values())


def _own_rows(records: list[PruneRecord]) -> None:
    """Give prune records made by the graph tensors of their own: their `kept` rows are outputs of the
    graph, which its next replay overwrites, whichever sessions it runs. One copy for the batch."""
    if records:
        rows = torch.cat([r.kept for r in records]).split([r.kept.numel() for r in records])
        for r, kept in zip(records, rows, strict=True):
            r.kept = kept


def _frame_counters(layer: PolicyCache) -> Iterator[FrameCounter]:
    """Every `FrameCounter` of a layer and its storage (`COUNTERS`), in a fixed order."""
    for name in layer.COUNTERS:
        yield getattr(layer, name)
    storage = layer.storage
    for name in storage.COUNTERS:
        yield getattr(storage, name)


def _drop_frame_counts(slot: StreamCache) -> None:
    for layer in _layers(slot):
        layer.last_prune = None
        for counter in _frame_counters(layer):
            counter.this_frame = 0


def _hand_over(slot: StreamCache, cache: StreamCache) -> list[PruneRecord]:
    """What the step did on the host side of the slot, handed to the session's cache: this frame's counts
    (`FrameCounter`), the prune records (returned), and the end of any host copy of the tensors just
    overwritten."""
    records = []
    for ls, lc in zip(_layers(slot), _layers(cache), strict=True):
        for mine, theirs in zip(_frame_counters(ls), _frame_counters(lc), strict=True):
            theirs.add(mine.this_frame)
            mine.this_frame = 0
        if ls.last_prune is not None:
            lc.last_prune, ls.last_prune = ls.last_prune, None
            records.append(lc.last_prune)
        lc.storage.state_written()
    return records
