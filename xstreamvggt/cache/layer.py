"""`PolicyCache`: a `LayerCache` made of a policy (which tokens stay) and a storage (how)."""

from __future__ import annotations

from collections.abc import Callable

from torch import Tensor

from .base import LayerCache
from .policy import Policy, PruneRecord
from .storage import Storage


class PolicyCache(LayerCache):
    """One layer's cache: `update` -> attention -> `after_attention` (prune, then store).

    `last_prune` holds the latest prune event (rows in, rows kept: the reference's
    `prune_T_in` / `kept_idx`), `prune_count` counts them, and `on_prune(record)` (optional)
    is called at each one.
    """

    def __init__(self, policy: Policy, storage: Storage) -> None:
        self.policy, self.storage = policy, storage
        self.on_prune: Callable[[PruneRecord], None] | None = None
        self._n: int | None = None
        self.last_prune: PruneRecord | None = None
        self.prune_count = 0

    def update(self, k: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
        if self._n is not None:
            raise RuntimeError("update called twice without after_attention")
        if k.ndim != 4 or k.shape[0] != 1 or k.shape != v.shape:
            raise ValueError(f"expected k, v [1, H, N, D] of one shape, got {list(k.shape)} and {list(v.shape)}")
        self._n = k.shape[2]
        return self.storage.window(k, v, self.policy.max_stored(self._n))

    def after_attention(self, q: Tensor) -> None:
        if self._n is None:
            raise RuntimeError("after_attention without update")
        n, self._n = self._n, None
        total = self.storage.num_tokens + n
        keep = self.policy.select(total, n, self.storage.policy_keys, q)
        if keep is not None:
            self.last_prune = PruneRecord(total, keep)
            self.prune_count += 1
            if self.on_prune is not None:
                self.on_prune(self.last_prune)
        self.storage.commit(keep)

    @property
    def num_tokens(self) -> int:
        return self.storage.num_tokens

    def nbytes(self) -> int:
        return self.storage.nbytes()

    def state_dict(self) -> dict:
        """The layer between two frames: its policy, storage and prune counters."""
        if self._n is not None:
            raise RuntimeError("cannot save a layer cache between update and after_attention")
        last = None if self.last_prune is None else {"total": self.last_prune.total,
                                                     "kept": self.last_prune.kept.detach().cpu()}
        return {"policy": self.policy.state_dict(), "storage": self.storage.state_dict(),
                "prune_count": self.prune_count, "last_prune": last}

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.storage.load_state_dict(state["storage"])
        self.prune_count = int(state["prune_count"])
        last = state["last_prune"]
        self.last_prune = None if last is None else PruneRecord(int(last["total"]), last["kept"].clone())
        self._n = None

    def reset(self) -> None:
        self.storage.reset()
        self.policy.reset()
        self._n = None
        self.last_prune = None
        self.prune_count = 0
