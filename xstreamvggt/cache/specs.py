"""Torch-free size rules of the cache kinds: what each policy keeps and what each storage allocates.

In the spirit of vLLM's `kv_cache_interface`: a small spec object per kind answers its own size
questions, and both the cache (`factory.py`, `storage.py`) and the memory budget (`budget.py`)
ask it, so the rules live in one place and `cache_budget` needs no torch.

- `POLICY_SPECS`: policy name -> `PolicySpec` (`max_stored(L_max, n)`: the most tokens a layer
  keeps after an update of n tokens; None = unbounded).
- `STORAGE_SPECS`: storage kind -> `StorageSpec` class (`parts(...)`: bytes of a layer's buffers
  by part, for a capacity; `workspace_bytes(...)`: the shared dequantization scratch it needs).
- `storage_kind(cache_cfg, quantized)`: the one rule for which storage a layer gets.

Capacities (the storages allocate exactly these, `storage.py`):

- bounded policy (S = max_stored(n) known at the first update): an arena of S tokens and an
  attention window of S + n rows, allocated once, at the first update;
- `full` (unbounded): capacity follows `grown_capacity`, x1.5 geometric growth (amortised O(1)
  copies per frame), for both the arena and the window (each needs u n rows after u updates).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from .sizing import dense_bytes, packed_parts

if TYPE_CHECKING:
    from .config import CacheConfig

GROWTH = 1.5  # geometric growth factor of unbounded (`full`) buffers


def grown_capacity(capacity: int, need: int) -> int:
    """Capacity after a request for `need` rows: unchanged if it fits, else max(need, ceil(1.5 cap))."""
    if need <= capacity:
        return capacity
    return max(need, math.ceil(capacity * GROWTH))


def unbounded_capacity(rows_per_update: int, updates: int) -> int:
    """Capacity of a `full` buffer whose need after update u is u * rows_per_update (u = 1..updates).

    Follows `grown_capacity` growth event by growth event (O(log updates) steps)."""
    cap, need_updates = 0, 0
    while cap < updates * rows_per_update:
        need_updates = cap // rows_per_update + 1  # the first update that does not fit
        cap = grown_capacity(cap, need_updates * rows_per_update)
    return cap


# ---- policies


@dataclass(frozen=True)
class PolicySpec:
    """How many tokens a policy keeps. `protected`: rows besides L_max that always stay, in units of
    the update size n (`xstream`/`random`: frame 0 and the current update, 2; `sliding`: 1)."""

    name: str
    protected: int | None  # None: unbounded (keeps everything)

    @property
    def bounded(self) -> bool:
        return self.protected is not None

    def max_stored(self, max_tokens: int, n_new: int) -> int | None:
        """Most tokens kept after an update of `n_new` tokens (None: unbounded)."""
        if self.protected is None:
            return None
        return max(max_tokens, self.protected * n_new)

    def stored_after(self, max_tokens: int, n_new: int, updates: int) -> int:
        """Tokens stored after `updates` updates of `n_new` tokens: min(u n, max_stored)."""
        cap = self.max_stored(max_tokens, n_new)
        return updates * n_new if cap is None else min(updates * n_new, cap)


POLICY_SPECS: dict[str, PolicySpec] = {
    "full": PolicySpec("full", None),
    "xstream": PolicySpec("xstream", 2),
    "random": PolicySpec("random", 2),
    "sliding": PolicySpec("sliding", 1),
}


def policy_spec(name: str) -> PolicySpec:
    try:
        return POLICY_SPECS[name]
    except KeyError:
        raise ValueError(f"unknown cache policy {name!r}; choose one of {', '.join(POLICY_SPECS)}") from None


# ---- storages


@dataclass(frozen=True)
class LayerCapacity:
    """What one layer's storage is sized for: `tokens` of arena (stored tokens) and `rows` of
    attention window (stored + current update); `update`: tokens per update (n)."""

    tokens: int
    rows: int
    update: int = 0


class StorageSpec:
    """Byte formula of one storage kind (per layer, per stream)."""

    kind: str = ""

    def parts(self, heads: int, head_dim: int, cap: LayerCapacity, dtype_bytes: int) -> dict[str, int]:
        """Bytes of the layer's own buffers, by part name."""
        raise NotImplementedError

    def workspace_bytes(self, heads: int, head_dim: int, cap: LayerCapacity, dtype_bytes: int) -> int:
        """Bytes of the stream's shared dequantization workspace this layer needs (0: none)."""
        return 0


