"""Transformer building blocks shared by the DINOv2 patch embed, the aggregator and the
camera-head trunk. Submodule names follow the official state_dict
(`norm1, attn.{qkv,q_norm,k_norm,proj}, ls1.gamma, norm2, mlp.{fc1,fc2}, ls2.gamma`).

Token layout everywhere: `[B, N, C]` (batch, tokens, channels).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, TypeVar, cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..cache.base import LayerCache
from ..cache.batching import after_attention_all, update_all
from .rope import GridPositions

F_ = TypeVar("F_", bound=Callable[..., Any])


def compile_region(fn: F_) -> F_:
    """`torch.compiler.nested_compile_region(fn)`: under torch.compile, calls of `fn` whose inputs match
    (shapes, dtypes, strides, the module's structure) reuse one compiled subgraph instead of each being
    traced, lowered and code-generated again (the 1B model's step runs 88 blocks a frame). Outside
    torch.compile the wrapper just calls `fn`, so eager outputs are unchanged."""
    region = getattr(torch.compiler, "nested_compile_region", None)  # torch >= 2.8
    return fn if region is None else cast(F_, region(fn))


class Mlp(nn.Module):
    """fc1 -> exact GELU -> fc2 (`out_features` defaults to `in_features`)."""

    def __init__(self, in_features: int, hidden_features: int, bias: bool = True,
                 out_features: int | None = None) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden_features, bias=bias)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_features, out_features or in_features, bias=bias)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class LayerScale(nn.Module):
    """Per-channel residual-branch scale `x * gamma`, gamma `[C]`."""

    def __init__(self, dim: int, init_values: float = 1e-5) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_values)))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class Attention(nn.Module):
    """Multi-head self-attention with optional per-head q/k LayerNorm, 2D RoPE and KV cache.

    Order: qkv projection -> q/k LayerNorm over head_dim -> RoPE -> attention -> proj.
    """

    def __init__(self, dim: int, num_heads: int, qkv_bias: bool = True, proj_bias: bool = True,
                 qk_norm: bool = False, norm_eps: float = 1e-5, rope: nn.Module | None = None) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=qkv_bias)
        self.q_norm = nn.LayerNorm(self.head_dim, eps=norm_eps) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim, eps=norm_eps) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim, bias=proj_bias)
        self.rope = rope

    def forward(self, x: Tensor, pos: Tensor | GridPositions | None = None,
                caches: Sequence[LayerCache] | None = None) -> Tensor:
        """`x` `[B, N, C]`, `pos` `[B, N, 2]` int or a `GridPositions` (needed when RoPE is set)
        -> `[B, N, C]`.

        Without `caches` the N tokens attend to each other (no mask). With `caches` (one
        `LayerCache` per batch element) element b's tokens attend to `caches[b]`'s stored
        tokens plus themselves: `K, V = cache.update(k_b, v_b)` for every b, one attention call
        for the batch (see `_cached_attention`), then `cache.after_attention(q_b)` (batched across the
        elements where the caches allow: `cache.batching.after_attention_all`); cache
        layouts `[1, heads, tokens, head_dim]`.
        """
        q, k, v = self.project(x, pos)
        out = F.scaled_dot_product_attention(q, k, v) if caches is None else _cached_attention(q, k, v, caches)
        return self.merge_heads(out)

    def project(self, x: Tensor, pos: Tensor | GridPositions | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """`x` `[B, N, C]` -> q, k, v `[B, heads, N, head_dim]`: the qkv projection, the q/k LayerNorms and
        RoPE (`pos` as in `forward`)."""
        B, N, C = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)  # each [B, heads, N, head_dim]
        q, k = self.q_norm(q), self.k_norm(k)
        if self.rope is not None:
            if pos is None:
                raise ValueError("this attention layer uses RoPE and needs token positions")
            q, k = self.rope(q, pos), self.rope(k, pos)
        # Under autocast the LayerNorm/RoPE outputs are float32 while v is in the compute
        # dtype; align them so the cache stores one dtype (sdpa would cast anyway).
        if q.dtype != v.dtype:
            q, k = q.to(v.dtype), k.to(v.dtype)
        return q, k, v

    def merge_heads(self, out: Tensor) -> Tensor:
        """Attention output `[B, heads, N, head_dim]` -> `[B, N, C]`, through the output projection."""
        B, _, N, _ = out.shape
        return self.proj(out.transpose(1, 2).reshape(B, N, self.num_heads * self.head_dim))


def _as(x: Tensor, dtype: torch.dtype) -> Tensor:
    return x if x.dtype == dtype else x.to(dtype)


def _cached_attention(q: Tensor, k: Tensor, v: Tensor, caches: Sequence[LayerCache]) -> Tensor:
    """Attention of `q` `[B, H, N, D]` over each element's cache window, as ONE SDPA call.

    Windows of equal length (bounded caches at steady state) are stacked; unequal ones are
    zero-padded to the longest with a key mask (padding gets zero weight); see
    `cache.batching.update_all`. One element attends to its window in place (no copy).
    """
    B = q.shape[0]
    if len(caches) != B:
        raise ValueError(f"got {len(caches)} caches for a batch of {B}")
    K, V, mask = update_all(caches, k, v)
    out = F.scaled_dot_product_attention(q, _as(K, q.dtype), _as(V, q.dtype), attn_mask=mask)
    after_attention_all(caches, q)
    return out


class Block(nn.Module):
    """Pre-norm transformer block: `x + ls1(attn(norm1(x)))`, then `x + ls2(mlp(norm2(x)))`.

    `norm_eps` is used by norm1, norm2 and the q/k norms. `init_values=None` (or 0)
    drops the LayerScales (no `gamma` keys), as the official blocks do.
    """

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, qkv_bias: bool = True,
                 proj_bias: bool = True, ffn_bias: bool = True, init_values: float | None = None,
                 qk_norm: bool = False, norm_eps: float = 1e-5, rope: nn.Module | None = None) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = Attention(dim, num_heads, qkv_bias=qkv_bias, proj_bias=proj_bias,
                              qk_norm=qk_norm, norm_eps=norm_eps, rope=rope)
        self.ls1 = LayerScale(dim, init_values) if init_values else nn.Identity()
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), bias=ffn_bias)
        self.ls2 = LayerScale(dim, init_values) if init_values else nn.Identity()

    def forward(self, x: Tensor, pos: Tensor | GridPositions | None = None,
                caches: Sequence[LayerCache] | None = None) -> Tensor:
        """`x` `[B, N, C]` -> `[B, N, C]`; `pos`/`caches` as in `Attention.forward`.

        Under torch.compile a block without caches is a nested compile region (`compile_region`): a block
        of the same shapes as one compiled before reuses its code, so the blocks' share of a compile does
        not grow with the depth. Of a block with caches the part after the attention is one; the cache
        code stays inlined in the graph (it rebinds the caches' Python attributes, a side effect a region cannot
        have; its heavy passes as regions over a scratch storage were measured and did not shorten the compile:
        docs/model.md), and so does the projection before it (its q, k, v are views of one tensor where no q/k
        norm or RoPE makes new ones, and a region's outputs must not alias)."""
        if caches is None:
            return self._uncached(x, pos)
        q, k, v = self.attn.project(self.norm1(x), pos)
        return self._after_attention(x, _cached_attention(q, k, v, caches))

    @compile_region
    def _uncached(self, x: Tensor, pos: Tensor | GridPositions | None) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), pos=pos))
        return x + self.ls2(self.mlp(self.norm2(x)))

    @compile_region
    def _after_attention(self, x: Tensor, attended: Tensor) -> Tensor:
        """`attended` `[B, heads, N, head_dim]`: the attention output for `x`'s tokens."""
        x = x + self.ls1(self.attn.merge_heads(attended))
        return x + self.ls2(self.mlp(self.norm2(x)))
