"""Sizes of the cache tensors: the one place both the storage and the budget read them from.

Per layer and stream, with H heads, head dim D, b bits, group G, S tokens of arena
capacity and R rows of attention window (stored + current update):

- 16-bit storage: K and V `[H, R, D]` in the model dtype (attention reads them in place).
- packed storage: key codes and value codes `[H, S, D*b/8]` uint8; value scale and zero
  `[H, S, D/Gv]` float16 (Gv = min(G, D)); key scale and zero `[H, M, D]` float16 for at most
  M = max_key_groups(S, G) key groups; the key residual `[H, min(G-1, S), D]` in the model
  dtype (tokens of a not yet full key group); the key-group index (int64: the group of each
  arena slot `[S]`, size and generation of each group `[2, M]`, 4 counters), which keeps the
  group bookkeeping on the device; plus the stream's shared dequantization workspace, K and V
  `[H, R, D]` in the model dtype, sized for its largest user.
"""

from __future__ import annotations

INDEX_BYTES = 8     # int64 entries of the key-group index
INDEX_COUNTERS = 4  # quantized tokens, groups, re-quantized tokens, max generation


def max_key_groups(tokens: int, group_size: int) -> int:
    """Most key groups `tokens` quantized keys can occupy under the storage's merge rule.

    The storage merges neighbouring groups only while their combined size is <= G, and
    keeps merging until every neighbouring pair holds more than G tokens, which allows
    at most 2 * floor(T / (G + 1)) + 1 groups for T tokens (pairs (1,2), (3,4), ... each
    hold >= G + 1 tokens).
    """
    if tokens <= 0:
        return 0
    return 2 * (tokens // (group_size + 1)) + 1


def value_group(head_dim: int, group_size: int) -> int:
    """Channels per value group: G, or the whole head when the head is narrower."""
    g = min(group_size, head_dim)
    if head_dim % g:
        raise ValueError(f"head_dim {head_dim} is not a multiple of the value group size {g}")
    return g


def check_packable(head_dim: int, bits: int) -> None:
    if (head_dim * bits) % 8:
        raise ValueError(f"head_dim {head_dim} x {bits} bits does not fill whole bytes")


def dense_bytes(heads: int, head_dim: int, rows: int, dtype_bytes: int) -> int:
    """K and V `[H, rows, D]` in the model dtype (16-bit storage, or the workspace)."""
    return 2 * heads * rows * head_dim * dtype_bytes


def packed_parts(heads: int, head_dim: int, tokens: int, bits: int, group_size: int,
                 dtype_bytes: int) -> dict[str, int]:
    """Bytes of a packed layer with an arena of `tokens` tokens, by part (no workspace)."""
    if tokens <= 0:
        return {"key_codes": 0, "key_scales": 0, "key_residual": 0, "key_index": 0, "value_codes": 0,
                "value_scales": 0}
    codes = heads * tokens * head_dim * bits // 8
    groups = max_key_groups(tokens, group_size)
    return {
        "key_codes": codes,
        "key_scales": 2 * heads * groups * head_dim * 2,
        "key_residual": heads * min(group_size - 1, tokens) * head_dim * dtype_bytes,
        "key_index": INDEX_BYTES * (tokens + 2 * groups + INDEX_COUNTERS),
        "value_codes": codes,
        "value_scales": 2 * heads * tokens * (head_dim // value_group(head_dim, group_size)) * 2,
    }
