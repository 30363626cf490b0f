"""StreamVGGT aggregator: DINOv2 patch tokens + camera/register tokens, then L pairs of
frame attention (within the frame) and global attention (over the stream's KV cache).

Streaming only: every call processes one new frame per stream. Key names follow the
official `aggregator.*` state_dict entries.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from ..cache.base import StreamCache
from ..config import ModelConfig
from .dinov2 import DinoVisionTransformer
from .layers import Block
from .rope import GridPositions, RotaryPositionEmbedding2D

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
AGGREGATOR_NORM_EPS = 1e-5
ATTENTION_KINDS = ("frame", "global")


class Aggregator(nn.Module):
    """Alternating frame/global attention over a stream of frames.

    Parameters: `camera_token [1, 2, 1, C]` and `register_token [1, 2, R, C]` (variant 0
    for a stream's first frame, variant 1 for every later one), `patch_embed` (DINOv2),
    `frame_blocks.N`, `global_blocks.N`.
    """

    _resnet_mean: torch.Tensor  # [1, 3, 1, 1] buffers (non-persistent)
    _resnet_std: torch.Tensor

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        a = cfg.aggregator
        unknown = set(a.aa_order) - set(ATTENTION_KINDS)
        if unknown or not a.aa_order:
            raise ValueError(f"aa_order must name 'frame'/'global' blocks, got {a.aa_order}")
        if a.depth % a.aa_block_size:
            raise ValueError(f"depth {a.depth} is not a multiple of aa_block_size {a.aa_block_size}")
        if cfg.dino.embed_dim != a.embed_dim:
            raise ValueError(f"DINO embed_dim {cfg.dino.embed_dim} != aggregator embed_dim {a.embed_dim}")
        self.cfg = cfg
        self.patch_size = cfg.patch_size
        self.depth = a.depth
        self.aa_order = tuple(a.aa_order)
        self.aa_block_size = a.aa_block_size
        self.patch_start_idx = cfg.num_special_tokens  # camera + registers

        C = a.embed_dim
        self.camera_token = nn.Parameter(torch.zeros(1, 2, 1, C))
        self.register_token = nn.Parameter(torch.zeros(1, 2, a.num_register_tokens, C))
        self.patch_embed = DinoVisionTransformer(cfg.dino)
        self.rope = RotaryPositionEmbedding2D(a.rope_freq) if a.rope_freq > 0 else None

        def make_block() -> Block:
            return Block(C, a.num_heads, a.mlp_ratio, qkv_bias=a.qkv_bias, proj_bias=a.proj_bias,
                         ffn_bias=a.ffn_bias, init_values=a.init_values, qk_norm=a.qk_norm,
                         norm_eps=AGGREGATOR_NORM_EPS, rope=self.rope)

        self.frame_blocks = nn.ModuleList(make_block() for _ in range(a.depth))
        self.global_blocks = nn.ModuleList(make_block() for _ in range(a.depth))
        self.register_buffer("_resnet_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("_resnet_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def _check_images(self, images: Tensor, num_caches: int) -> None:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be [B, 3, H, W], got shape {tuple(images.shape)}")
        H, W = images.shape[-2:]
        if H % self.patch_size or W % self.patch_size or H == 0 or W == 0:
            raise ValueError(f"image size {H}x{W} is not a positive multiple of the patch size {self.patch_size}")
        if num_caches != images.shape[0]:
            raise ValueError(f"got {num_caches} stream caches for a batch of {images.shape[0]} frames")

    def _special_tokens(self, first_frame: Sequence[bool], dtype: torch.dtype) -> Tensor:
        """Camera + register tokens `[B, 1 + R, C]`, variant 0 for streams at their first frame."""
        variants = [0 if first else 1 for first in first_frame]
        if len(set(variants)) == 1:  # the usual case: one slice for the batch, no index tensor to upload
            v = variants[0]
            cam = self.camera_token[:, v].expand(len(variants), -1, -1)  # [B, 1, C]
            reg = self.register_token[:, v].expand(len(variants), -1, -1)  # [B, R, C]
        else:
            cam = torch.cat([self.camera_token[:, v] for v in variants])
            reg = torch.cat([self.register_token[:, v] for v in variants])
        return torch.cat([cam, reg], dim=1).to(dtype)

    def prepare(self, height: int, width: int) -> None:
        """Build the per-frame-size constants (RoPE tables) of `height` x `width` frames ahead of the
        first step, so that a compiled step finds them instead of creating them (one recompile less)."""
        if self.rope is None:
            return
        head_dim = self.cfg.aggregator.embed_dim // self.cfg.aggregator.num_heads  # the blocks' attention head size
        grid = GridPositions(height // self.patch_size, width // self.patch_size, self.patch_start_idx)
        self.rope.prepare(grid, head_dim, self.camera_token.device, self.camera_token.dtype)

    def forward_step(self, images: Tensor, caches: Sequence[StreamCache],
                     return_patch_tokens: bool = False, first_frame: Sequence[bool] | None = None):
        """One new frame for each of B streams.

        images: `[B, 3, H, W]` RGB in [0, 1]; H, W multiples of 14 (else ValueError).
        caches: B `StreamCache`; global layer l of element b attends over
            `caches[b].global_layers[l]` (which this call extends by P tokens). The frame-0
            token variant is used where `first_frame[b]` (default: `caches[b].at_first_frame`);
            `frames_seen` is not changed here (the caller advances it).
        Returns `(tokens, patch_start_idx)`, or `(tokens, patch_start_idx, patch_tokens)`
        with `return_patch_tokens`: `tokens` is a list of L tensors `[B, P, 2C]` (frame-block
        output || global-block output of each layer), P = 1 + R + (H/14)*(W/14) tokens
        (camera, registers, patches in raster order); `patch_start_idx` = 1 + R;
        `patch_tokens` `[B, (H/14)*(W/14), C]` are the DINO final-normed patch tokens.
        """
        self._check_images(images, len(caches))
        B, _, H, W = images.shape
        rows, cols = H // self.patch_size, W // self.patch_size
        compute_dtype = self.patch_embed.patch_embed.proj.weight.dtype
        x = (images.float() - self._resnet_mean.float()) / self._resnet_std.float()
        patch_tokens = self.patch_embed(x.to(compute_dtype))
        if first_frame is None:
            first_frame = [c.at_first_frame for c in caches]
        tokens = torch.cat([self._special_tokens(first_frame, patch_tokens.dtype), patch_tokens], dim=1)
        pos = GridPositions(rows, cols, self.patch_start_idx)  # RoPE caches its tables per grid

        frame_out: list[Tensor] = []
        global_out: list[Tensor] = []
        next_block = {"frame": 0, "global": 0}
        for _ in range(self.depth // self.aa_block_size):
            for kind in self.aa_order:
                for _ in range(self.aa_block_size):
                    i = next_block[kind]
                    next_block[kind] += 1
                    if kind == "frame":
                        tokens = self.frame_blocks[i](tokens, pos=pos)
                        frame_out.append(tokens)
                    else:
                        layer_caches = [c.global_layers[i] for c in caches]
                        tokens = self.global_blocks[i](tokens, pos=pos, caches=layer_caches)
                        global_out.append(tokens)
        outputs = [torch.cat([f, g], dim=-1) for f, g in zip(frame_out, global_out, strict=False)]
        if return_patch_tokens:
            return outputs, self.patch_start_idx, patch_tokens
        return outputs, self.patch_start_idx
