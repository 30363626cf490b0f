"""Cache storage: how a layer's kept tokens are held. Independent of the policy.

A storage holds `num_tokens` tokens. Per update it is used in three steps:

1. `window(k, v, bound) -> (K, V)` `[1, H, T + N, D]`: the stored tokens (dequantized where
   packed) followed by the current update's own `k`, `v` at full precision. `bound` is the
   policy's max_stored(N) (None: unbounded).
2. `policy_keys()`: the keys a policy scores (what attention just used).
3. `commit(keep)`: keep the rows `keep` (sorted, over the T + N window; None = all; the last N
   rows, the current update, are always among them) and store the new tokens.

Static shapes: a bounded storage allocates its buffers once, at the first update, at the size
its spec gives (`specs.layer_capacity`: S = bound tokens, S + N window rows) and never again; an
unbounded one (`full`) grows them x1.5 (`specs.grown_capacity`; amortised O(1) copies per frame).
`num_tokens` is a Python int and a pure function of the frame count; everything that depends
on which tokens were kept (packed key groups) lives in device tensors, so a steady-state
update makes no host round trip. `nbytes()` is what the tensors occupy.

`STORAGES` is the registry, kind (`specs.storage_kind`) -> class.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Sequence
from typing import TYPE_CHECKING, ClassVar

import torch
from torch import Tensor

from . import batching, key_groups, quant
from .base import FrameCounter
from .batching import batched_read, batched_update
from .lagged import LaggedCopy
from .sizing import check_packable, max_key_groups, special_capacity, value_group
from .specs import grown_capacity
from .state import Stateful

if TYPE_CHECKING:
    from .config import CacheConfig


class Workspace:
    """Dequantization scratch shared by every packed layer of one stream.

    Layers run one after the other, so one buffer (sized for the largest window capacity) serves
    them all; a layer holds it from `window` to `commit`, and another layer taking it in
    between is a bug that raises instead of corrupting attention.
    """

    def __init__(self, device: torch.device | str, dtype: torch.dtype) -> None:
        self.device, self.dtype = torch.device(device), dtype
        self.buf: Tensor | None = None
        self.owner: object | None = None

    def acquire(self, owner: object, heads: int, rows: int, head_dim: int,
                capacity_rows: int | None = None) -> tuple[Tensor, Tensor]:
        """K and V views `[1, heads, rows, head_dim]` (contiguous); the buffer is sized for
        `capacity_rows` (default `rows`), the owner's window capacity, and never shrinks."""
        if self.owner is not None and self.owner is not owner:
            raise RuntimeError("cache workspace still held by another layer: call after_attention "
                               "before the next layer's update")
        n = heads * rows * head_dim
        cap = heads * max(rows, capacity_rows or 0) * head_dim
        if self.buf is None or self.buf.numel() < 2 * cap:
            # grow to the owner's capacity at once (not only when its rows outgrow the buffer), so the
            # bytes equal the budget's workspace from the first frame; the old contents are not needed
            self.buf = None
            self.buf = torch.empty(2 * cap, device=self.device, dtype=self.dtype)
        self.owner = owner
        return (self.buf[:n].view(1, heads, rows, head_dim), self.buf[n:2 * n].view(1, heads, rows, head_dim))

    def release(self, owner: object) -> None:
        if self.owner is owner:
            self.owner = None

    def nbytes(self) -> int:
        return 0 if self.buf is None else self.buf.numel() * self.buf.element_size()

    def reset(self) -> None:
        self.buf, self.owner = None, None

    def state_dict(self) -> dict:
        """Only the scratch size (its contents are rewritten before each use)."""
        return {"numel": 0 if self.buf is None else self.buf.numel()}

    def load_state_dict(self, state: dict) -> None:
        n = int(state["numel"])
        self.buf = torch.empty(n, device=self.device, dtype=self.dtype) if n else None
        self.owner = None


class Storage(Stateful):
    """Interface; see the module docstring. `STATE`: see `state.Stateful`. `TENSORS`: the names in `STATE`
    that hold a tensor (or None); the others hold ints or None. `COUNTERS`: the attributes that hold a
    `FrameCounter`. `graph_slots` copies state by these names."""

    TENSORS: ClassVar[tuple[str, ...]] = ()
    COUNTERS: ClassVar[tuple[str, ...]] = ()
    num_tokens: int

    @classmethod
    def build(cls, cache_cfg: CacheConfig, device: torch.device | str, dtype: torch.dtype,
              workspace: Workspace, num_special: int = 0) -> Storage:
        """The storage from the cache settings (each kind takes the ones it uses). `num_special`:
        full-precision special tokens at the start of each update (`specs.special_tokens_kept`)."""
        raise NotImplementedError

    def window(self, k: Tensor, v: Tensor, bound: int | None = None) -> tuple[Tensor, Tensor]:
        raise NotImplementedError

    def policy_keys(self) -> Tensor:
        raise NotImplementedError

    def commit(self, keep: Tensor | None) -> None:
        raise NotImplementedError

    def window_key(self, n: int) -> Hashable | None:
        """Storages of one layer of several streams whose keys for an update of `n` tokens are equal (not
        None) can `window_batch` together; None: this one reads its window alone."""
        return None

    @classmethod
    def window_batch(cls, storages: Sequence[Storage], k: Tensor, v: Tensor,
                     bound: int | None) -> tuple[Tensor, Tensor]:
        """The windows of several streams of one `window_key`, `k`, `v` `[B, H, N, D]` (row b: storages[b])
        -> `(K, V)` `[B, H, T + N, D]`, equal to their `window`s stacked."""
        windows = [s.window(k[b:b + 1], v[b:b + 1], bound) for b, s in enumerate(storages)]
        return torch.cat([K for K, _ in windows]), torch.cat([V for _, V in windows])

    def batch_key(self) -> Hashable | None:
        """Storages of one layer of several streams whose keys are equal (not None) can `commit_batch`
        together; None: this one commits alone."""
        return None

    @classmethod
    def commit_batch(cls, storages: Sequence[Storage], keeps: Sequence[Tensor | None]) -> None:
        """`storages[b].commit(keeps[b])` for every b (all of one `batch_key`); a subclass may run them
        as one batched pass with the same result."""
        for storage, keep in zip(storages, keeps, strict=True):
            storage.commit(keep)

    def end_frame(self) -> None:
        """Fold this frame's host counts (see `LayerCache.end_frame`); most storages keep none."""

    def state_written(self) -> None:
        """Called after the state tensors were written in place from outside this storage's own steps
        (`graph_slots`): drop anything derived from their old values."""

    def nbytes(self) -> int:
        raise NotImplementedError

    def reset(self) -> None:
        raise NotImplementedError


