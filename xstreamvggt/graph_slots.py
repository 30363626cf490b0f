"""Bucket-owned cache slots that the CUDA-graph step replays on.

A CUDA graph replays fixed addresses. If the compiled step ran on each session's own cache tensors, every
new set of sessions in a bucket (sessions join and leave, and a batch is whichever of them have a frame
ready) would have cudagraph trees record the graph again, and keep every recording. Instead a bucket
(batch size, height, width) owns one slot per batch row: a copy of a steady stream cache, made once, its
tensors marked as static addresses. A step copies its sessions' cache state into the slots (one
multi-tensor copy), runs the graph on the slots and copies the state back, so the graph only ever sees
the slots' tensors, and each session keeps its own memory (what its budget counts). The two copies move a
session's cache bytes twice per frame: on a GPU, microseconds against a frame's milliseconds.

Only steady caches go through slots (`StreamCache.steady`: every layer has pruned twice, so their shapes
and lengths no longer change and the graph's int inputs stay the same); `CompiledStep` runs the frames
before that through the compiled step without CUDA graphs.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import torch
from torch import Tensor

from .cache.base import FrameCounter, StreamCache


def fits_slots(caches: Sequence[StreamCache]) -> bool:
    """Whether a batch can run on slots: every cache steady, and no layer calling back on a prune (the graph
    prunes the slot's layer, not the session's)."""
    return all(c.steady and all(getattr(layer, "on_prune", None) is None for layer in _layers(c)) for c in caches)


class GraphSlots:
    """The slots of every bucket seen; `run` is a `forward` for `stream_step`."""

    def __init__(self, on_new_slot: Callable[[StreamCache], Any] | None = None) -> None:
        self._slots: dict[tuple[int, int, int], list[StreamCache]] = {}
        self._on_new_slot = on_new_slot  # e.g. mark its tensors as static addresses
        self.created = 0  # slots made so far (each one is a CUDA-graph recording)

    def run(self, forward: Callable[..., Any], images: Tensor, caches: Sequence[StreamCache],
            first_frame: Sequence[bool], **kwargs: Any) -> Any:
        """`forward(images, slots, first_frame, **kwargs)` with the caches' state moved into the bucket's
        slots before and back after; the caches end up exactly as if `forward` had run on them."""
        b, _, h, w = images.shape
        slots = self._bucket((b, h, w), caches)
        _copy_state(slots, caches)
        try:
            out = forward(images, slots, first_frame, **kwargs)
        except BaseException:
            # the slots hold part of a frame: drop them, the caller fails the sessions
            self._slots.pop((b, h, w), None)
            raise
        _copy_state(caches, slots)
        for slot, cache in zip(slots, caches, strict=True):
            _hand_over(slot, cache)
        return out

    def _bucket(self, key: tuple[int, int, int], caches: Sequence[StreamCache]) -> list[StreamCache]:
        slots = self._slots.get(key)
        if slots is None:
            slots = self._slots[key] = [self._new_slot(c) for c in caches]
        for i, cache in enumerate(caches):
            if not _same_layout(slots[i], cache):  # another cache config in this row: a slot of its own
                slots[i] = self._new_slot(cache)
        return slots

    def _new_slot(self, cache: StreamCache) -> StreamCache:
        slot = copy.deepcopy(cache)
        for layer in _layers(slot):
            layer.last_prune = None
        self.created += 1
        if self._on_new_slot is not None:
            self._on_new_slot(slot)
        return slot


def _layers(cache: StreamCache) -> list[Any]:
    return [*cache.global_layers, *cache.camera_layers]


def _state_tensors(cache: StreamCache) -> Iterator[tuple[Any, str, Any]]:
    """(object, name, value) for every `STATE` entry of the cache's storages, tokens_stored (a host count,
    see `_hand_over`) left out."""
    for layer in _layers(cache):
        storage = layer.storage
        for name in type(storage).STATE:
            if not isinstance(getattr(type(storage), name, None), property):
                yield storage, name, getattr(storage, name)


def _same_layout(slot: StreamCache, cache: StreamCache) -> bool:
    """Same layers, and the same shape and dtype of every state tensor (None where the other has None)."""
    if len(_layers(slot)) != len(_layers(cache)):
        return False
    for (_, _, a), (_, _, b) in zip(_state_tensors(slot), _state_tensors(cache), strict=False):
        if isinstance(a, Tensor) != isinstance(b, Tensor) or (a is None) != (b is None):
            return False
        if isinstance(a, Tensor) and (a.shape != b.shape or a.dtype != b.dtype or a.device != b.device):
            return False
    return True


def _copy_state(dst: Sequence[StreamCache], src: Sequence[StreamCache]) -> None:
    """Every cache of `src` into the same-layout cache of `dst`: tensors copied in place (one multi-tensor
    copy), ints assigned, policies' state loaded."""
    to: list[Tensor] = []
    frm: list[Tensor] = []
    for d, s in zip(dst, src, strict=True):
        for (obj, name, mine), (_, _, theirs) in zip(_state_tensors(d), _state_tensors(s), strict=True):
            if isinstance(theirs, Tensor):
                to.append(mine)
                frm.append(theirs)
            else:
                setattr(obj, name, theirs)
        for ld, ls in zip(_layers(d), _layers(s), strict=True):
            ld.policy.load_state_dict(ls.policy.state_dict())
    if to:
        torch._foreach_copy_(to, frm)


def _hand_over(slot: StreamCache, cache: StreamCache) -> None:
    """What the step did on the host side of the slot, handed to the session's cache: this frame's counts
    (`FrameCounter`), the prune records, and the end of any host copy of the tensors just overwritten."""
    for ls, lc in zip(_layers(slot), _layers(cache), strict=True):
        for a, b in ((ls, lc), (ls.storage, lc.storage)):
            for name, counter in vars(a).items():
                if isinstance(counter, FrameCounter):
                    getattr(b, name).add(counter.this_frame)
                    counter.this_frame = 0
        if ls.last_prune is not None:
            lc.last_prune, ls.last_prune = ls.last_prune, None
        lc.storage.state_written()
