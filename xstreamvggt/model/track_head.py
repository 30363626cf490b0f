"""Track head: point tracking from query points (VGGT's tracker, kept for checkpoint parity).

The official checkpoint carries `track_head.*` weights (65.9M parameters). The streaming
service does not run this head (it needs every frame's feature map at once), but the
module tree is complete so that strict loading works and offline tracking is possible.

Pipeline (CoTracker-style):
1. `feature_extractor`: a DPT head in feature-only mode (no UV embedding, output at half
   the input resolution) turns each frame's aggregator tokens into a feature map.
2. `tracker`: starting from the query positions in frame 0, `iters` refinement steps each
   sample a multi-level correlation window around the current estimate in every frame,
   mix it with the track features, the motion so far and a positional code in a
   transformer that alternates attention over time and over points (through 64 learned
   "virtual" tracks), and predict coordinate and feature updates. Frame 0 stays pinned
   to the query.

Coordinates are pixels `(x, y)` of the model input throughout the public interface.
Numerical conventions follow the official tracker; its forward has no reference outputs
in `shared/reference` (the tiny model omits this head), so the tests here check
structure, invariants and the correlation sampling, not official numbers.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..config import DPTHeadConfig, TrackHeadConfig
from .dpt_head import DPTHead, sincos_embed
from .layers import Mlp

# Fixed sizes of the official tracker (not constructor arguments there either).
UPDATE_DEPTH = 6            # time blocks = space blocks of the update transformer
UPDATE_HEADS = 8
UPDATE_MLP_RATIO = 4.0
NUM_VIRTUAL_TRACKS = 64
FLOW_SCALE = 518.0          # motion is also fed raw, divided by this (the training image size)
GRID_EMBED_OMEGA0 = 10000.0
FLOW_EMBED_SPAN = 1000.0
FEATURE_DOWN_RATIO = 2      # the feature extractor works at half the input resolution
# Feature extractor defaults of the official track head (the DPT head's defaults).
DEFAULT_OUT_CHANNELS = (256, 512, 1024, 1024)
DEFAULT_LAYER_IDX = (4, 11, 17, 23)


# ---------------------------------------------------------------- sampling helpers

def sample_bilinear(image: Tensor, xy: Tensor, padding_mode: str = "border") -> Tensor:
    """Sample `image` `[B, C, H, W]` at pixel positions `xy` `[B, h, w, 2]` (x, y; pixel
    centres at integers, align_corners=True) -> `[B, C, h, w]`."""
    height, width = image.shape[-2:]
    scale = torch.tensor([2 / max(width - 1, 1), 2 / max(height - 1, 1)], dtype=image.dtype, device=image.device)
    grid = xy.to(device=image.device, dtype=image.dtype) * scale - 1
    return F.grid_sample(image, grid, align_corners=True, padding_mode=padding_mode)


def sample_at_points(image: Tensor, points: Tensor) -> Tensor:
    """Features of `image` `[B, C, H, W]` at `points` `[B, N, 2]` (pixels, border padding) -> `[B, N, C]`."""
    b = image.shape[0]
    feats = sample_bilinear(image, points[:, :, None])  # [B, C, N, 1]
    return feats.permute(0, 2, 1, 3).reshape(b, -1, feats.shape[1] * feats.shape[3])


def flow_embedding(flow: Tensor, dim: int) -> Tensor:
    """Sin/cos code of 2-D motion `[M, S, 2]` (pixels) -> `[M, S, 2 * dim]`: x then y, each
    `dim` channels alternating sin, cos over frequencies `k * FLOW_EMBED_SPAN / dim`, k even."""
    freqs = torch.arange(0, dim, 2, dtype=torch.float32, device=flow.device) * (FLOW_EMBED_SPAN / dim)

    def encode(v: Tensor) -> Tensor:
        angles = v.float() * freqs
        return torch.stack([torch.sin(angles), torch.cos(angles)], dim=-1).flatten(-2)

    return torch.cat([encode(flow[..., 0:1]), encode(flow[..., 1:2])], dim=-1).to(flow.dtype)


def grid_sincos_embedding(dim: int, height: int, width: int, device: torch.device) -> Tensor:
    """2-D sin/cos code of the feature-map grid `[1, dim, height, width]` float32: the first
    half of the channels encodes the column (x), the second the row (y), base 10000."""
    rows, cols = torch.meshgrid(torch.arange(height, dtype=torch.float32, device=device),
                                torch.arange(width, dtype=torch.float32, device=device), indexing="ij")
    emb = torch.cat([sincos_embed(cols.reshape(-1), dim // 2, GRID_EMBED_OMEGA0),
                     sincos_embed(rows.reshape(-1), dim // 2, GRID_EMBED_OMEGA0)], dim=-1)
    return emb.reshape(height, width, dim).permute(2, 0, 1)[None]


class CorrelationPyramid:
    """Feature maps `[B, S, C, H, W]` average-pooled into `levels` levels; `sample` gives, for
    every track and frame, the correlation with the map in a (2r+1)^2 window around the
    current position at each level."""

    def __init__(self, fmaps: Tensor, levels: int, radius: int) -> None:
        self.radius = radius
        self.pyramid = [fmaps]
        for _ in range(levels - 1):
            prev = self.pyramid[-1]
            pooled = F.avg_pool2d(prev.flatten(0, 1), kernel_size=2, stride=2)
            self.pyramid.append(pooled.unflatten(0, prev.shape[:2]))
        steps = torch.linspace(-radius, radius, 2 * radius + 1, dtype=fmaps.dtype, device=fmaps.device)
        # Window offsets [k, k, 2]: the x offset runs along the window's first axis and the
        # y offset along its second (the official order, which fixes the corr MLP's inputs).
        off_x, off_y = torch.meshgrid(steps, steps, indexing="ij")
        self.offsets = torch.stack([off_x, off_y], dim=-1)

    @property
    def channels(self) -> int:
        return len(self.pyramid) * (2 * self.radius + 1) ** 2

    def sample(self, targets: Tensor, coords: Tensor) -> Tensor:
        """targets `[B, S, N, C]` track features, coords `[B, S, N, 2]` (level-0 pixels)
        -> `[B, S, N, levels * (2r+1)^2]` (level-major; correlations scaled by 1/sqrt(C))."""
        b, s, n, _ = targets.shape
        k = 2 * self.radius + 1
        out = []
        for level, fmap in enumerate(self.pyramid):
            _, _, c, h, w = fmap.shape
            corr = torch.matmul(targets, fmap.reshape(b, s, c, h * w)) / math.sqrt(c)  # [B, S, N, HW]
            centres = coords.reshape(b * s * n, 1, 1, 2) / (2 ** level)
            window = centres + self.offsets.to(coords.dtype).view(1, k, k, 2)
            sampled = sample_bilinear(corr.reshape(b * s * n, 1, h, w), window, padding_mode="zeros")
            out.append(sampled.view(b, s, n, -1))
        return torch.cat(out, dim=-1).contiguous()


# ---------------------------------------------------------------- update transformer

class SelfAttnBlock(nn.Module):
    """`x = LN1(x); x = x + MHA(x); x = x + MLP(LN2(x))` (the residual starts from the normed x)."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = UPDATE_MLP_RATIO) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor) -> Tensor:
        x = self.norm1(x)
        x = x + self.attn(x, x, x, need_weights=False)[0]
        return x + self.mlp(self.norm2(x))


