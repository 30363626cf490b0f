"""Cache policies: which tokens stay. Independent of how they are stored.

A policy sees, after attention, the `total` tokens of a layer (the `stored` ones followed
by the `n_new` tokens of the current update) and returns the sorted rows to keep, or
`None` to keep them all. Every policy keeps at most `max_stored(n_new)` tokens (the rule lives
in its torch-free spec, `specs.POLICY_SPECS`), which is what the storage and the memory budget
are sized from, and always keeps the current update's `n_new` rows (the storages rely on it).

Device-resident: whether to prune and how many rows stay are functions of `total` and `n_new`
only (Python ints, known in closed form per frame); which rows stay is a fixed-size index
tensor on the keys' device (no host round trip). `POLICIES` is the registry, name -> class.

Reference behaviour (shared/reference/README.md items 15-19): `xstream` prunes only when
the layer holds more than L_max tokens (after attention, so the frame that overflows
still sees everything), keeps the first N rows (frame 0), the last N rows (this update)
and the top (L_max - 2N) middle rows by the pooled-query score; if L_max < 2N only the
first and last N rows stay (2N > L_max tokens).
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor

from .specs import PolicySpec, policy_spec

KeysFn = Callable[[], Tensor]


def _rows_of_one_tensor(rows: Sequence[Tensor]) -> Tensor | None:
    """The `[B, ...]` tensor whose rows 0..B-1 are exactly `rows` (`[1, ...]` views, as a batched window
    read gives), or None when they are not (then stacking them would copy). None under torch.compile:
    dynamo cannot compare data pointers there (a graph break), and the compiler may fuse the stack away."""
    if torch.compiler.is_compiling():
        return None
    base = rows[0]._base
    if len(rows) < 2 or base is None or base.shape[0] != len(rows):
        return None
    for b, row in enumerate(rows):
        same_row = row.shape == (1, *base.shape[1:]) and row.stride() == base.stride()
        if row._base is not base or not same_row or row.data_ptr() != base[b].data_ptr():
            return None
    return base


def _row(q: Tensor, b: int) -> Tensor:
    """Stream b's queries `[1, H, N, D]` of a batch (None: a policy that reads none, in tests)."""
    return q if q is None else q[b:b + 1]


@dataclass
class PruneRecord:
    """One prune event: `total` rows went in (`prune_T_in`), `kept` (sorted, int64) stayed."""

    total: int
    kept: Tensor


class Policy:
    """Base class. Subclasses name their spec and implement `select`."""

    name: ClassVar[str] = ""

    def __init__(self, max_tokens: int) -> None:
        self.max_tokens = max_tokens
        self.spec: PolicySpec = policy_spec(self.name)

    def max_stored(self, n_new: int) -> int | None:
        """Most tokens kept after an update of `n_new` tokens (None: unbounded)."""
        return self.spec.max_stored(self.max_tokens, n_new)

    @classmethod
    def build(cls, max_tokens: int, *, pool_size: int, num_special: int, seed: int) -> Policy:
        """The policy from the cache settings (each class takes the ones it uses)."""
        return cls(max_tokens)

    def select(self, total: int, n_new: int, keys: KeysFn, q: Tensor) -> Tensor | None:
        """Rows of `[0, total)` to keep (sorted, int64), or None for all.

        keys(): `[1, H, total, D]` the keys attention just used; q: `[1, H, n_new, D]`.
        """
        raise NotImplementedError

    def batch_key(self) -> Hashable:
        """Policies of equal keys (the same rule and settings) can `select_batch` together."""
        return (type(self), self.max_tokens)

    @classmethod
    def select_batch(cls, policies: Sequence[Policy], total: int, n_new: int, keys: Sequence[KeysFn],
                     q: Tensor) -> list[Tensor | None]:
        """`policies[b].select(total, n_new, keys[b], q[b:b + 1])` for every b (one `batch_key`), `q`
        `[B, H, n_new, D]`; a subclass may compute them as one batched pass."""
        return [p.select(total, n_new, k, _row(q, b)) for b, (p, k) in enumerate(zip(policies, keys, strict=True))]

    def reset(self) -> None:
        pass

    def state_dict(self) -> dict:
        """What the policy carries from frame to frame (nothing, but for `RandomPolicy`)."""
        return {}

    def load_state_dict(self, state: dict) -> None:
        if state:
            raise ValueError(f"{type(self).__name__} has no state, got {sorted(state)}")


class FullPolicy(Policy):
    """StreamVGGT: keep everything."""

    name = "full"

    def __init__(self, max_tokens: int = 0) -> None:
        super().__init__(max_tokens)

    def select(self, total, n_new, keys, q):
        return None


class _FirstLastMiddle(Policy):
    """Keep the first and last `n_new` rows and the best-ranked middle rows up to L_max."""

    def select(self, total, n_new, keys, q):
        return self.select_batch([self], total, n_new, [keys], q)[0]

    @classmethod
    def select_batch(cls, policies, total, n_new, keys, q):
        """One pass for the batch: the rule depends on `total` and `n_new` only, the ranking is one top-k
        over `middle_scores_batch`."""
        first_policy = policies[0]
        if total <= max(first_policy.max_tokens, 2 * n_new):
            return [None] * len(policies)  # within budget, or nothing beyond the protected rows to drop
        k = max(0, first_policy.max_tokens - 2 * n_new)
        device = q.device if q is not None else None
        first = torch.arange(n_new, dtype=torch.long, device=device)
        last = torch.arange(total - n_new, total, dtype=torch.long, device=device)
        if k == 0:
            return [torch.cat([first, last])] * len(policies)
        scores = cls.middle_scores_batch(policies, total, n_new, keys, q)  # [B, total - 2 n_new]
        top = torch.topk(scores, k, dim=-1).indices.to(torch.long) + n_new
        top = torch.sort(top, dim=-1).values.to(first.device)
        b = top.shape[0]
        return list(torch.cat([first.expand(b, n_new), top, last.expand(b, n_new)], dim=1).unbind(0))

    @classmethod
    def middle_scores_batch(cls, policies: Sequence[_FirstLastMiddle], total: int, n_new: int,
                            keys: Sequence[KeysFn], q: Tensor) -> Tensor:
        """`[B, total - 2 n_new]` scores, row b: `policies[b].middle_scores(..., q[b:b + 1])`."""
        return torch.stack([p.middle_scores(total, n_new, k, _row(q, b))
                            for b, (p, k) in enumerate(zip(policies, keys, strict=True))])

    def middle_scores(self, total: int, n_new: int, keys: KeysFn, q: Tensor) -> Tensor:
        """`[total - 2 n_new]` score per middle row; the largest are kept."""
        raise NotImplementedError


