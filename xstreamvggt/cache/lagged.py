"""A host copy of a small device tensor as it was at some earlier point, read without a host sync.

The packed storage keeps its bookkeeping on the device, so that a frame never waits for the GPU.
Some of its work is needed only on some updates (the key-group merge pass: on the real model's
shapes the group table is never close to full). Reading the group count to decide would
synchronise; a *lagged* copy does not: `publish` starts an asynchronous device-to-host copy at the
end of an update, and the next update `read`s it, which by then has landed (every frame copies its
outputs to the host in between). The reader uses it only as a bound that stays true as the device
value changes, and falls back to the unconditional path whenever the copy is missing, stale or still
in flight, so a late copy costs time, never correctness.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


class LaggedCopy:
    """The host value of one small tensor as of its last `publish`.

    A copy belongs to the tensor object it was published from: once the owner rebinds that attribute
    (a restored snapshot) `read` returns None. Code that writes the tensor in place (every update, a
    compiled step) must `publish` again (or `forget`) before the next `read`.
    """

    def __init__(self) -> None:
        self._src: Tensor | None = None
        self._view: np.ndarray | None = None
        self._host: Tensor | None = None          # pinned host buffer (CUDA)
        self._event: torch.cuda.Event | None = None  # marks the copy's completion (CUDA)

    def __deepcopy__(self, memo: dict) -> LaggedCopy:
        return LaggedCopy()  # a copy of the owner starts with nothing published (no shared host buffer)

    def publish(self, src: Tensor) -> None:
        """Start copying `src` (any shape, a few elements) to the host; no sync on any device."""
        kind = src.device.type
        if kind == "cpu":
            self._view, self._event = src.numpy(), None  # host memory already: read it in place
        elif kind == "cuda":
            if self._host is None or self._host.shape != src.shape or self._host.dtype != src.dtype:
                self._host = torch.empty(src.shape, dtype=src.dtype, pin_memory=True)
                self._view = self._host.numpy()
                self._event = torch.cuda.Event()
            assert self._event is not None
            self._host.copy_(src, non_blocking=True)
            self._event.record(torch.cuda.current_stream(src.device))
        else:  # other devices: no asynchronous copy here, never a value
            self.forget()
            return
        self._src = src

    def read(self, src: Tensor) -> np.ndarray | None:
        """The host copy of `src` if `src` is the tensor last published and its copy has landed, else None
        (never waits)."""
        if self._src is not src or self._view is None:
            return None
        if self._event is not None and not self._event.query():
            return None
        return self._view

    def forget(self) -> None:
        """Drop the copy: `read` returns None until the next `publish`."""
        self._src = None
