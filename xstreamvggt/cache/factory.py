"""Building a stream's caches: one `PolicyCache` (a policy over a storage) per layer."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ..config import ModelConfig
from .base import StreamCache
from .config import CacheConfig
from .layer import PolicyCache
from .policy import make_policy
from .specs import special_tokens_kept, storage_kind
from .storage import STORAGES, Storage, Workspace


@dataclass
class CompressedStreamCache(StreamCache):
    """A `StreamCache` whose packed layers share one dequantization workspace (counted in
    `nbytes`)."""

    workspace: Workspace | None = field(default=None, repr=False)

    def nbytes(self) -> int:
        ws = self.workspace.nbytes() if self.workspace is not None else 0
        return super().nbytes() + ws

    def reset(self) -> None:
        super().reset()
        if self.workspace is not None:
            self.workspace.reset()

    def state_dict(self) -> dict:
        state = super().state_dict()
        state["workspace"] = self.workspace.state_dict() if self.workspace is not None else {"numel": 0}
        return state

    def load_state_dict(self, state: dict) -> None:
        state = dict(state)
        ws = state.pop("workspace")
        super().load_state_dict(state)
        if self.workspace is not None:
            self.workspace.load_state_dict(ws)


def _storage(cache_cfg: CacheConfig, quantized: bool, ws: Workspace, device, dtype, num_special: int = 0) -> Storage:
    """The layer's storage, of the kind `specs.storage_kind` gives (the budget asks the same rule)."""
    return STORAGES[storage_kind(cache_cfg, quantized)].build(cache_cfg, device, dtype, ws,
                                                              special_tokens_kept(cache_cfg, num_special))


def build_stream_cache(model_cfg: ModelConfig, cache_cfg: CacheConfig,
                       device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> StreamCache:
    """Fresh caches for one stream: one per global layer, one per camera-trunk block.

    Global layers are stored with `cache_cfg.kv_bits`; the camera trunk only when
    `quantize_camera` is set (else 16-bit). Tensors live on `device` in `dtype` (codes uint8,
    scales float16).
    """
    agg = model_cfg.aggregator
    if cache_cfg.kv_bits < 16:
        from .sizing import check_packable, value_group

        dims = [agg.head_dim]
        if cache_cfg.quantize_camera and model_cfg.camera_head is not None:
            dims.append(model_cfg.camera_head.head_dim)
        for d in dims:
            check_packable(d, cache_cfg.kv_bits)
            value_group(d, cache_cfg.group_size)
            if cache_cfg.fake_quant and d % cache_cfg.group_size:
                # the official simulation groups values by exactly G channels (no min(G, D))
                raise ValueError(f"fake_quant needs head_dim {d} to be a multiple of group_size {cache_cfg.group_size}")
    ws = Workspace(device, dtype)

    def layer(quantized: bool, index: int, num_special: int = 0) -> PolicyCache:
        policy = make_policy(cache_cfg.policy, cache_cfg.max_tokens, cache_cfg.pool_size,
                             model_cfg.num_special_tokens, cache_cfg.seed + index)
        return PolicyCache(policy, _storage(cache_cfg, quantized, ws, device, dtype, num_special))

    n_cam = model_cfg.camera_head.trunk_depth if model_cfg.camera_head else 0
    return CompressedStreamCache(
        global_layers=[layer(True, i, model_cfg.num_special_tokens) for i in range(agg.depth)],
        camera_layers=[layer(cache_cfg.quantize_camera, agg.depth + i) for i in range(n_cam)],
        workspace=ws,
    )
