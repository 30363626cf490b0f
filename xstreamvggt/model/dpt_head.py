"""DPT dense-prediction head (depth or world points) over the aggregator's patch tokens.

Four aggregator layers are turned into a feature pyramid (x4, x2, x1, x1/2 of the patch
grid), fused coarse-to-fine by RefineNet-style blocks, upsampled to the image size and
mapped to `output_dim` channels (prediction + confidence). Submodule names follow the
official state_dict (`norm`, `projects`, `resize_layers`, `scratch.*`).

Numerical details kept on purpose (they change the outputs):
- the residual conv units apply an in-place ReLU to their input, so the skip connection
  adds ReLU(x), not x;
- a sin/cos UV positional embedding (x0.1) is added after each projection and after the
  final upsampling; it is built in float64 and rounded to float32;
- all upsampling is bilinear with align_corners=True.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..config import DPTHeadConfig
from .activations import activate_dense

# Channels of the last hidden conv (hard-coded in the official head).
HEAD_HIDDEN_CHANNELS = 32
# Scale of the UV positional embedding added to the feature maps.
POS_EMBED_RATIO = 0.1
# Frequency base of the UV positional embedding.
POS_EMBED_OMEGA0 = 100.0
# F.interpolate indexes with int32 internally: split the batch above this many output elements.
_MAX_INTERP_ELEMENTS = 1_610_612_736


def resize_bilinear(x: Tensor, size: tuple[int, int]) -> Tensor:
    """Bilinear resize of `[B, C, h, w]` to `size` (align_corners=True), batch-chunked for huge maps."""
    elements = size[0] * size[1] * x.shape[0] * x.shape[1]
    if elements <= _MAX_INTERP_ELEMENTS:
        return F.interpolate(x, size=size, mode="bilinear", align_corners=True)
    chunks = torch.chunk(x, elements // _MAX_INTERP_ELEMENTS + 1, dim=0)
    return torch.cat([F.interpolate(c, size=size, mode="bilinear", align_corners=True) for c in chunks])


def uv_grid(width: int, height: int, aspect_ratio: float, dtype: torch.dtype, device: torch.device) -> Tensor:
    """Pixel-centre UV coordinates `[height, width, 2]` (u = x, v = y), normalised so that the
    image diagonal spans 2: u in +-aspect/diag, v in +-1/diag, diag = sqrt(aspect^2 + 1)."""
    diag = (aspect_ratio ** 2 + 1.0) ** 0.5
    span_x, span_y = aspect_ratio / diag, 1.0 / diag
    xs = torch.linspace(-span_x * (width - 1) / width, span_x * (width - 1) / width, width,
                        dtype=dtype, device=device)
    ys = torch.linspace(-span_y * (height - 1) / height, span_y * (height - 1) / height, height,
                        dtype=dtype, device=device)
    vv, uu = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack((uu, vv), dim=-1)


def sincos_embed(pos: Tensor, dim: int, omega0: float = POS_EMBED_OMEGA0) -> Tensor:
    """1-D sin/cos embedding of `pos` `[M]` -> `[M, dim]` float32 (sines then cosines,
    frequencies omega0^(-i/(dim/2))), computed in float64."""
    freqs = torch.arange(dim // 2, dtype=torch.float64, device=pos.device) / (dim / 2.0)
    freqs = 1.0 / omega0 ** freqs
    angles = pos.reshape(-1).to(torch.float64)[:, None] * freqs[None, :]
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=1).float()


def uv_position_embedding(channels: int, height: int, width: int, aspect_ratio: float,
                          dtype: torch.dtype, device: torch.device) -> Tensor:
    """UV embedding `[channels, height, width]` float32, already scaled by 0.1: the first half of
    the channels encodes u (x), the second half v (y)."""
    if channels % 4:
        raise ValueError(f"UV position embedding needs channels divisible by 4, got {channels}")
    grid_dtype = torch.float64 if dtype == torch.float64 else torch.float32
    grid = uv_grid(width, height, aspect_ratio, grid_dtype, device).reshape(-1, 2)
    emb = torch.cat([sincos_embed(grid[:, 0], channels // 2), sincos_embed(grid[:, 1], channels // 2)], dim=-1)
    return (emb * POS_EMBED_RATIO).reshape(height, width, channels).permute(2, 0, 1)


class ResidualConvUnit(nn.Module):
    """conv3x3(ReLU(conv3x3(ReLU(x)))) + ReLU(x): the official unit's ReLU is in place, so its
    skip connection carries the rectified input."""

    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1, bias=True)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1, bias=True)

    def forward(self, x: Tensor) -> Tensor:
        x = F.relu(x)
        return self.conv2(F.relu(self.conv1(x))) + x


class FeatureFusionBlock(nn.Module):
    """Fuse a coarser path `[B, F, h, w]` with a skip `[B, F, h, w]`, refine, upsample to `size`
    (x2 when None), then a 1x1 conv. The deepest block (`has_skip=False`) has no `resConfUnit1`."""

    def __init__(self, features: int, has_skip: bool = True) -> None:
        super().__init__()
        self.out_conv = nn.Conv2d(features, features, 1, bias=True)
        if has_skip:
            self.resConfUnit1 = ResidualConvUnit(features)
        self.resConfUnit2 = ResidualConvUnit(features)
        self.has_skip = has_skip

    def forward(self, x: Tensor, skip: Tensor | None = None, size: Sequence[int] | None = None) -> Tensor:
        """`size`: output (h, w), e.g. the next level's `shape[2:]`; default twice the input's."""
        if self.has_skip:
            if skip is None:
                raise ValueError("this fusion block needs a skip input")
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        if size is None:
            size = (x.shape[-2] * 2, x.shape[-1] * 2)
        h, w = size
        return self.out_conv(resize_bilinear(x, (h, w)))


class DPTScratch(nn.Module):
    """Per-level 3x3 convs to `features` channels (`layerN_rn`), fusion blocks and output convs."""

    # registered with setattr in __init__ (checkpoint key names); declared here for the type checker
    refinenet1: FeatureFusionBlock
    refinenet2: FeatureFusionBlock
    refinenet3: FeatureFusionBlock
    refinenet4: FeatureFusionBlock

    def __init__(self, in_channels: tuple[int, ...], features: int, output_dim: int, feature_only: bool) -> None:
        super().__init__()
        for i, ch in enumerate(in_channels, start=1):
            setattr(self, f"layer{i}_rn", nn.Conv2d(ch, features, 3, padding=1, bias=False))
        for i in range(1, 5):
            setattr(self, f"refinenet{i}", FeatureFusionBlock(features, has_skip=i != 4))
        if feature_only:
            self.output_conv1 = nn.Conv2d(features, features, 3, padding=1)
        else:
            self.output_conv1 = nn.Conv2d(features, features // 2, 3, padding=1)
            self.output_conv2 = nn.Sequential(
                nn.Conv2d(features // 2, HEAD_HIDDEN_CHANNELS, 3, padding=1),
                nn.ReLU(),
                nn.Conv2d(HEAD_HIDDEN_CHANNELS, output_dim, 1),
            )

    def fuse(self, levels: list[Tensor]) -> Tensor:
        """Pyramid `[x4, x2, x1, x1/2 of the patch grid]` -> fused map at 8x the patch grid."""
        l1, l2, l3, l4 = (getattr(self, f"layer{i}_rn")(x) for i, x in enumerate(levels, start=1))
        out = self.refinenet4(l4, size=l3.shape[2:])
        out = self.refinenet3(out, l3, size=l2.shape[2:])
        out = self.refinenet2(out, l2, size=l1.shape[2:])
        out = self.refinenet1(out, l1)
        return self.output_conv1(out)


class DPTHead(nn.Module):
    """Dense head: aggregator tokens of one frame per batch element -> per-pixel outputs.

    `feature_only=True` (the track head's feature extractor) stops after the final upsampling
    and returns the feature map instead of activated predictions.
    """

    def __init__(self, cfg: DPTHeadConfig, feature_only: bool = False) -> None:
        super().__init__()
        if len(cfg.out_channels) != 4 or len(cfg.intermediate_layer_idx) != 4:
            raise ValueError("DPTHead needs exactly 4 out_channels and 4 intermediate_layer_idx")
        self.cfg = cfg
        self.feature_only = feature_only
        oc = cfg.out_channels
        self.norm = nn.LayerNorm(cfg.dim_in)
        self.projects = nn.ModuleList([nn.Conv2d(cfg.dim_in, ch, 1) for ch in oc])
        self.resize_layers = nn.ModuleList([
            nn.ConvTranspose2d(oc[0], oc[0], kernel_size=4, stride=4),
            nn.ConvTranspose2d(oc[1], oc[1], kernel_size=2, stride=2),
            nn.Identity(),
            nn.Conv2d(oc[3], oc[3], kernel_size=3, stride=2, padding=1),
        ])
        self.scratch = DPTScratch(tuple(oc), cfg.features, cfg.output_dim, feature_only)
        self._pos_cache: dict[tuple, Tensor] = {}

    def _add_pos_embed(self, x: Tensor, image_hw: tuple[int, int]) -> Tensor:
        if not self.cfg.pos_embed:
            return x
        _, c, h, w = x.shape
        if torch.compiler.is_compiling():
            # inside a graph: a constant of the graph (filling the dict would recompile the step once)
            return x + uv_position_embedding(c, h, w, image_hw[1] / image_hw[0], x.dtype, x.device).to(x.dtype)[None]
        key = (c, h, w, image_hw, x.dtype, x.device)
        emb = self._pos_cache.get(key)
        if emb is None:
            if len(self._pos_cache) >= 16:
                self._pos_cache.clear()
            emb = uv_position_embedding(c, h, w, image_hw[1] / image_hw[0], x.dtype, x.device)
            self._pos_cache[key] = emb
        return x + emb.to(x.dtype)[None]

    def _features(self, tokens: list[Tensor], image_hw: tuple[int, int], patch_start_idx: int) -> Tensor:
        height, width = image_hw
        ps = self.cfg.patch_size
        if height % ps or width % ps:
            raise ValueError(f"image size {height}x{width} is not a multiple of the patch size {ps}")
        ph, pw = height // ps, width // ps
        levels = []
        for i, layer in enumerate(self.cfg.intermediate_layer_idx):
            x = tokens[layer][:, patch_start_idx:]
            if x.shape[1] != ph * pw:
                raise ValueError(f"expected {ph * pw} patch tokens for {height}x{width}, got {x.shape[1]}")
            x = self.norm(x)
            x = x.permute(0, 2, 1).reshape(x.shape[0], x.shape[2], ph, pw)
            x = self._add_pos_embed(self.projects[i](x), image_hw)
            levels.append(self.resize_layers[i](x))
        out = self.scratch.fuse(levels)
        size = (int(ph * ps / self.cfg.down_ratio), int(pw * ps / self.cfg.down_ratio))
        return self._add_pos_embed(resize_bilinear(out, size), image_hw)

    def forward(self, aggregated_tokens_list: list[Tensor], image_hw: tuple[int, int], patch_start_idx: int,
                frames_chunk_size: int | None = 8) -> tuple[Tensor, Tensor] | Tensor:
        """Dense predictions for B frames.

        aggregated_tokens_list: per aggregator layer `[B, P, dim_in]` (P = special + patch tokens).
        image_hw: model input (H, W) in pixels (multiples of the patch size).
        patch_start_idx: index of the first patch token in P.
        frames_chunk_size: process at most this many frames at once (memory; same numbers).

        Returns `(preds [B, H, W, output_dim - 1], conf [B, H, W])`, or with `feature_only`
        the feature map `[B, features, H / down_ratio, W / down_ratio]`.
        """
        b = aggregated_tokens_list[0].shape[0]
        chunk = b if not frames_chunk_size else frames_chunk_size
        height, width = image_hw
        feature_maps: list[Tensor] = []
        results: list[tuple[Tensor, Tensor]] = []
        for start in range(0, b, chunk):
            part = [t[start:start + chunk] for t in aggregated_tokens_list]
            feat = self._features(part, (height, width), patch_start_idx)
            if self.feature_only:
                feature_maps.append(feat)
            else:
                results.append(activate_dense(self.scratch.output_conv2(feat),
                                              self.cfg.activation, self.cfg.conf_activation))
        if self.feature_only:
            return torch.cat(feature_maps) if len(feature_maps) > 1 else feature_maps[0]
        if len(results) == 1:
            return results[0]
        return torch.cat([r[0] for r in results]), torch.cat([r[1] for r in results])