def _capacity(current: int, need: int, bound: int | None, rows_over_bound: int) -> int:
    """Rows to allocate: a bounded layer its final size (`bound + rows_over_bound`) at once, an
    unbounded one geometric growth."""
    if bound is not None:
        return max(need, bound + rows_over_bound, current)
    return grown_capacity(current, need)


def _resized(buf: Tensor | None, rows: int, dim: int, shape_fn: Callable[[int], tuple[int, ...]],
             device: torch.device, dtype: torch.dtype) -> Tensor:
    """`buf` with exactly `rows` along `dim`, its old contents copied to the front."""
    if buf is not None and buf.shape[dim] == rows:
        return buf
    new = torch.zeros(shape_fn(rows), device=device, dtype=dtype)
    if buf is not None:
        keep = min(rows, buf.shape[dim])
        new.narrow(dim, 0, keep).copy_(buf.narrow(dim, 0, keep))
    return new


class DenseStorage(Storage):
    """Unquantized K/V in the model dtype, `[1, H, rows, D]` each; attention reads them in place."""

    STATE = ("k", "v", "num_tokens", "_rows")
    TENSORS = ("k", "v")

    def __init__(self, device: torch.device | str, dtype: torch.dtype) -> None:
        self.device, self.dtype = torch.device(device), dtype
        self.reset()

    @classmethod
    def build(cls, cache_cfg, device, dtype, workspace, num_special=0):
        return cls(device, dtype)

    def reset(self) -> None:
        self.k: Tensor | None = None
        self.v: Tensor | None = None
        self.num_tokens = 0
        self._rows = 0

    @property
    def cap(self) -> int:
        """Window rows allocated."""
        return 0 if self.k is None else self.k.shape[2]

    def window(self, k, v, bound=None):
        _, h, n, d = k.shape
        t = self.num_tokens
        rows = t + n
        if rows > self.cap:
            cap = _capacity(self.cap, rows, bound, n)
            shape = lambda r: (1, h, r, d)  # noqa: E731
            self.k = _resized(self.k, cap, 2, shape, self.device, self.dtype)
            self.v = _resized(self.v, cap, 2, shape, self.device, self.dtype)
        assert self.k is not None and self.v is not None
        self.k.narrow(2, t, n).copy_(k)
        self.v.narrow(2, t, n).copy_(v)
        self._rows = rows
        return self.k.narrow(2, 0, rows), self.v.narrow(2, 0, rows)

    def policy_keys(self):
        assert self.k is not None
        return self.k.narrow(2, 0, self._rows)

    def commit(self, keep):
        if keep is None:
            self.num_tokens = self._rows
            return
        assert self.k is not None and self.v is not None
        m = keep.numel()
        self.k.narrow(2, 0, m).copy_(self.k.index_select(2, keep))
        self.v.narrow(2, 0, m).copy_(self.v.index_select(2, keep))
        self.num_tokens = m

    def nbytes(self):
        return sum(t.numel() * t.element_size() for t in (self.k, self.v) if t is not None)


class SimulatedQuantStorage(DenseStorage):
    """Test-only: the official code's fake quantization (README items 21-23).

    After attention the whole window (stored rows included, so they are quantized again
    every frame) is quantized and dequantized in float32, then pruned; the policy scores the
    fake-quantized keys. Saves no memory; exists to check against `outputs_prune_quant.npz`.
    """

    def __init__(self, device, dtype, bits: int, group_size: int) -> None:
        super().__init__(device, dtype)
        self.bits, self.group_size = bits, group_size
        self._fq: tuple[Tensor, Tensor] | None = None

    @classmethod
    def build(cls, cache_cfg, device, dtype, workspace, num_special=0):
        return cls(device, dtype, cache_cfg.kv_bits, cache_cfg.group_size)

    def _fake(self) -> tuple[Tensor, Tensor]:
        if self._fq is None:
            assert self.k is not None and self.v is not None
            k, v = self.k[:, :, :self._rows], self.v[:, :, :self._rows]
            self._fq = (quant.fake_quantize_official(k, self.bits, self.group_size, per_channel=True),
                        quant.fake_quantize_official(v, self.bits, self.group_size, per_channel=False))
        return self._fq

    def policy_keys(self):
        return self._fake()[0]

    def load_state_dict(self, state):
        super().load_state_dict(state)
        self._fq = None

    def commit(self, keep):
        fk, fv = self._fake()
        self._fq = None
        assert self.k is not None and self.v is not None
        self.k[:, :, :self._rows].copy_(fk)
        self.v[:, :, :self._rows].copy_(fv)
        super().commit(keep)