class XStreamPolicy(_FirstLastMiddle):
    """XStreamVGGT's query-guided pruning (paper Sec. 3.2, README item 17).

    Pooled queries: the first `num_special` queries as they are, then the mean of each run of
    `pool_size` consecutive patch queries (a shorter last run gets its own mean); queries and
    middle keys are averaged over heads, dotted without 1/sqrt(d), and the scores averaged
    over the pooled queries.
    """

    name = "xstream"

    def __init__(self, max_tokens: int, pool_size: int = 16, num_special: int = 5) -> None:
        super().__init__(max_tokens)
        self.pool_size = pool_size
        self.num_special = num_special

    @classmethod
    def build(cls, max_tokens, *, pool_size, num_special, seed):
        return cls(max_tokens, pool_size, num_special)

    def batch_key(self):
        return (type(self), self.max_tokens, self.pool_size, self.num_special)

    def pooled_queries(self, q: Tensor) -> Tensor:
        """`[B, H, N, D]` -> `[B, P, D]` head-averaged pooled queries (float32)."""
        qh = q.float()  # [B, H, N, D]
        n_sp = min(self.num_special, qh.shape[2])
        parts = [qh[:, :, :n_sp]]
        patches = qh[:, :, n_sp:]
        g = self.pool_size
        n_full = patches.shape[2] // g
        if n_full:
            parts.append(patches[:, :, :n_full * g].reshape(*qh.shape[:2], n_full, g, qh.shape[3]).mean(dim=3))
        if patches.shape[2] % g:
            parts.append(patches[:, :, n_full * g:].mean(dim=2, keepdim=True))
        return torch.cat(parts, dim=2).mean(dim=1)

    def middle_scores(self, total, n_new, keys, q):
        return self.middle_scores_batch([self], total, n_new, [keys], q)[0]

    @classmethod
    def middle_scores_batch(cls, policies, total, n_new, keys, q):
        """The batch's scores as one pass (the streams share pool size and special count: one `batch_key`)."""
        qbar = policies[0].pooled_queries(q)  # [B, P, D]
        windows = [k() for k in keys]  # [1, H, total, D] each
        batch = _rows_of_one_tensor(windows)
        if batch is not None:  # windows read as one batch: average them in place
            kbar = batch[:, :, n_new:total - n_new].float().mean(dim=1)  # [B, M, D]
        else:  # the streams' own windows: average each (no batch copy of the windows)
            means = [w[0, :, n_new:total - n_new].float().mean(dim=0) for w in windows]
            kbar = means[0][None] if len(means) == 1 else torch.stack(means)
        return (qbar @ kbar.transpose(1, 2)).mean(dim=1)


class RandomPolicy(_FirstLastMiddle):
    """Ablation: like `xstream` but the middle rows are drawn uniformly at random (seeded).

    The generator lives on the host (reproducible across devices); its draws are copied over."""

    name = "random"

    def __init__(self, max_tokens: int, seed: int = 0) -> None:
        super().__init__(max_tokens)
        self.seed = seed
        self.reset()

    @classmethod
    def build(cls, max_tokens, *, pool_size, num_special, seed):
        return cls(max_tokens, seed)

    def reset(self) -> None:
        self._gen = torch.Generator().manual_seed(self.seed)

    def state_dict(self) -> dict:
        return {"generator": self._gen.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self._gen.set_state(state["generator"])

    def middle_scores(self, total, n_new, keys, q):
        scores = torch.rand(total - 2 * n_new, generator=self._gen)
        return scores if q is None else scores.to(q.device)


class SlidingPolicy(Policy):
    """Ablation: the most recent max(L_max, n_new) tokens (the current update always stays)."""

    name = "sliding"

    def select(self, total, n_new, keys, q):
        keep = max(self.max_tokens, n_new)
        if total <= keep:
            return None
        return torch.arange(total - keep, total, dtype=torch.long, device=q.device if q is not None else None)


# The policy registry: CacheConfig name -> class (each class's spec holds its size rule).
POLICIES: dict[str, type[Policy]] = {"full": FullPolicy, "xstream": XStreamPolicy, "sliding": SlidingPolicy,
                                     "random": RandomPolicy}


def make_policy(name: str, max_tokens: int, pool_size: int = 16, num_special: int = 5, seed: int = 0) -> Policy:
    """Policy by its CacheConfig name."""
    cls = POLICIES.get(name)
    if cls is None:
        raise ValueError(f"unknown cache policy {name!r}")
    return cls.build(max_tokens, pool_size=pool_size, num_special=num_special, seed=seed)


def max_stored_tokens(name: str, max_tokens: int, n_new: int) -> int | None:
    """`max_stored` of a policy by name, without building it (used by the budget)."""
    return policy_spec(name).max_stored(max_tokens, n_new)