@dataclass(frozen=True)
class DenseSpec(StorageSpec):
    """Unquantized K and V `[H, rows, D]` in the model dtype; attention reads them in place."""

    kind: str = "dense"

    def parts(self, heads, head_dim, cap, dtype_bytes):
        return {"kv": dense_bytes(heads, head_dim, cap.rows, dtype_bytes)}


@dataclass(frozen=True)
class SimulatedQuantSpec(DenseSpec):
    """Test-only official fake quantization: as dense (it saves no memory)."""

    kind: str = "simulated"


@dataclass(frozen=True)
class PackedSpec(StorageSpec):
    """Bit-packed codes + float16 scales (`sizing.packed_parts`) and a dense window workspace.
    `num_special`: the first tokens of each update kept at full precision (global layers: camera +
    registers; 0: none); `value_residual`: the key residual's tokens keep their values exact too."""

    bits: int = 4
    group_size: int = 64
    num_special: int = 0
    value_residual: bool = True
    kind: str = "packed"

    def parts(self, heads, head_dim, cap, dtype_bytes):
        return packed_parts(heads, head_dim, cap.tokens, self.bits, self.group_size, dtype_bytes,
                            cap.update, self.num_special, self.value_residual)

    def workspace_bytes(self, heads, head_dim, cap, dtype_bytes):
        return dense_bytes(heads, head_dim, cap.rows, dtype_bytes)


STORAGE_SPECS: dict[str, type[StorageSpec]] = {"dense": DenseSpec, "simulated": SimulatedQuantSpec,
                                               "packed": PackedSpec}


def storage_kind(cache_cfg: CacheConfig, quantized: bool) -> str:
    """Which storage a layer gets: `dense` (16-bit, or a layer that is not quantized), `simulated`
    (test-only fake quantization) or `packed`. `quantized`: the layer kind may be quantized
    (global layers always; camera-trunk blocks with `quantize_camera`)."""
    if not quantized or cache_cfg.kv_bits == 16:
        return "dense"
    return "simulated" if cache_cfg.fake_quant else "packed"


def special_tokens_kept(cache_cfg: CacheConfig, num_special: int) -> int:
    """Special tokens per update a packed layer keeps at full precision: the model's
    `num_special` (camera + registers) for a global layer when `cache_cfg.full_precision_special`,
    else 0. The camera trunk has none (pass 0)."""
    return num_special if cache_cfg.full_precision_special else 0


def storage_spec(cache_cfg: CacheConfig, quantized: bool, num_special: int = 0) -> StorageSpec:
    """The layer's storage spec; `num_special`: the layer's special tokens per update (global: the
    model's camera + register count, camera trunk: 0)."""
    kind = storage_kind(cache_cfg, quantized)
    if kind == "packed":
        return PackedSpec(bits=cache_cfg.kv_bits, group_size=cache_cfg.group_size,
                          num_special=special_tokens_kept(cache_cfg, num_special),
                          value_residual=cache_cfg.value_residual)
    return STORAGE_SPECS[kind]()


def layer_capacity(policy: str, max_tokens: int, n_new: int, updates: int | None) -> LayerCapacity:
    """Buffer capacity of a layer after `updates` updates of `n_new` tokens (None: a stream of any
    length, bounded policies only): a bounded layer holds its final size from the first update on."""
    spec = policy_spec(policy)
    if updates == 0:
        return LayerCapacity(0, 0, n_new)
    s = spec.max_stored(max_tokens, n_new)
    if s is not None:
        return LayerCapacity(s, s + n_new, n_new)
    if updates is None:
        raise ValueError("the full cache grows without bound: give max_frames")
    cap = unbounded_capacity(n_new, updates)
    return LayerCapacity(cap, cap, n_new)
