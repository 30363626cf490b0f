"""DINOv2 ViT (with register tokens) used as the aggregator's patch embedding.

Key names match the official `aggregator.patch_embed.*` entries: `cls_token`,
`pos_embed`, `register_tokens`, `mask_token` (kept for loading, unused at inference),
`patch_embed.proj`, `blocks.N.*`, `norm`.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..config import DinoConfig
from .layers import Block

DINO_NORM_EPS = 1e-6


class PatchEmbed(nn.Module):
    """Non-overlapping patch projection: `[B, 3, H, W]` -> `[B, (H/p)*(W/p), C]` (raster order)."""

    def __init__(self, patch_size: int, in_chans: int, embed_dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class DinoVisionTransformer(nn.Module):
    """Token sequence per image: cls, R registers, patches. Only the final-normed patch
    tokens are returned (cls/register outputs are not used by StreamVGGT)."""

    def __init__(self, cfg: DinoConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.patch_size = cfg.patch_size
        self.num_register_tokens = cfg.num_register_tokens
        grid = cfg.img_size // cfg.patch_size
        self.pos_grid = grid  # the positional table is a grid x grid (37 x 37) table + cls
        C = cfg.embed_dim
        self.cls_token = nn.Parameter(torch.zeros(1, 1, C))
        self.pos_embed = nn.Parameter(torch.zeros(1, grid * grid + 1, C))
        self.register_tokens = nn.Parameter(torch.zeros(1, cfg.num_register_tokens, C))
        self.mask_token = nn.Parameter(torch.zeros(1, C))
        self.patch_embed = PatchEmbed(cfg.patch_size, cfg.in_chans, C)
        self.blocks = nn.ModuleList(
            Block(C, cfg.num_heads, cfg.mlp_ratio, qkv_bias=cfg.qkv_bias, proj_bias=cfg.proj_bias,
                  ffn_bias=cfg.ffn_bias, init_values=cfg.init_values, qk_norm=False,
                  norm_eps=DINO_NORM_EPS)
            for _ in range(cfg.depth)
        )
        self.norm = nn.LayerNorm(C, eps=DINO_NORM_EPS)

    def interpolate_pos_encoding(self, rows: int, cols: int) -> Tensor:
        """Positional table for a `rows x cols` patch grid: `[1, 1 + rows*cols, C]` float32.

        The 37x37 table is resized with antialiased bicubic interpolation (PIL-style
        filter) in float32; entry 0 (cls) is kept as is. Skipped only for a 37x37 grid.
        """
        table = self.pos_embed.float()
        if rows == self.pos_grid and cols == self.pos_grid:
            return table
        g, C = self.pos_grid, table.shape[-1]
        patch = table[:, 1:].reshape(1, g, g, C).permute(0, 3, 1, 2)
        offset = self.cfg.interpolate_offset
        size_kw: dict[str, Any]  # exactly one of F.interpolate's `scale_factor` and `size`
        if offset:
            size_kw = {"scale_factor": ((rows + offset) / g, (cols + offset) / g)}
        else:
            size_kw = {"size": (rows, cols)}
        patch = F.interpolate(patch, mode="bicubic", antialias=self.cfg.interpolate_antialias, **size_kw)
        if patch.shape[-2:] != (rows, cols):
            raise RuntimeError(f"positional table resized to {tuple(patch.shape[-2:])}, wanted {(rows, cols)}")
        patch = patch.permute(0, 2, 3, 1).reshape(1, rows * cols, C)
        return torch.cat([table[:, :1], patch], dim=1)

    def forward(self, images: Tensor) -> Tensor:
        """`images` `[B, 3, H, W]` ImageNet-normalised, H and W multiples of the patch size
        -> final-normed patch tokens `[B, (H/p)*(W/p), C]` in raster order."""
        B, _, H, W = images.shape
        rows, cols = H // self.patch_size, W // self.patch_size
        x = self.patch_embed(images)
        # A half-precision projection output meets the float32 tokens and positional table (see
        # xstreamvggt.precision): the residual stream continues in the wider dtype, as under autocast.
        dtype = torch.promote_types(x.dtype, self.cls_token.dtype)
        x = torch.cat([self.cls_token.expand(B, -1, -1).to(dtype), x.to(dtype)], dim=1)
        x = x + self.interpolate_pos_encoding(rows, cols).to(dtype)
        # Registers go in after the positional embedding, so they get no position.
        regs = self.register_tokens.expand(B, -1, -1).to(dtype)
        x = torch.cat([x[:, :1], regs, x[:, 1:]], dim=1)
        for block in self.blocks:
            x = block(x)
        x = self.norm(x)
        return x[:, 1 + self.num_register_tokens:]

