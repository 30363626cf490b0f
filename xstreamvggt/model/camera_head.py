"""Camera head: iterative pose refinement from the camera token, streamed with a KV cache.

The camera token (token 0 of the last aggregator layer) is LayerNorm-ed and refined
`num_iterations` times. Each step embeds the current pose estimate (the learned empty
pose token at step 1, then the running *pre-activation* sum of deltas), turns it into an
adaLN modulation (shift, scale, gate) of the normed camera token, runs the trunk
(transformer blocks without q/k norm or RoPE) and predicts a pose delta.

Streaming: trunk block i of stream b attends through `caches[b].camera_layers[i]`; every
refinement step appends its token there, so a stream's camera cache grows by
`num_iterations` tokens per frame and each step sees itself and all earlier steps of this
and previous frames.

Pose encoding `[..., 9]`: translation (3), quaternion x, y, z, w (4, scalar last, not
normalised), field of view height, width (2, radians, ReLU); camera-from-world, OpenCV axes.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from ..cache.base import StreamCache
from ..config import CameraHeadConfig
from .activations import activate_pose
from .layers import Block, Mlp

POSE_DIM = 9
# eps of the trunk LayerNorms (token_norm, trunk_norm and the blocks' norms).
TRUNK_NORM_EPS = 1e-5
# eps of the non-affine LayerNorm that the adaLN modulation is applied to.
ADALN_NORM_EPS = 1e-6


class CameraHead(nn.Module):
    """Predicts one pose encoding per frame; keys as the official `camera_head.*` entries."""

    def __init__(self, cfg: CameraHeadConfig) -> None:
        super().__init__()
        if cfg.pose_encoding_type != "absT_quaR_FoV":
            raise ValueError(f"unsupported pose encoding {cfg.pose_encoding_type!r} (only absT_quaR_FoV)")
        self.cfg = cfg
        dim = cfg.dim_in
        self.trunk = nn.Sequential(*[
            Block(dim, cfg.num_heads, mlp_ratio=cfg.mlp_ratio, init_values=cfg.init_values,
                  qk_norm=False, norm_eps=TRUNK_NORM_EPS, rope=None)
            for _ in range(cfg.trunk_depth)
        ])
        self.token_norm = nn.LayerNorm(dim, eps=TRUNK_NORM_EPS)
        self.trunk_norm = nn.LayerNorm(dim, eps=TRUNK_NORM_EPS)
        self.empty_pose_tokens = nn.Parameter(torch.zeros(1, 1, POSE_DIM))
        self.embed_pose = nn.Linear(POSE_DIM, dim)
        self.poseLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 3 * dim, bias=True))
        self.adaln_norm = nn.LayerNorm(dim, elementwise_affine=False, eps=ADALN_NORM_EPS)
        self.pose_branch = Mlp(dim, dim // 2, out_features=POSE_DIM)

    def forward_step(self, tokens_last_layer: Tensor, caches: Sequence[StreamCache],
                     num_iterations: int | None = None) -> list[Tensor]:
        """Poses of the current frame of B streams.

        tokens_last_layer: `[B, P, dim_in]` last aggregator layer output (token 0 = camera token).
        caches: one `StreamCache` per stream; trunk block i uses `caches[b].camera_layers[i]`,
            which gains one token per refinement step.
        num_iterations: refinement steps (default: the config's, 4).

        Returns one activated pose encoding `[B, 9]` per step; the last one is the prediction.
        """
        b = tokens_last_layer.shape[0]
        if len(caches) != b:
            raise ValueError(f"got {len(caches)} stream caches for a batch of {b}")
        depth = len(self.trunk)
        for c in caches:
            if len(c.camera_layers) != depth:
                raise ValueError(f"stream cache has {len(c.camera_layers)} camera layers, the trunk has {depth}")
        iters = self.cfg.num_iterations if num_iterations is None else int(num_iterations)
        if iters < 1:
            raise ValueError(f"num_iterations must be >= 1, got {iters}")
        layer_caches = [[c.camera_layers[i] for c in caches] for i in range(depth)]

        pose_tokens = self.token_norm(tokens_last_layer[:, :1])  # [B, 1, C]
        normed = self.adaln_norm(pose_tokens)
        raw_pose: Tensor | None = None  # running sum of deltas, before activation
        outputs = []
        for _ in range(iters):
            if raw_pose is None:
                pose_in = self.empty_pose_tokens.expand(b, 1, POSE_DIM)
            else:
                pose_in = raw_pose
            shift, scale, gate = self.poseLN_modulation(self.embed_pose(pose_in)).chunk(3, dim=-1)
            x = gate * (normed * (1 + scale) + shift) + pose_tokens
            for block, block_caches in zip(self.trunk, layer_caches):
                x = block(x, caches=block_caches)
            delta = self.pose_branch(self.trunk_norm(x))
            raw_pose = delta if raw_pose is None else raw_pose + delta
            outputs.append(activate_pose(raw_pose, self.cfg.trans_act, self.cfg.quat_act, self.cfg.fl_act)[:, 0])
        return outputs