class PackedStorage(Storage):
    """Low-bit K/V: codes bit-packed into uint8, scales and zero-points in float16.

    Keys: per channel over groups of <= G consecutive stored tokens (`[H, M, D]` scale and zero
    for at most M = max_key_groups(S, G) groups). New keys wait in a full-precision residual
    (< G tokens, the newest ones) until G of them fill a group, so no group's min/max ever sees
    padding. Values: per token over groups of Gv = min(G, D) channels, quantized as soon as
    they are stored; with `value_residual` (default) the residual tokens' values also stay at full
    precision (`vres`, beside `kres`), as in KIVI, so a token is read back exactly until its key group
    fills (the codes are written anyway and read once it leaves the residual).

    Each token is quantized once, from full precision, when stored. Pruning removes code rows
    but leaves the survivors' codes and their group's scale/zero untouched: a group may end up
    with fewer than G members, and nothing is re-quantized. Re-quantization happens only in one
    case: when the key-group table would exceed its fixed capacity M, runs of neighbouring groups
    with combined size <= G are merged: their tokens are dequantized and quantized again with the
    merged group's min/max. Only as many runs as needed are merged, those whose tokens have been
    re-quantized the fewest times first (then the smaller, then the earlier); `key_groups` states
    the rule and why room always exists. Bound: every merge of k groups removes k - 1 and
    re-quantizes <= G tokens, and every group is created holding G fresh tokens, so re-quantizations
    of tokens <= tokens stored: on average at most one per stored token over the whole stream
    (the official simulation re-quantizes every token every frame).

    Device-resident bookkeeping (no host round trip per update): the arena slot order is the
    token order, quantized keys first, then the residual; `gid[s]` is the key group of slot s,
    `gtab` `[2, M]` the size and generation of each group, `ctr` = (quantized tokens, groups,
    re-quantized tokens, max generation). Eviction and merges are fixed-shape gathers, scatters
    and masks; the merges of an update are one fixed-shape pass (a no-op when none is needed), whatever
    their number, skipped when the previous update's counters (copied to the host without a sync,
    `lagged.LaggedCopy`) show that none can be needed. `requant_events`, `tokens_stored`, `max_generation`, `groups`,
    `nres` and `num_quantized` report the state (reading them syncs; they are for tests).

    Special tokens (`num_special` > 0, global layers): the first `num_special` tokens of each
    update (a frame's camera + register tokens, which the camera head reads and every query
    attends to) are kept bit-exact in the model dtype, `spk`/`spv` `[H, C, D]` in token order,
    for C = `sizing.special_capacity` of them; `spflag[s]` marks an arena slot whose K/V are
    read from there. Their codes are still written (values as usual, keys with their group's
    scale) but never read, and they are left out of their key group's min/max (and of a merge's),
    so an outlier special token does not widen the range of the patch tokens beside it. A special
    token stored while all C slots are taken (possible only when pruning keeps more than a
    frame's worth of specials per frame's worth of arena) is quantized like any other token.
    """

    def __init__(self, device, dtype, bits: int, group_size: int, workspace: Workspace,
                 num_special: int = 0, value_residual: bool = True) -> None:
        if bits not in (2, 4, 8):
            raise ValueError(f"packed storage supports 2, 4 or 8 bits, got {bits}")
        self.device, self.dtype = torch.device(device), dtype
        self.bits, self.G = bits, group_size
        self.num_special = num_special
        self.value_residual = value_residual
        self.ws = workspace
        self.reset()

    @classmethod
    def build(cls, cache_cfg, device, dtype, workspace, num_special=0):
        return cls(device, dtype, cache_cfg.kv_bits, cache_cfg.group_size, workspace, num_special,
                   cache_cfg.value_residual)

    STATE = ("kcodes", "kscale", "kzero", "kres", "vcodes", "vscale", "vzero", "vres", "spk", "spv", "spflag",
             "gid", "gtab", "ctr", "cap", "_wcap", "spcap", "num_tokens", "tokens_stored", "_h", "_d", "_n")
    # every tensor of the state (None until allocated; vres and the special-token ones may stay None)
    TENSORS = ("kcodes", "kscale", "kzero", "kres", "gid", "gtab", "ctr", "vcodes", "vscale", "vzero", "vres",
               "spk", "spv", "spflag")
    COUNTERS = ("_stored_count",)

    # ---- state
    def reset(self) -> None:
        self.kcodes: Tensor | None = None
        self.kscale: Tensor | None = None
        self.kzero: Tensor | None = None
        self.kres: Tensor | None = None
        self.vres: Tensor | None = None  # [H, R, D] model dtype: values of the key residual's tokens
        self.vcodes: Tensor | None = None
        self.vscale: Tensor | None = None
        self.vzero: Tensor | None = None
        self.gid: Tensor | None = None   # [S] int64 key group of each arena slot
        self.gtab: Tensor | None = None  # [2, M] int64 size, generation of each key group
        self.ctr: Tensor | None = None   # [4] int64 quantized tokens, groups, re-quantized tokens, max gen
        self.spk: Tensor | None = None   # [H, C, D] model dtype: full-precision special keys, token order
        self.spv: Tensor | None = None   # [H, C, D] model dtype: their values
        self.spflag: Tensor | None = None  # [S] bool: the slot's K/V are in spk/spv (False past num_tokens)
        self.spcap = 0                   # C, special-token slots
        self.cap = 0                     # token capacity of the arenas
        self._wcap = 0                   # window rows the workspace is sized for
        self.num_tokens = 0              # stored tokens (quantized keys + residual)
        self._stored_count = FrameCounter()  # tokens ever stored (`tokens_stored`)
        self._h = self._d = self._n = 0
        self._win: tuple[Tensor, Tensor] | None = None
        self._c: list[Tensor] = []  # the counters during commit
        self._ranges: dict[int, Tensor] = {}  # n -> arange(n) on the device (constants, not cache state)
        self._ctr_seen = LaggedCopy()  # `ctr` after the last update, on the host (see `_may_need_merge`)

    def load_state_dict(self, state):
        super().load_state_dict(state)
        self._win, self._c = None, []  # scratch of a step in flight
        self.ws.release(self)

    @property
    def tokens_stored(self) -> int:
        """Tokens stored since the stream began (evicted ones included)."""
        return self._stored_count.value

    @tokens_stored.setter
    def tokens_stored(self, n: int) -> None:  # a restored snapshot
        self._stored_count = FrameCounter(n)

    def end_frame(self) -> None:
        self._stored_count.end_frame()

    def state_written(self) -> None:
        self._ctr_seen.forget()

    def _range(self, n: int) -> Tensor:
        if torch.compiler.is_compiling():
            # a constant of the graph; filling the dict inside it would guard on the dict, and a cache
            # whose dict was empty when traced (a new CUDA-graph slot, a restored session) would recompile
            return torch.arange(n, device=self.device)
        r = self._ranges.get(n)
        if r is None:
            r = self._ranges[n] = torch.arange(n, device=self.device)
        return r

    def _tensors(self) -> tuple[Tensor | None, ...]:
        return tuple(getattr(self, n) for n in self.TENSORS)

    def nbytes(self):
        return sum(t.numel() * t.element_size() for t in self._tensors() if t is not None)

    def _counter(self, i: int) -> int:
        return 0 if self.ctr is None else int(self.ctr[i])

    @property
    def num_quantized(self) -> int:
        return self._counter(0)

    @property
    def nres(self) -> int:
        """Tokens in the key residual (the newest ones)."""
        return self.num_tokens - self.num_quantized

    @property
    def groups(self) -> list[int]:
        """Key group sizes, in token order."""
        if self.gtab is None:
            return []
        return self.gtab[0, :self._counter(1)].tolist()

    @property
    def num_special_stored(self) -> int:
        """Stored tokens held at full precision in `spk`/`spv`."""
        return 0 if self.spflag is None else int(self.spflag[:self.num_tokens].sum())

    @property
    def requant_events(self) -> int:
        return self._counter(2)

    @property
    def max_generation(self) -> int:
        return self._counter(3)

    # ---- helpers
    def _dequant_values(self, t: int) -> Tensor:
        assert self.vcodes is not None and self.vscale is not None and self.vzero is not None
        codes = quant.unpack(self.vcodes[:, :t], self.bits)  # [H, t, D]
        h, _, d = codes.shape
        gv = value_group(d, self.G)
        x = quant.dequantize(codes.view(h, t, d // gv, gv), self.vscale[:, :t, :, None],
                             self.vzero[:, :t, :, None], torch.float32)
        return x.view(h, t, d)

    def _ensure_capacity(self, tokens: int, bound: int | None, n: int) -> None:
        """Arenas for `tokens` tokens (`n` per update): a bounded layer allocates `bound` once,
        `full` grows x1.5."""
        if tokens <= self.cap:
            return
        cap = _capacity(self.cap, tokens, bound, 0)
        h, d, G, bits = self._h, self._d, self.G, self.bits
        gv = value_group(d, G)
        dev, u8, f16, i64 = self.device, torch.uint8, torch.float16, torch.long
        m = max_key_groups(cap, G)
        self.kcodes = _resized(self.kcodes, cap, 1, lambda r: (h, r, d * bits // 8), dev, u8)
        self.vcodes = _resized(self.vcodes, cap, 1, lambda r: (h, r, d * bits // 8), dev, u8)
        self.vscale = _resized(self.vscale, cap, 1, lambda r: (h, r, d // gv), dev, f16)
        self.vzero = _resized(self.vzero, cap, 1, lambda r: (h, r, d // gv), dev, f16)
        self.kscale = _resized(self.kscale, m, 1, lambda r: (h, r, d), dev, f16)
        self.kzero = _resized(self.kzero, m, 1, lambda r: (h, r, d), dev, f16)
        self.kres = _resized(self.kres, min(G - 1, cap), 1, lambda r: (h, r, d), dev, self.dtype)
        if self.value_residual:
            self.vres = _resized(self.vres, min(G - 1, cap), 1, lambda r: (h, r, d), dev, self.dtype)
        self.gid = _resized(self.gid, cap, 0, lambda r: (r,), dev, i64)
        self.gtab = _resized(self.gtab, m, 1, lambda r: (2, r), dev, i64)
        if self.ctr is None:
            self.ctr = torch.zeros(4, device=dev, dtype=i64)
        if self.num_special:
            c = special_capacity(cap, n, self.num_special)
            self.spk = _resized(self.spk, c, 1, lambda r: (h, r, d), dev, self.dtype)
            self.spv = _resized(self.spv, c, 1, lambda r: (h, r, d), dev, self.dtype)
            self.spflag = _resized(self.spflag, cap, 0, lambda r: (r,), dev, torch.bool)
            self.spcap = c
        self.cap = cap

    # ---- the three steps
    def window(self, k, v, bound=None):
        _, h, n, d = k.shape
        t = self._prepare(h, n, d, bound)
        K, V = self.ws.acquire(self, h, t + n, d, self._wcap)
        if t:
            K[0, :, :t], V[0, :, :t] = self._stored(t)
        K[0, :, t:] = k[0]
        V[0, :, t:] = v[0]
        self._n = n
        self._win = (K, V)
        return K, V

    def _prepare(self, h: int, n: int, d: int, bound: int | None) -> int:
        """Check the layout on the first update and size the arenas for this one; returns the stored tokens."""
        if self._h == 0:
            check_packable(d, self.bits)
            value_group(d, self.G)
            self._h, self._d = h, d
        t = self.num_tokens
        self._ensure_capacity(t + n if bound is None else min(t + n, bound), bound, n)
        self._wcap = _capacity(self._wcap, t + n, bound, n)
        return t

    def _stored(self, t: int) -> tuple[Tensor, Tensor]:
        """The `t` stored tokens' K, V `[H, t, D]` float32 (the model-dtype ones exact): codes dequantized,
        the residual's and the special tokens' read as they are. Reads only tensors in `TENSORS`."""
        assert self.kcodes is not None and self.kscale is not None and self.kzero is not None
        assert self.kres is not None and self.gid is not None and self.ctr is not None
        nq = self.ctr[0]
        gid = self.gid[:t]
        keys = quant.dequantize(quant.unpack(self.kcodes[:, :t], self.bits), self.kscale.index_select(1, gid),
                                self.kzero.index_select(1, gid), torch.float32)
        slots = self._range(t)
        rslot = (slots - nq).clamp(0, self.kres.shape[1] - 1)
        quantized = (slots < nq)[None, :, None]
        keys = torch.where(quantized, keys, self.kres.index_select(1, rslot))
        values = self._dequant_values(t)
        if self.vres is not None:
            values = torch.where(quantized, values, self.vres.index_select(1, rslot))
        if self.spcap:
            keys, values = self._read_special(keys, values, t)
        return keys, values

    def _read_special(self, keys: Tensor, values: Tensor, t: int) -> tuple[Tensor, Tensor]:
        """`keys`, `values` `[H, t, D]` with the full-precision special tokens' rows replaced by their exact K/V."""
        assert self.spflag is not None and self.spk is not None and self.spv is not None
        flag = self.spflag[:t]
        idx = (torch.cumsum(flag, 0) - 1).clamp(0, self.spcap - 1)  # slot -> its row of spk/spv
        m = flag[None, :, None]
        return (torch.where(m, self.spk.index_select(1, idx), keys),
                torch.where(m, self.spv.index_select(1, idx), values))

    @classmethod
    def window_batch(cls, storages, k, v, bound):
        """`window` of several streams of one `window_key` (`k`, `v` `[B, H, N, D]`, row b for storages[b])
        as one vmapped read: `(K, V)` `[B, H, T + N, D]`, bit-identical to the B windows stacked. The
        windows are rows of that batch tensor instead of each stream's workspace, so attention reads them
        without another copy. Where `batching.vmapped` says no, the streams read one by one."""
        if not batching.vmapped(len(storages)):
            return super().window_batch(storages, k, v, bound)
        _, h, n, d = k.shape
        t = [s._prepare(h, n, d, bound) for s in storages][0]
        first = storages[0]
        if t:
            names = [name for name in cls.TENSORS if getattr(first, name) is not None]
            keys, values = batched_read(storages, names, lambda s: s._stored(t))
            K = torch.cat([keys.to(first.dtype), k.to(first.dtype)], dim=2)
            V = torch.cat([values.to(first.dtype), v.to(first.dtype)], dim=2)
        else:
            K, V = k.to(first.dtype), v.to(first.dtype)
        for b, s in enumerate(storages):
            s._n = n
            s._win = (K[b:b + 1], V[b:b + 1])
        return K, V

    def window_key(self, n: int) -> Hashable | None:
        """Storages of equal window keys (not None) can `window_batch` an update of `n` tokens together."""
        if self.ctr is None or self._win is not None:
            return None
        return self._layout_key(n)

    def _layout_key(self, n: int) -> Hashable:
        """What streams must share to run an update of `n` tokens as one batched pass: settings, lengths
        and every state tensor's shape."""
        shapes = tuple(None if t is None else tuple(t.shape) for t in self._tensors())
        return (self.bits, self.G, self.num_special, self.value_residual, self.dtype, self.device, self.num_tokens,
                n, self.cap, self.spcap, shapes)

    def policy_keys(self):
        assert self._win is not None
        return self._win[0]

    def commit(self, keep):
        k, v = self._new_tokens()
        self._store(keep, k, v, self._may_need_merge())  # reads the window: release it only afterwards
        self._stored_count.add(self._n)
        self._publish_counters()
        self._release()

    def _may_need_merge(self) -> bool:
        """False only when this update's new key groups surely fit the table without a merge pass: the group
        count after the previous update (`ctr`, copied to the host then, no sync now) plus the most groups
        one update can add is at most the table's size. Eviction only removes groups, so that count bounds
        this update's. True whenever the copy is not there (first update, restored snapshot, compiled step,
        copy still in flight) and under `torch.compile` (one graph for every update)."""
        if torch.compiler.is_compiling():
            self._ctr_seen.forget()  # a compiled step changes the counters unseen
            return True
        if self.gtab is None or self.kres is None or self.ctr is None:
            return True
        seen = self._ctr_seen.read(self.ctr)
        if seen is None:
            return True
        return int(seen[1]) + self._most_new_groups(self._n) > self.gtab.shape[1]

    def _most_new_groups(self, n: int) -> int:
        """The most key groups an update of `n` tokens quantizes: whole groups of G among the residual's
        rows and the `n` new ones."""
        assert self.kres is not None
        return (self.kres.shape[1] + n) // self.G

    def _publish_counters(self) -> None:
        """Start the host copy of the counters this update left, for the next one's `_may_need_merge`."""
        if not torch.compiler.is_compiling() and self.ctr is not None:
            self._ctr_seen.publish(self.ctr)

    def _new_tokens(self) -> tuple[Tensor, Tensor]:
        """The current update's K, V `[H, N, D]`: the window's last N rows."""
        assert self._win is not None
        K, V = self._win
        t = self.num_tokens
        return K[0, :, t:], V[0, :, t:]

    def _release(self) -> None:
        self._win = None
        self.ws.release(self)

    def _store(self, keep: Tensor | None, k: Tensor, v: Tensor, merge: bool = True) -> None:
        """Evict to the stored rows of `keep` and append the update's `k`, `v` `[H, N, D]`; `merge`: run the
        key-group merge pass (False only where it surely merges nothing: `_may_need_merge`). Touches only
        the tensors in `TENSORS` and Python ints that depend on the frame count alone, so that
        `commit_batch` can run it for several streams at once."""
        t, n = self.num_tokens, self._n
        assert self.ctr is not None
        # the counters as 0-d tensors while this update changes them, stored back as one tensor
        self._c = list(self.ctr.unbind())
        if keep is not None:
            old = keep.numel() - n  # the policy keeps the whole current update
            if old < t:
                self._evict(keep[:old])
        self._append(k, v, merge)
        # in place, like every cache tensor a step changes: under CUDA graphs a buffer the step rebound to
        # a new tensor would be an output of its graph, overwritten by the next replay
        self.ctr.copy_(torch.stack(self._c))
        self._c = []

    def batch_key(self):
        if self._win is None or self.ctr is None:
            return None
        return self._layout_key(self._n)

    @classmethod
    def commit_batch(cls, storages, keeps):
        """The streams' updates as one vmapped `_store` (`batching.batched_update`): the ops dispatch once
        for the batch; bit-identical to committing them one by one, which they do where `batching.vmapped` says no."""
        if not batching.vmapped(len(storages)):
            return super().commit_batch(storages, keeps)
        first = storages[0]
        names = [n for n in cls.TENSORS if getattr(first, n) is not None]
        new = [s._new_tokens() for s in storages]
        args = [torch.stack([k for k, _ in new]), torch.stack([v for _, v in new])]
        if keeps[0] is not None:  # all or none prune (one batch key, one policy size rule)
            args.append(torch.stack([keep for keep in keeps if keep is not None]))

        merge = any(s._may_need_merge() for s in storages)  # one pass for all: skipped only if no one needs it

        def store(s: PackedStorage, k: Tensor, v: Tensor, *keep: Tensor) -> None:
            s._store(keep[0] if keep else None, k, v, merge)

        batched_update(storages, names, store, args)
        for s in storages:
            s.num_tokens = first.num_tokens  # `_store` ran once, on the first
            s._stored_count.add(first._n)
            s._publish_counters()  # `ctr` was written in place
            s._release()

    # ---- eviction: drop rows, keep everyone else's codes and scales as they are
    def _evict(self, old: Tensor) -> None:
        """Keep the stored rows `old` (sorted, `[m]` int64 on the device)."""
        assert self.kcodes is not None and self.kscale is not None and self.kzero is not None
        assert self.kres is not None and self.gid is not None and self.gtab is not None and self.ctr is not None
        assert self.vcodes is not None and self.vscale is not None and self.vzero is not None
        m = old.numel()
        M, R = self.gtab.shape[1], self.kres.shape[1]
        dev = self.device
        if m == 0:
            self.gtab.zero_()
            self._c[0], self._c[1] = self._c[0] * 0, self._c[1] * 0
            if self.spflag is not None:
                self.spflag.zero_()
            self.num_tokens = 0
            return
        if self.spcap:
            self._evict_special(old)
        nq = self._c[0]
        is_q = old < nq  # sorted: the quantized survivors come first, then the residual ones
        nq2 = is_q.sum()
        # the residual survivors, old[nq2:], keep their order at the front of the residual
        src = old.index_select(0, (nq2 + self._range(R)).clamp(max=m - 1))
        rsrc = (src - nq).clamp(0, R - 1)
        self.kres.copy_(self.kres.index_select(1, rsrc))
        if self.vres is not None:
            self.vres.copy_(self.vres.index_select(1, rsrc))
        self.kcodes[:, :m] = self.kcodes.index_select(1, old)
        g_old = self.gid.index_select(0, old)
        # groups that lost every member leave the table; the others keep their order
        count = torch.zeros(M, device=dev, dtype=torch.long).scatter_add(0, g_old, is_q.long())
        alive = count > 0
        ng2 = alive.sum()
        order = torch.sort(alive.logical_not().to(torch.int32), stable=True).indices
        self.kscale.copy_(self.kscale.index_select(1, order))
        self.kzero.copy_(self.kzero.index_select(1, order))
        live = self._range(M) < ng2
        self.gtab.copy_(torch.where(live, torch.stack([count, self.gtab[1]]).index_select(1, order), 0))
        new_id = torch.cumsum(alive, 0) - 1
        self.gid[:m] = torch.where(is_q, new_id.index_select(0, g_old), 0)
        self.vcodes[:, :m] = self.vcodes.index_select(1, old)
        self.vscale[:, :m] = self.vscale.index_select(1, old)
        self.vzero[:, :m] = self.vzero.index_select(1, old)
        self._c[0], self._c[1] = nq2, ng2
        self.num_tokens = m

    def _evict_special(self, old: Tensor) -> None:
        """Compact `spk`/`spv` to the surviving special tokens (token order) and move the flags
        with their slots."""
        assert self.spflag is not None and self.spk is not None and self.spv is not None
        m, C = old.numel(), self.spcap
        idx = torch.cumsum(self.spflag, 0) - 1  # slot -> its row of spk/spv (where flagged)
        kept = self.spflag.index_select(0, old)  # [m]
        # the survivors' positions in `old`, flagged ones first (in order), padded to C rows
        first = torch.sort(kept.logical_not().to(torch.int32), stable=True).indices
        src = idx.index_select(0, old.index_select(0, first.index_select(0, self._range(C).clamp(max=m - 1))))
        src = src.clamp(0, C - 1)  # rows past the survivors hold garbage, never read
        self.spk.copy_(self.spk.index_select(1, src))
        self.spv.copy_(self.spv.index_select(1, src))
        self.spflag[:m] = kept
        self.spflag[m:] = False

    def _append_special(self, k: Tensor, v: Tensor, t: int) -> None:
        """Give the update's special tokens (its first `num_special`) free full-precision slots,
        in order, while there are any; flag their arena slots t, t + 1, ..."""
        assert self.spflag is not None and self.spk is not None and self.spv is not None
        ns, C = min(self.num_special, k.shape[1]), self.spcap
        used = self.spflag[:t].sum()
        rel = self._range(C) - used
        put = ((rel >= 0) & (rel < ns))[None, :, None]
        rel = rel.clamp(0, ns - 1)
        self.spk.copy_(torch.where(put, k[:, :ns].to(self.dtype).index_select(1, rel), self.spk))
        self.spv.copy_(torch.where(put, v[:, :ns].to(self.dtype).index_select(1, rel), self.spv))
        self.spflag[t:t + ns] = self._range(ns) < C - used

    # ---- append: values now, keys in whole groups of G (the rest waits in the residual)
    def _append(self, k: Tensor, v: Tensor, merge: bool = True) -> None:
        assert self.kcodes is not None and self.kscale is not None and self.kzero is not None
        assert self.kres is not None and self.gid is not None and self.gtab is not None and self.ctr is not None
        assert self.vcodes is not None and self.vscale is not None and self.vzero is not None
        h, n, d = k.shape
        G, bits = self.G, self.bits
        t = self.num_tokens
        gv = value_group(d, G)
        codes, scale, zero = quant.quantize(v.reshape(h, n, d // gv, gv), bits, dim=-1)
        self.vcodes[:, t:t + n] = quant.pack(codes.view(h, n, d), bits)
        self.vscale[:, t:t + n] = scale[..., 0]
        self.vzero[:, t:t + n] = zero[..., 0]
        if self.spcap:
            self._append_special(k, v, t)

        # pending keys: the residual's nres valid rows, then the new ones, moved to the front
        R = self.kres.shape[1]
        nq, ng = self._c[0], self._c[1]
        nres = t - nq
        P = R + n
        j = self._range(P)
        order = torch.where(j < nres, j, j - nres + R).clamp(max=P - 1)
        pending = torch.cat([self.kres, k.to(self.dtype)], dim=1).index_select(1, order)
        pending_v = None
        if self.vres is not None:
            pending_v = torch.cat([self.vres, v.to(self.dtype)], dim=1).index_select(1, order)
        f = (nres + n) // G  # whole groups to quantize now (device); at most fmax
        fmax = self._most_new_groups(n)
        first: Tensor | int = 0  # pending rows quantized now
        if fmax:
            M = self.gtab.shape[1]
            if merge:
                self._merge_to_fit(f)
            ng = self._c[1]
            blocks = pending[:, :fmax * G].reshape(h, fmax, G, d)
            if self.spcap:
                assert self.spflag is not None
                exact = self.spflag.index_select(0, (nq + self._range(fmax * G)).clamp(max=self.cap - 1))
                blocks = _fill_non_members(blocks, exact.logical_not().view(1, fmax, G, 1), dim=2)
            codes, scale, zero = quant.quantize(blocks, bits, dim=2)
            packed = quant.pack(codes.reshape(h, fmax * G, d), bits)
            rel = self._range(self.cap) - nq
            put = (rel >= 0) & (rel < f * G)
            rel = rel.clamp(0, fmax * G - 1)
            self.kcodes.copy_(torch.where(put[None, :, None], packed.index_select(1, rel), self.kcodes))
            self.gid.copy_(torch.where(put, ng + rel // G, self.gid))
            pos = self._range(M) - ng
            new = (pos >= 0) & (pos < f)
            pos = pos.clamp(0, fmax - 1)
            self.kscale.copy_(torch.where(new[None, :, None], scale[:, :, 0].index_select(1, pos), self.kscale))
            self.kzero.copy_(torch.where(new[None, :, None], zero[:, :, 0].index_select(1, pos), self.kzero))
            self.gtab.copy_(torch.stack([torch.where(new, G, self.gtab[0]), torch.where(new, 0, self.gtab[1])]))
            first = f * G
            nq, ng = nq + first, ng + f
        rest = (first + self._range(R)).clamp(max=P - 1)
        self.kres.copy_(pending.index_select(1, rest))
        if self.vres is not None and pending_v is not None:
            self.vres.copy_(pending_v.index_select(1, rest))
        self._c[0], self._c[1] = nq, ng
        self.num_tokens = t + n

    def _merge_to_fit(self, f: Tensor) -> None:
        """Merge key groups so that `f` (0-d) new ones fit the table, re-quantizing the merged tokens with
        their merged group's min/max; a no-op when they already fit. One fixed-shape pass whatever the
        number of merges (`key_groups.merge_plan`), no host round trip."""
        assert self.kcodes is not None and self.kscale is not None and self.kzero is not None
        assert self.gid is not None and self.gtab is not None
        M, S, h, d = self.gtab.shape[1], self.cap, self._h, self._d
        if M < 2:
            return  # one group: nothing to merge (and never needed)
        nq, ng = self._c[0], self._c[1]
        plan = key_groups.merge_plan(self.gtab, ng, ng + f - M, self.G)
        gid = self.gid
        quantized = self._range(S) < nq
        redo = quantized & plan.merged.index_select(0, gid)  # [S] slots re-quantized now
        run = plan.run.index_select(0, gid)                   # [S] their merged group
        x = quant.dequantize(quant.unpack(self.kcodes, self.bits), self.kscale.index_select(1, gid),
                             self.kzero.index_select(1, gid), torch.float32)  # [H, S, D]
        member = redo
        if self.spcap:
            assert self.spflag is not None
            member = redo & self.spflag.logical_not()  # exact specials have no say in the range
        into = torch.where(member, run, M)[None, :, None].expand(h, S, d)  # M: a discarded row
        lo = torch.full((h, M + 1, d), torch.inf, device=self.device).scatter_reduce(1, into, x, "amin")[:, :M]
        hi = torch.full((h, M + 1, d), -torch.inf, device=self.device).scatter_reduce(1, into, x, "amax")[:, :M]
        lo, hi = torch.where(torch.isfinite(lo), lo, 0), torch.where(torch.isfinite(hi), hi, 0)
        scale, zero = quant.scale_zero(lo, hi, self.bits)  # [H, M, D] per merged group (run)
        codes = quant.encode(x, scale.index_select(1, run), zero.index_select(1, run), self.bits)
        self.kcodes.copy_(torch.where(redo[None, :, None], quant.pack(codes, self.bits), self.kcodes))
        # the table: a merged run's entry takes the new scale/zero, the others move to their new index
        src = plan.src
        fresh = plan.merged.index_select(0, src)[None, :, None]
        run_of = plan.run.index_select(0, src)
        self.kscale.copy_(torch.where(fresh, scale.index_select(1, run_of), self.kscale.index_select(1, src)))
        self.kzero.copy_(torch.where(fresh, zero.index_select(1, run_of), self.kzero.index_select(1, src)))
        self.gtab.copy_(plan.table)
        self.gid.copy_(torch.where(quantized, plan.new_id.index_select(0, gid), gid))
        self._c[1] = plan.ng
        self._c[2] = self._c[2] + redo.sum()
        self._c[3] = torch.maximum(self._c[3], plan.top_generation)


def _fill_non_members(x: Tensor, member: Tensor, dim: int) -> Tensor:
    """`x` with non-members replaced by the members' minimum along `dim` (0 where a group has no
    member), so a min/max quantizer over `dim` sees exactly the members' range."""
    lo = torch.where(member, x, torch.inf).amin(dim=dim, keepdim=True)
    lo = torch.where(torch.isfinite(lo), lo, 0)
    return torch.where(member, x, lo)


# The storage registry: kind (specs.storage_kind) -> class.
STORAGES: dict[str, type[Storage]] = {"dense": DenseStorage, "simulated": SimulatedQuantStorage,
                                      "packed": PackedStorage}
