"""Typed cache configuration, validated once at the edge (CLI flags, gRPC open request)."""

from __future__ import annotations

import numbers
from dataclasses import dataclass

POLICIES = ("full", "xstream", "sliding", "random")
KV_BITS = (2, 4, 8, 16)
_INT_FIELDS = ("max_tokens", "pool_size", "kv_bits", "group_size", "seed")
_BOOL_FIELDS = ("quantize_camera", "fake_quant", "value_residual", "full_precision_special")


def is_integer(value: object) -> bool:
    """An int (numpy's too), not a bool, float or str: for the integer fields of configs and requests."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


@dataclass(frozen=True)
class CacheConfig:
    """How a stream's KV caches are bounded and stored.

    policy: which tokens stay (`full` keeps all; `xstream` is the paper's query-guided
        pruning; `sliding` and `random` are ablation baselines).
    max_tokens: L_max, the per-layer token budget of the bounded policies.
    pool_size: g, patch queries averaged per pooled query (xstream scoring).
    kv_bits: bits per stored K/V value; 16 stores the model dtype unquantized.
    group_size: G, quantization group (keys: G consecutive tokens per channel;
        values: G consecutive channels per token).
    quantize_camera: also quantize the camera-head trunk caches (off by default).
    seed: RNG seed of the `random` policy.
    value_residual: packed storage keeps the values of the newest (< G) tokens, whose keys wait
        in the full-precision key residual, at full precision too (KIVI's residual); counted
        in the budget.
    full_precision_special: packed storage keeps each frame's special tokens (camera +
        registers) in the model dtype instead of quantizing them (and leaves them out of
        their key group's min/max); counted in the budget. Off by default: no measured gain
        with the tiny reference weights (bench/results/int4_deviation.md, docs/cache.md).
    fake_quant: test-only; instead of storing codes, quantize-and-dequantize the whole
        cache every frame exactly like the official code (no memory saved).
    """

    policy: str = "xstream"
    max_tokens: int = 2048
    pool_size: int = 16
    kv_bits: int = 4
    group_size: int = 64
    quantize_camera: bool = False
    seed: int = 0
    fake_quant: bool = False
    value_residual: bool = True
    full_precision_special: bool = False

    def __post_init__(self) -> None:
        # types first: 64.5 tokens or "4" bits would otherwise pass the range checks and fail deep in a step
        for name in _INT_FIELDS:
            value = getattr(self, name)
            if not is_integer(value):
                raise ValueError(f"{name} must be an integer, got {value!r}")
            if not isinstance(value, int):  # e.g. numpy.int64: stored as the plain int (json, hashing)
                object.__setattr__(self, name, int(value))
        for name in _BOOL_FIELDS:
            value = getattr(self, name)
            if not isinstance(value, bool):
                raise ValueError(f"{name} must be True or False, got {value!r}")
        if self.policy not in POLICIES:
            raise ValueError(f"unknown cache policy {self.policy!r}; choose one of {', '.join(POLICIES)}")
        if self.kv_bits not in KV_BITS:
            raise ValueError(f"kv_bits must be one of {KV_BITS}, got {self.kv_bits!r}")
        if self.max_tokens < 1:
            raise ValueError(f"max_tokens must be >= 1, got {self.max_tokens}")
        if self.pool_size < 1:
            raise ValueError(f"pool_size must be >= 1, got {self.pool_size}")
        if self.group_size < 1:
            raise ValueError(f"group_size must be >= 1, got {self.group_size}")
        if self.kv_bits < 16 and self.group_size < 2:
            raise ValueError(f"group_size must be >= 2 for {self.kv_bits}-bit storage, got {self.group_size}")
        if self.fake_quant and self.kv_bits == 16:
            raise ValueError("fake_quant needs kv_bits < 16")

    @property
    def bounded(self) -> bool:
        return self.policy != "full"


# StreamVGGT as published: every token kept, stored unquantized.
FULL = CacheConfig(policy="full", kv_bits=16)
