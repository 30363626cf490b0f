"""`PolicyCache`: a `LayerCache` made of a policy (which tokens stay) and a storage (how)."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from .base import FrameCounter, LayerCache
from .batching import group_equal
from .policy import Policy, PruneRecord
from .storage import Storage


def _batched(streams: int) -> bool:
    """Whether a layer's streams run their cache steps as batched passes (policies selecting together, storages
    of one layout reading and committing together, `batching.vmapped` deciding how): from 2 streams on, eagerly
    (fewer ops to launch) and under torch.compile (the cache code in the graph once for the batch)."""
    return streams >= 2


class PolicyCache(LayerCache):
    """One layer's cache: `update` -> attention -> `after_attention` (prune, then store).

    `last_prune` holds the latest prune event (rows in, rows kept: the reference's
    `prune_T_in` / `kept_idx`), `prune_count` counts them, and `on_prune(record)` (optional)
    is called at each one. Under CUDA graphs `last_prune.kept` is an output of the step's graph: read it
    before the next step, which overwrites it.
    """

    COUNTERS = ("prunes",)  # the attributes that hold a `FrameCounter` (see `Storage.COUNTERS`)

    def __init__(self, policy: Policy, storage: Storage) -> None:
        self.policy, self.storage = policy, storage
        self.on_prune: Callable[[PruneRecord], None] | None = None
        self._n: int | None = None
        self.last_prune: PruneRecord | None = None
        self.prunes = FrameCounter()

    @property
    def prune_count(self) -> int:
        """Prune events so far."""
        return self.prunes.value

    def update(self, k: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
        if self._n is not None:
            raise RuntimeError("update called twice without after_attention")
        if k.ndim != 4 or k.shape[0] != 1 or k.shape != v.shape:
            raise ValueError(f"expected k, v [1, H, N, D] of one shape, got {list(k.shape)} and {list(v.shape)}")
        self._n = k.shape[2]
        return self.storage.window(k, v, self.policy.max_stored(self._n))

    @classmethod
    def update_batch(cls, caches, k, v):
        """Streams whose storages have one `window_key` and whose policies one bound read their windows as
        one batched pass (`Storage.window_batch`), where `_batched`; otherwise one by one."""
        n = k.shape[2]
        if _batched(len(caches)):
            # compared, not hashed: under torch.compile the keys hold the caches' lengths (`group_equal`)
            keys = [c.storage.window_key(n) for c in caches]
            bounds = [c.policy.max_stored(n) for c in caches]
            if (keys[0] is not None and all(key == keys[0] for key in keys) and all(b == bounds[0] for b in bounds)
                    and all(c._n is None for c in caches)):
                for c in caches:
                    c._n = n
                K, V = type(caches[0].storage).window_batch([c.storage for c in caches], k, v, bounds[0])
                return K, V, None
        return super().update_batch(caches, k, v)

    def after_attention(self, q: Tensor) -> None:
        total, n = self._finish_update()
        self.storage.commit(self._record(total, self.policy.select(total, n, self.storage.policy_keys, q)))

    def _finish_update(self) -> tuple[int, int]:
        """(rows the policy sees, rows of this update), closing the update."""
        if self._n is None:
            raise RuntimeError("after_attention without update")
        n, self._n = self._n, None
        return self.storage.num_tokens + n, n

    def _record(self, total: int, keep: Tensor | None) -> Tensor | None:
        """Note the policy's choice (None: keep all) as a prune event; returns it."""
        if keep is not None:
            self.last_prune = PruneRecord(total, keep)
            self.prunes.add()
            if self.on_prune is not None:
                self.on_prune(self.last_prune)
        return keep

    @classmethod
    def after_attention_batch(cls, caches, qs):
        """Where `_batched`: policies of one `batch_key` select as one pass (`Policy.select_batch`), then
        storages of equal `batch_key` that keep the same number of rows commit as one batched pass
        (`Storage.commit_batch`); otherwise the streams run one by one."""
        if not _batched(len(caches)):
            return super().after_attention_batch(caches, qs)
        sizes = [c._finish_update() for c in caches]
        keeps: list[Tensor | None] = [None] * len(caches)
        # grouped by comparing keys, not hashing them: under torch.compile they hold the caches' lengths
        # (`group_equal`)
        for rows in group_equal([(c.policy.batch_key(), size) for c, size in zip(caches, sizes, strict=True)]):
            total, n = sizes[rows[0]]
            chosen = type(caches[rows[0]].policy).select_batch(
                [caches[b].policy for b in rows], total, n, [caches[b].storage.policy_keys for b in rows],
                torch.cat([qs[b] for b in rows]))
            for b, keep in zip(rows, chosen, strict=True):
                keeps[b] = caches[b]._record(total, keep)
        commit_keys: list[tuple] = []
        for b, (cache, keep) in enumerate(zip(caches, keeps, strict=True)):
            key = cache.storage.batch_key()
            # a storage without a key commits alone: ("alone", b) equals no other key
            commit_keys.append(("alone", b) if key is None else
                               (type(cache.storage), key, None if keep is None else keep.numel()))
        for rows in group_equal(commit_keys):
            storage_cls = type(caches[rows[0]].storage)
            storage_cls.commit_batch([caches[b].storage for b in rows], [keeps[b] for b in rows])

    @property
    def steady(self) -> bool:
        # the first prune brings a bounded layer to its bound; from the second on nothing changes shape
        return self.prunes.value >= 2

    @property
    def bounded(self) -> bool:
        return self.policy.spec.bounded

    def end_frame(self) -> None:
        self.prunes.end_frame()
        self.storage.end_frame()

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
        self.prunes = FrameCounter(state["prune_count"])
        last = state["last_prune"]
        self.last_prune = None if last is None else PruneRecord(int(last["total"]), last["kept"].clone())
        self._n = None

    def reset(self) -> None:
        self.storage.reset()
        self.policy.reset()
        self._n = None
        self.last_prune = None
        self.prunes = FrameCounter()