class CrossAttnBlock(nn.Module):
    """`x = LN1(x); x = x + MHA(x, LNc(ctx)); x = x + MLP(LN2(x))`."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = UPDATE_MLP_RATIO) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.norm_context = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.cross_attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor, context: Tensor) -> Tensor:
        x = self.norm1(x)
        context = self.norm_context(context)
        x = x + self.cross_attn(x, context, context, need_weights=False)[0]
        return x + self.mlp(self.norm2(x))


class UpdateFormer(nn.Module):
    """Transformer over tracks `[B, N, S, D_in]` -> updates `[B, N, S, D_out]`: time attention
    per track, then space attention through virtual tracks (virtual <- points, virtual self,
    points <- virtual). Key names as the official `updateformer` (including `virual_tracks`)."""

    def __init__(self, input_dim: int, hidden_size: int, output_dim: int, depth: int = UPDATE_DEPTH,
                 num_heads: int = UPDATE_HEADS, num_virtual: int = NUM_VIRTUAL_TRACKS) -> None:
        super().__init__()
        self.num_virtual = num_virtual
        self.virual_tracks = nn.Parameter(torch.randn(1, num_virtual, 1, hidden_size))
        self.input_norm = nn.LayerNorm(input_dim)
        self.input_transform = nn.Linear(input_dim, hidden_size)
        self.output_norm = nn.LayerNorm(hidden_size)
        self.flow_head = nn.Linear(hidden_size, output_dim)
        self.time_blocks = nn.ModuleList([SelfAttnBlock(hidden_size, num_heads) for _ in range(depth)])
        self.space_virtual_blocks = nn.ModuleList([SelfAttnBlock(hidden_size, num_heads) for _ in range(depth)])
        self.space_point2virtual_blocks = nn.ModuleList([CrossAttnBlock(hidden_size, num_heads) for _ in range(depth)])
        self.space_virtual2point_blocks = nn.ModuleList([CrossAttnBlock(hidden_size, num_heads) for _ in range(depth)])

    def forward(self, x: Tensor) -> Tensor:
        tokens = self.input_transform(self.input_norm(x))
        init_tokens = tokens
        b, _, s, _ = tokens.shape
        tokens = torch.cat([tokens, self.virual_tracks.repeat(b, 1, s, 1)], dim=1)
        n = tokens.shape[1]
        n_points = n - self.num_virtual
        space_every = len(self.time_blocks) // len(self.space_virtual_blocks)
        j = 0
        for i, time_block in enumerate(self.time_blocks):
            tokens = time_block(tokens.reshape(b * n, s, -1)).view(b, n, s, -1)
            if i % space_every == 0:
                space = tokens.permute(0, 2, 1, 3).reshape(b * s, n, -1)
                points, virtual = space[:, :n_points], space[:, n_points:]
                virtual = self.space_virtual2point_blocks[j](virtual, points)
                virtual = self.space_virtual_blocks[j](virtual)
                points = self.space_point2virtual_blocks[j](points, virtual)
                tokens = torch.cat([points, virtual], dim=1).view(b, s, n, -1).permute(0, 2, 1, 3)
                j += 1
        tokens = tokens[:, :n_points] + init_tokens
        return self.flow_head(self.output_norm(tokens))


# ---------------------------------------------------------------- tracker

class TrackerPredictor(nn.Module):
    """Iterative tracker over feature maps `[B, S, C, H', W']` (`tracker.*` keys)."""

    def __init__(self, cfg: TrackHeadConfig) -> None:
        super().__init__()
        latent = cfg.features
        self.stride = cfg.stride
        self.latent_dim = latent
        self.corr_levels = cfg.corr_levels
        self.corr_radius = cfg.corr_radius
        self.predict_conf = cfg.predict_conf
        self.flow_embed_dim = latent // 2
        self.transformer_dim = 3 * latent + 4  # flow code + 2 x raw flow, correlations, track features
        corr_dim = cfg.corr_levels * (2 * cfg.corr_radius + 1) ** 2
        self.query_ref_token = nn.Parameter(torch.randn(1, 2, self.transformer_dim))
        self.corr_mlp = Mlp(corr_dim, cfg.hidden_size, out_features=latent)
        self.updateformer = UpdateFormer(self.transformer_dim, cfg.hidden_size, latent + 2)
        self.fmap_norm = nn.LayerNorm(latent)
        self.ffeat_norm = nn.GroupNorm(1, latent)
        self.ffeat_updater = nn.Sequential(nn.Linear(latent, latent), nn.GELU())
        self.vis_predictor = nn.Sequential(nn.Linear(latent, 1))
        if cfg.predict_conf:
            self.conf_predictor = nn.Sequential(nn.Linear(latent, 1))
        self._grid_cache: dict[tuple, Tensor] = {}

    def _grid_embedding(self, h: int, w: int, device: torch.device) -> Tensor:
        key = (h, w, device)
        if key not in self._grid_cache:
            self._grid_cache.clear()
            self._grid_cache[key] = grid_sincos_embedding(self.transformer_dim, h, w, device)
        return self._grid_cache[key]

    def forward(self, query_points: Tensor, fmaps: Tensor, iters: int) -> tuple[list[Tensor], Tensor, Tensor | None]:
        """query_points `[B, N, 2]` pixels of the model input in frame 0; fmaps `[B, S, C, H', W']`
        at 1/stride resolution. Returns (per-iteration tracks `[B, S, N, 2]` in input pixels,
        visibility `[B, S, N]` in (0, 1), confidence `[B, S, N]` in (0, 1) or None)."""
        b, n, _ = query_points.shape
        _, s, _, hh, ww = fmaps.shape
        fmaps = self.fmap_norm(fmaps.permute(0, 1, 3, 4, 2)).permute(0, 1, 4, 2, 3)
        coords = (query_points / float(self.stride)).reshape(b, 1, n, 2).repeat(1, s, 1, 1)
        query_coords = coords[:, 0]
        query_feat = sample_at_points(fmaps[:, 0], query_coords)          # [B, N, C]
        track_feats = query_feat.unsqueeze(1).repeat(1, s, 1, 1)           # [B, S, N, C]
        pyramid = CorrelationPyramid(fmaps, self.corr_levels, self.corr_radius)
        pos = sample_at_points(self._grid_embedding(hh, ww, fmaps.device).expand(b, -1, -1, -1), query_coords)
        pos = pos.reshape(b * n, 1, -1).to(fmaps.dtype)
        ref_token = torch.cat([self.query_ref_token[:, :1], self.query_ref_token[:, 1:].expand(-1, s - 1, -1)], dim=1)

        preds = []
        for _ in range(iters):
            corr = self.corr_mlp(pyramid.sample(track_feats, coords).permute(0, 2, 1, 3).reshape(b * n, s, -1))
            flow = (coords - coords[:, :1]).permute(0, 2, 1, 3).reshape(b * n, s, 2)
            scaled_flow = flow / FLOW_SCALE
            flow_code = torch.cat([flow_embedding(flow, self.flow_embed_dim), scaled_flow, scaled_flow], dim=-1)
            feats = track_feats.permute(0, 2, 1, 3).reshape(b * n, s, self.latent_dim)
            x = torch.cat([flow_code, corr, feats], dim=2) + pos + ref_token.to(fmaps.dtype)
            delta = self.updateformer(x.reshape(b, n, s, -1)).reshape(b * n, s, -1)
            feats = feats.reshape(-1, self.latent_dim)
            feats = self.ffeat_updater(self.ffeat_norm(delta[..., 2:].reshape(-1, self.latent_dim))) + feats
            track_feats = feats.reshape(b, n, s, self.latent_dim).permute(0, 2, 1, 3)
            coords = coords + delta[..., :2].reshape(b, n, s, 2).permute(0, 2, 1, 3)
            coords = torch.cat([query_coords[:, None], coords[:, 1:]], dim=1)  # frame 0 stays the query
            preds.append(coords * self.stride)

        flat = track_feats.reshape(b * s * n, self.latent_dim)
        vis = torch.sigmoid(self.vis_predictor(flat).reshape(b, s, n))
        conf = torch.sigmoid(self.conf_predictor(flat).reshape(b, s, n)) if self.predict_conf else None
        return preds, vis, conf


class TrackHead(nn.Module):
    """`feature_extractor` (feature-only DPT head) + `tracker`; keys as the official `track_head.*`.

    `out_channels` / `intermediate_layer_idx` default to the official feature extractor's;
    smaller values only serve tests.
    """

    def __init__(self, cfg: TrackHeadConfig, out_channels: tuple[int, ...] = DEFAULT_OUT_CHANNELS,
                 intermediate_layer_idx: tuple[int, ...] = DEFAULT_LAYER_IDX) -> None:
        super().__init__()
        self.cfg = cfg
        dpt_cfg = DPTHeadConfig(dim_in=cfg.dim_in, patch_size=cfg.patch_size, features=cfg.features,
                                out_channels=tuple(out_channels), intermediate_layer_idx=tuple(intermediate_layer_idx),
                                pos_embed=False, down_ratio=FEATURE_DOWN_RATIO)
        self.feature_extractor = DPTHead(dpt_cfg, feature_only=True)
        self.tracker = TrackerPredictor(cfg)

    def forward(self, aggregated_tokens_list: Sequence[Tensor], image_hw: tuple[int, int], patch_start_idx: int,
                query_points: Tensor, iters: int | None = None) -> tuple[list[Tensor], Tensor, Tensor | None]:
        """Track `query_points` through a whole sequence.

        aggregated_tokens_list: per aggregator layer `[B, S, P, dim_in]` (all S frames of B sequences).
        image_hw: model input (H, W) in pixels. query_points: `[B, N, 2]` (x, y) pixels in frame 0.
        Returns (tracks per iteration `[B, S, N, 2]` pixels, visibility `[B, S, N]`, confidence `[B, S, N]`).
        """
        if query_points.ndim != 3 or query_points.shape[-1] != 2:
            raise ValueError(f"query_points must be [B, N, 2], got {tuple(query_points.shape)}")
        b, s = aggregated_tokens_list[0].shape[:2]
        if query_points.shape[0] != b:
            raise ValueError(f"query_points batch {query_points.shape[0]} != tokens batch {b}")
        flat = [t.reshape(b * s, *t.shape[2:]) for t in aggregated_tokens_list]
        fmaps = self.feature_extractor(flat, image_hw, patch_start_idx)
        fmaps = fmaps.reshape(b, s, *fmaps.shape[1:])
        return self.tracker(query_points, fmaps, self.cfg.iters if iters is None else int(iters))
