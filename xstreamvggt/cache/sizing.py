"""Sizes of the cache tensors: the one place both the storage and the budget read them from.

Per layer and stream, with H heads, head dim D, b bits, group G, S tokens of arena
capacity and R rows of attention window (stored + current update):

- 16-bit storage: K and V `[H, R, D]` in the model dtype (attention reads them in place).
- packed storage: key codes and value codes `[H, S, D*b/8]` uint8; value scale and zero
  `[H, S, D/Gv]` float16 (Gv = min(G, D)); key scale and zero `[H, M, D]` float16 for at most
  M = max_key_groups(S, G) key groups; the key residual `[H, min(G-1, S), D]` in the model
  dtype (tokens of a not yet full key group); the key-group index (int64: the group of each
  arena slot `[S]`, size and generation of each group `[2, M]`, 4 counters), which keeps the
  group bookkeeping on the device; with `value_residual` the residual tokens' values
  `[H, min(G-1, S), D]` in the model dtype too; with `num_special` > 0 (global layers: camera + register
  tokens, the first tokens of each frame) the full-precision special tokens, K and V
  `[H, C, D]` in the model dtype for C = special_capacity(S, n, num_special) of them, and a
  bool flag per arena slot `[S]` (slot holds one of them); plus the stream's shared
  dequantization workspace, K and V `[H, R, D]` in the model dtype, sized for its largest user.
"""

from __future__ import annotations

INDEX_BYTES = 8     # int64 entries of the key-group index
INDEX_COUNTERS = 4  # quantized tokens, groups, re-quantized tokens, max generation
FLAG_BYTES = 1      # bool entries of the special-token flags


def max_key_groups(tokens: int, group_size: int) -> int:
    """Most key groups `tokens` quantized keys can occupy under the storage's merge rule.

    The storage merges runs of neighbouring groups of combined size <= G (`key_groups`); once
    every neighbouring pair holds more than G tokens there are at most 2 * floor(T / (G + 1)) + 1
    groups for T tokens (pairs (1,2), (3,4), ... each hold >= G + 1 tokens).
    """
    if tokens <= 0:
        return 0
    return 2 * (tokens // (group_size + 1)) + 1


def value_group(head_dim: int, group_size: int) -> int:
    """Channels per value group: G, or the whole head when the head is narrower."""
    g = min(group_size, head_dim)
    if head_dim % g:
        raise ValueError(f"group_size {group_size} does not fit the model's head_dim {head_dim}: it must divide it "
                         f"or be at least it (e.g. {head_dim})")
    return g


def check_packable(head_dim: int, bits: int) -> None:
    if (head_dim * bits) % 8:
        raise ValueError(f"head_dim {head_dim} x {bits} bits does not fill whole bytes")


def dense_bytes(heads: int, head_dim: int, rows: int, dtype_bytes: int) -> int:
    """K and V `[H, rows, D]` in the model dtype (16-bit storage, or the workspace)."""
    return 2 * heads * rows * head_dim * dtype_bytes


def special_capacity(tokens: int, tokens_per_update: int, num_special: int) -> int:
    """Full-precision special-token slots of a packed layer with an arena of `tokens` tokens that
    receives `tokens_per_update` tokens per update, the first `num_special` of them special.

    One frame's specials for every frame's worth of arena, ns ceil(S / n) (at most S): exactly
    the protected frames (first + current) when L_max <= 2n, and room for the specials of the
    frames whose tokens the arena can hold otherwise. Specials stored while every slot is taken
    are quantized like any other token (`PackedStorage`)."""
    if tokens <= 0 or num_special <= 0 or tokens_per_update <= 0:
        return 0
    ns = min(num_special, tokens_per_update)
    return min(tokens, ns * -(-tokens // tokens_per_update))


def packed_parts(heads: int, head_dim: int, tokens: int, bits: int, group_size: int,
                 dtype_bytes: int, tokens_per_update: int = 0, num_special: int = 0,
                 value_residual: bool = False) -> dict[str, int]:
    """Bytes of a packed layer with an arena of `tokens` tokens, by part (no workspace).

    `value_residual` (the residual tokens' values, as large as `key_residual`) appears only with
    `value_residual`; `special_kv` / `special_index` (the full-precision special tokens and their
    slot flags) only when the layer keeps special tokens (`num_special` > 0 and `tokens_per_update` > 0)."""
    special = num_special > 0 and tokens_per_update > 0
    if tokens <= 0:
        empty = {"key_codes": 0, "key_scales": 0, "key_residual": 0, "key_index": 0, "value_codes": 0,
                 "value_scales": 0}
        if value_residual:
            empty["value_residual"] = 0
        return {**empty, "special_kv": 0, "special_index": 0} if special else empty
    codes = heads * tokens * head_dim * bits // 8
    groups = max_key_groups(tokens, group_size)
    residual = heads * min(group_size - 1, tokens) * head_dim * dtype_bytes
    sp = {"value_residual": residual} if value_residual else {}
    if special:
        c = special_capacity(tokens, tokens_per_update, num_special)
        sp.update(special_kv=dense_bytes(heads, head_dim, c, dtype_bytes), special_index=FLAG_BYTES * tokens)
    return {
        "key_codes": codes,
        "key_scales": 2 * heads * groups * head_dim * 2,
        "key_residual": residual,
        "key_index": INDEX_BYTES * (tokens + 2 * groups + INDEX_COUNTERS),
        "value_codes": codes,
        "value_scales": 2 * heads * tokens * (head_dim // value_group(head_dim, group_size)) * 2,
        **sp,
    }
