"""The KV-cache interface the model talks to.

One `LayerCache` per attention layer per stream, in the spirit of Hugging Face's
`Cache.update`: the model hands it the current frame's keys/values and gets back
what to attend to; after attention it hands over the frame's queries so that the
policy can prune. Which tokens stay (the policy) and how they are stored (the
storage: fp16/fp32 or bit-packed low-bit codes) are separate concerns behind it.

Layouts: `[1, heads, tokens, head_dim]`; keys are already q/k-normed and
RoPE-rotated (positions are per frame, so stored keys never need re-rotation).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from torch import Tensor


class FrameCounter:
    """A host-side count (prunes, tokens stored) that a compiled step adds to without turning it into a
    graph input.

    A step adds to `this_frame`, which is 0 whenever a step starts, so the compiler sees a constant; a
    count that changed every frame would be a graph input whose every value CUDA graphs record anew.
    `end_frame`, run on the host after each step (`StreamCache.end_frame`), moves it into the total.
    """

    def __init__(self, value: int = 0) -> None:
        self.total = int(value)
        self.this_frame = 0

    @property
    def value(self) -> int:
        return self.total + self.this_frame

    def add(self, n: int = 1) -> None:
        self.this_frame += n

    def end_frame(self) -> None:
        self.total, self.this_frame = self.total + self.this_frame, 0


class LayerCache(ABC):
    """KV cache of one attention layer of one stream."""

    @abstractmethod
    def update(self, k: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
        """Add the current frame's `k`, `v` `[1, H, N, D]` and return `(K, V)` `[1, H, T + N, D]`
        to attend to: the stored tokens (dequantized if stored in low bit) followed by the
        current frame's own tokens at full precision."""

    @abstractmethod
    def after_attention(self, q: Tensor) -> None:
        """Called once per `update`, after attention, with the frame's queries `[1, H, N, D]`
        (normed and rotated). The policy prunes here and the storage commits the new tokens."""

    @classmethod
    def update_batch(cls, caches: Sequence[LayerCache], k: Tensor, v: Tensor) -> tuple[Tensor, Tensor, Tensor | None]:
        """`update` of one layer of several streams, all of this class: `k`, `v` `[B, H, N, D]` (row b:
        caches[b]'s stream) -> `(K, V, mask)`, what the batch attends to: `[B, H, T, D]` for the longest
        window T, shorter ones zero-padded and masked out by `mask` `[B, 1, 1, T]` bool (None: no padding).
        A subclass may read the windows as one batched pass; the result is the same."""
        from .batching import stack_windows

        return stack_windows([cache.update(k[b:b + 1], v[b:b + 1]) for b, cache in enumerate(caches)])

    @classmethod
    def after_attention_batch(cls, caches: Sequence[LayerCache], qs: Sequence[Tensor]) -> None:
        """`caches[b].after_attention(qs[b])` for every b: one layer of several streams, all of this
        class. A subclass may run them as one batched pass; the result is the same."""
        for cache, q in zip(caches, qs, strict=True):
            cache.after_attention(q)

    @property
    @abstractmethod
    def num_tokens(self) -> int:
        """Tokens stored after the last `after_attention` (what the next frame attends to)."""

    @property
    def steady(self) -> bool:
        """Whether the layer is at its steady state: from here on every update sees the same shapes and
        lengths (a bounded layer that has pruned twice). What CUDA-graph replay needs (`graph_slots`)."""
        return False

    @property
    def bounded(self) -> bool:
        """Whether the layer keeps at most a fixed number of tokens, so that it reaches `steady`."""
        return False

    def end_frame(self) -> None:  # noqa: B027 (a hook: most layers count nothing)
        """Called on the host after each step, outside any compiled graph: fold this frame's counts
        (`FrameCounter`)."""

    @abstractmethod
    def nbytes(self) -> int:
        """Bytes of the tensors that hold this layer's cache (codes, scales, residuals)."""

    @abstractmethod
    def reset(self) -> None:
        """Drop everything; the next `update` starts a new stream."""

    def state_dict(self) -> dict:
        """The layer's state between two frames (see `cache.state`), for snapshots."""
        raise NotImplementedError(f"{type(self).__name__} cannot be snapshotted")

    def load_state_dict(self, state: dict) -> None:
        """Put back a `state_dict()` of a layer built with the same settings."""
        raise NotImplementedError(f"{type(self).__name__} cannot be restored")


@dataclass
class StreamCache:
    """All caches of one stream: one per aggregator global-attention layer and one per
    camera-head trunk block. `frames_seen` decides the frame-0 token variant."""

    global_layers: list[LayerCache]
    camera_layers: list[LayerCache]
    frames_seen: int = 0

    def nbytes(self) -> int:
        """Total cache bytes of the stream (global layers + camera trunk)."""
        return sum(c.nbytes() for c in self.global_layers) + sum(c.nbytes() for c in self.camera_layers)

    def global_lengths(self) -> list[int]:
        return [c.num_tokens for c in self.global_layers]

    def camera_lengths(self) -> list[int]:
        return [c.num_tokens for c in self.camera_layers]

    @property
    def layers(self) -> list[LayerCache]:
        """The global layers, then the camera-trunk ones."""
        return [*self.global_layers, *self.camera_layers]

    @property
    def at_first_frame(self) -> bool:
        """The next step is the stream's first (it takes the frame-0 token variant)."""
        return self.frames_seen == 0

    @property
    def steady(self) -> bool:
        """Every layer at its steady state (`LayerCache.steady`)."""
        return self.frames_seen > 0 and all(c.steady for c in self.layers)

    @property
    def bounded(self) -> bool:
        """Every layer bounded (`LayerCache.bounded`): the stream's cache reaches `steady`, and until then its
        shapes are a function of `frames_seen` (and the frame size) alone."""
        return all(c.bounded for c in self.layers)

    def end_frame(self) -> None:
        """Close a step on the host (after the step, outside any compiled graph): `frames_seen` and the
        layers' counters advance here, so that the compiled step reads none of them."""
        self.frames_seen += 1
        for c in self.layers:
            c.end_frame()

    def reset(self) -> None:
        for c in self.layers:
            c.reset()
        self.frames_seen = 0

    def state_dict(self) -> dict:
        """Every layer's state and the frame counter (see `cache.state`)."""
        return {"frames_seen": self.frames_seen,
                "global": [c.state_dict() for c in self.global_layers],
                "camera": [c.state_dict() for c in self.camera_layers]}

    def load_state_dict(self, state: dict) -> None:
        for name, layers in (("global", self.global_layers), ("camera", self.camera_layers)):
            if len(state[name]) != len(layers):
                raise ValueError(f"the saved stream has {len(state[name])} {name} layer caches, this model "
                                 f"{len(layers)}")
            for c, s in zip(layers, state[name], strict=True):
                c.load_state_dict(s)
        self.frames_seen = int(state["frames_seen"])
