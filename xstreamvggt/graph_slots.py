"""Cache slots that the CUDA-graph step replays on: one per batch row and frame size.

A CUDA graph replays fixed addresses. If the compiled step ran on each session's own cache tensors, every
new set of sessions in a bucket (sessions join and leave, and a batch is whichever of them have a frame
ready) would have cudagraph trees record the graph again, and keep every recording. Instead each frame
size has one slot per batch row: a copy of a steady stream cache, made once, its tensors marked as
static addresses; a batch of B frames uses rows 0..B-1. A step copies its sessions' cache state into the
slots (one multi-tensor copy), runs the graph on the slots and copies the state back, so the graph only
ever sees the slots' tensors, and each session keeps its own memory (what its budget counts). The two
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
from collections.abc import Callable, Iterator, Sequence
from typing import Any, cast

import torch
from torch import Tensor

from .cache.base import FrameCounter, StreamCache
from .cache.layer import PolicyCache
from .cache.policy import PruneRecord
from .cache.state import Stateful


def _layers(cache: StreamCache) -> list[PolicyCache]:
    # slots only take steady caches, and only a PolicyCache layer is ever steady (`LayerCache.steady`)
    return cast("list[PolicyCache]", cache.layers)


class GraphReplayError(RuntimeError):
    """The step failed on the slots (a compile or capture error): the sessions' caches are untouched, so
    the caller may run the frame again without slots."""


class GraphSlots:
    """The slots of every frame size seen; `run` is a `forward` for `stream_step`.

    on_new_slot: called with each new slot (to mark its tensors as static addresses); max_bytes: most bytes
    all slots may hold (None: no limit)."""

    def __init__(self, on_new_slot: Callable[[StreamCache], Any] | None = None,
                 max_bytes: int | None = None) -> None:
        self._rows: dict[tuple[int, int], list[StreamCache]] = {}  # (H, W) -> the slot of each batch row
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
        if not all(_same_layout(slot, cache) for slot, cache in zip(rows, caches, strict=False)):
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
        _copy_state(slots, caches)
        try:
            out = forward(images, slots, first_frame, **kwargs)
        except Exception as e:
            # the slots hold part of a frame, the caches nothing of it (the next batch copies its own in)
            for slot in slots:
                _drop_frame_counts(slot)
            raise GraphReplayError(f"{type(e).__name__}: {e}") from e
        _copy_state(caches, slots)
        records: list[PruneRecord] = []
        for slot, cache in zip(slots, caches, strict=True):
            records += _hand_over(slot, cache)
        _own_rows(records)
        return out

    def _new_slot(self, cache: StreamCache) -> StreamCache:
        slot = copy.deepcopy(cache)
        for layer in _layers(slot):
            layer.last_prune = None
        self.created += 1
        self.nbytes += slot.nbytes()
        if self._on_new_slot is not None:
            self._on_new_slot(slot)
        return slot


_STATE_NAMES: dict[type[Stateful], tuple[str, ...]] = {}


def _state_names(cls: type[Stateful]) -> tuple[str, ...]:
    """A storage class's `STATE` names that slots copy: all but properties (tokens_stored, a host count:
    see `_hand_over`)."""
    names = _STATE_NAMES.get(cls)
    if names is None:
        names = _STATE_NAMES[cls] = tuple(n for n in cls.STATE if not isinstance(getattr(cls, n, None), property))
    return names


def _same_layout(slot: StreamCache, cache: StreamCache) -> bool:
    """Same layers and storage kinds, and the same shape and dtype of every state tensor (None where the
    other has None)."""
    a_layers, b_layers = _layers(slot), _layers(cache)
    if len(a_layers) != len(b_layers):
        return False
    for la, lb in zip(a_layers, b_layers, strict=True):
        sa, sb = la.storage, lb.storage
        if type(sa) is not type(sb):
            return False
        for name in _state_names(type(sa)):
            a, b = getattr(sa, name), getattr(sb, name)
            if isinstance(a, Tensor):
                if not isinstance(b, Tensor) or a.shape != b.shape or a.dtype != b.dtype:
                    return False
            elif (a is None) != (b is None) or isinstance(b, Tensor):
                return False
    return True


def _copy_state(dst: Sequence[StreamCache], src: Sequence[StreamCache]) -> None:
    """Every cache of `src` into the same-layout cache of `dst`: tensors copied in place (one multi-tensor
    copy), ints assigned, policies' state loaded."""
    to: list[Tensor] = []
    frm: list[Tensor] = []
    for d, s in zip(dst, src, strict=True):
        for ld, ls in zip(_layers(d), _layers(s), strict=True):
            sd, ss = ld.storage, ls.storage
            for name in _state_names(type(ss)):
                theirs = getattr(ss, name)
                if isinstance(theirs, Tensor):
                    to.append(getattr(sd, name))
                    frm.append(theirs)
                else:
                    setattr(sd, name, theirs)
            state = ls.policy.state_dict()
            if state:
                ld.policy.load_state_dict(state)
    if to:
        torch._foreach_copy_(to, frm)


def _own_rows(records: list[PruneRecord]) -> None:
    """Give prune records made by the graph tensors of their own: their `kept` rows are outputs of the
    graph, which its next replay overwrites, whichever sessions it runs. One copy for the batch."""
    if records:
        rows = torch.cat([r.kept for r in records]).split([r.kept.numel() for r in records])
        for r, kept in zip(records, rows, strict=True):
            r.kept = kept


def _frame_counters(layer: PolicyCache) -> Iterator[tuple[Any, str, FrameCounter]]:
    """(owner, name, counter) of every `FrameCounter` of a layer and its storage."""
    for obj in (layer, layer.storage):
        for name, value in vars(obj).items():
            if isinstance(value, FrameCounter):
                yield obj, name, value


def _drop_frame_counts(slot: StreamCache) -> None:
    for layer in _layers(slot):
        layer.last_prune = None
        for _, _, counter in _frame_counters(layer):
            counter.this_frame = 0


def _hand_over(slot: StreamCache, cache: StreamCache) -> list[PruneRecord]:
    """What the step did on the host side of the slot, handed to the session's cache: this frame's counts
    (`FrameCounter`), the prune records (returned), and the end of any host copy of the tensors just
    overwritten."""
    records = []
    for ls, lc in zip(_layers(slot), _layers(cache), strict=True):
        for owner, name, counter in _frame_counters(ls):
            getattr(lc if owner is ls else lc.storage, name).add(counter.this_frame)
            counter.this_frame = 0
        if ls.last_prune is not None:
            lc.last_prune, ls.last_prune = ls.last_prune, None
            records.append(lc.last_prune)
        lc.storage.state_written()
    return records
