"""The per-session cache budget: a closed-form upper bound on the bytes of a stream's caches.

    cache_budget(model_cfg, cache_cfg, tokens_per_frame, dtype_bytes=2, max_frames=None)

Torch-free (the size rules are the specs of `specs.py`). For each layer kind (global layers: the
tokens of a frame per update; camera trunk: 1 token per refinement step, `num_iterations`
updates per frame) the policy spec gives the capacity the storage allocates
(`specs.layer_capacity`): a bounded policy stores at most S = max_stored(n) tokens
(`xstream`/`random`: max(L_max, 2n); `sliding`: max(L_max, n)) and allocates an arena of S
tokens and a window of S + n rows once, at the first update; `full` grows both geometrically
(x1.5) to u n rows after u updates. The layer's storage spec turns that capacity into bytes:

- dense (16-bit): K and V of the window: 2 H rows D dtype_bytes;
- packed (b bits, group G): `sizing.packed_parts(H, D, S, b, G, dtype_bytes)` (codes, float16
  scales/zeros for max_key_groups(S, G) key groups, the key residual, the group index; global
  layers also their full-precision special tokens, `sizing.special_capacity`); plus one
  dequantization workspace per stream, 2 H rows D dtype_bytes for its largest packed layer.

With `max_frames=None` (bounded policies only) the bound holds for a stream of any length; with
`max_frames=F` it is the bytes after F frames (for a bounded policy the same for every F >= 1).
The server reserves exactly `total_bytes`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from .config import CacheConfig
from .specs import layer_capacity, policy_spec, storage_spec

if TYPE_CHECKING:
    from ..config import ModelConfig


@dataclass(frozen=True)
class CacheBudget:
    """`total_bytes` and its breakdown `parts` (name -> bytes, summing to the total);
    `tokens` gives the stored-token bound per layer kind ('global', 'camera')."""

    total_bytes: int
    parts: dict[str, int]
    tokens: dict[str, int] = field(default_factory=dict)


def cache_budget(model_cfg: ModelConfig, cache_cfg: CacheConfig, tokens_per_frame: int,
                 dtype_bytes: int = 2, max_frames: int | None = None) -> CacheBudget:
    """Upper bound on one stream's cache bytes (see the module docstring).

    tokens_per_frame: aggregator tokens of one frame (`model_cfg.tokens_per_frame(H, W)`).
    dtype_bytes: bytes per element of the model dtype (2 for fp16/bf16, 4 for float32).
    max_frames: needed for `full` (ValueError without it); optional for bounded policies.
    """
    if dtype_bytes not in (2, 4):
        raise ValueError(f"dtype_bytes must be 2 (float16/bfloat16) or 4 (float32), got {dtype_bytes}")
    if tokens_per_frame < 1:
        raise ValueError(f"tokens_per_frame must be >= 1, got {tokens_per_frame}")
    if max_frames is not None and max_frames < 0:
        raise ValueError(f"max_frames must be >= 0, got {max_frames}")
    if not cache_cfg.bounded and max_frames is None:
        raise ValueError("the full cache grows without bound: give max_frames")
    if max_frames == 0:
        return CacheBudget(0, {}, {"global": 0, "camera": 0})

    parts: dict[str, int] = {}
    tokens: dict[str, int] = {}
    workspace = 0
    policy = policy_spec(cache_cfg.policy)

    def add(kind: str, layers: int, heads: int, head_dim: int, n: int, per_frame: int, quantized: bool,
            num_special: int = 0) -> None:
        nonlocal workspace
        if layers == 0:
            return
        u = None if max_frames is None else max_frames * per_frame
        cap = layer_capacity(cache_cfg.policy, cache_cfg.max_tokens, n, u)
        bound = policy.max_stored(cache_cfg.max_tokens, n)
        tokens[kind] = bound if u is None else policy.stored_after(cache_cfg.max_tokens, n, u)  # type: ignore[assignment]
        spec = storage_spec(cache_cfg, quantized, num_special)
        for name, b in spec.parts(heads, head_dim, cap, dtype_bytes).items():
            parts[f"{kind}.{name}"] = layers * b
        workspace = max(workspace, spec.workspace_bytes(heads, head_dim, cap, dtype_bytes))

    agg = model_cfg.aggregator
    add("global", agg.depth, agg.num_heads, agg.head_dim, tokens_per_frame, 1, True, model_cfg.num_special_tokens)
    cam = model_cfg.camera_head
    if cam is not None:
        add("camera", cam.trunk_depth, cam.num_heads, cam.head_dim, 1, cam.num_iterations,
            cache_cfg.quantize_camera)
    if workspace:
        parts["workspace"] = workspace
    return CacheBudget(sum(parts.values()), parts, tokens)
