"""Move maps between the model-input grid and the original image grid using a `PixelMapping`.

Pixel (row i, column j) sits at (u, v) = (j, i) on both grids (the intrinsics' convention);
`PixelMapping.to_model` maps original (u, v) to model-input (u, v).
"""

from __future__ import annotations

import numpy as np
import torch

from ..preprocess import PixelMapping


def _grid(h: int, w: int) -> np.ndarray:
    v, u = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    return np.stack([u, v], axis=-1)


def model_to_original(values: np.ndarray, mapping: PixelMapping) -> tuple[np.ndarray, np.ndarray]:
    """Bilinearly sample a model-grid map at every original pixel.

    values: `[H', W']` or `[H', W', C]` on the model-input grid (`mapping.model_size`).
    Returns (`[h, w]` or `[h, w, C]` float32 on the original grid `mapping.orig_size`,
    `[h, w]` bool: True where the original pixel falls inside the model's view; pixels cut off
    by a crop or lying in padding are False and hold 0).
    """
    vals = np.asarray(values, dtype=np.float32)
    squeeze = vals.ndim == 2
    if squeeze:
        vals = vals[..., None]
    mh, mw = vals.shape[:2]
    if (mh, mw) != tuple(mapping.model_size):
        raise ValueError(f"map is {mh}x{mw} but the mapping's model grid is {mapping.model_size}")
    h, w = mapping.orig_size
    uv = mapping.to_model(_grid(h, w))  # [h, w, 2] model pixel coordinates
    inside = (uv[..., 0] >= -0.5) & (uv[..., 0] <= mw - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] <= mh - 0.5)
    # grid_sample with align_corners=True: -1 and +1 are the centres of the first and last pixels
    gx = 2.0 * np.clip(uv[..., 0], 0, mw - 1) / max(mw - 1, 1) - 1.0
    gy = 2.0 * np.clip(uv[..., 1], 0, mh - 1) / max(mh - 1, 1) - 1.0
    grid = torch.from_numpy(np.stack([gx, gy], axis=-1)[None].astype(np.float32))
    src = torch.from_numpy(np.ascontiguousarray(vals.transpose(2, 0, 1)))[None]
    sampled = torch.nn.functional.grid_sample(src, grid, mode="bilinear", align_corners=True)[0]
    out = sampled.permute(1, 2, 0).numpy()
    out[~inside] = 0.0
    return (out[..., 0] if squeeze else out), inside


def original_to_model_nearest(values: np.ndarray, mapping: PixelMapping) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-neighbour sample an original-grid map (e.g. GT depth or GT points) at every model pixel.

    values: `[h, w]` or `[h, w, C]` on `mapping.orig_size`. Returns (`[H', W']` / `[H', W', C]` on
    `mapping.model_size`, `[H', W']` bool: True where the model pixel maps inside the original image).
    Nearest (not bilinear) so that depth edges never blend foreground and background.
    """
    vals = np.asarray(values)
    h, w = vals.shape[:2]
    if (h, w) != tuple(mapping.orig_size):
        raise ValueError(f"map is {h}x{w} but the mapping's original grid is {mapping.orig_size}")
    mh, mw = mapping.model_size
    uv = mapping.to_original(_grid(mh, mw))
    j = np.rint(uv[..., 0]).astype(np.int64)
    i = np.rint(uv[..., 1]).astype(np.int64)
    inside = (j >= 0) & (j < w) & (i >= 0) & (i < h)
    out = vals[np.clip(i, 0, h - 1), np.clip(j, 0, w - 1)].copy()
    out[~inside] = 0
    return out, inside


def center_crop_mask(shape: tuple[int, int], size: int | None) -> np.ndarray:
    """`[H, W]` bool keeping the centred `size` x `size` window (StreamVGGT's 224 px recon crop);
    the whole map when `size` is None or not smaller than the map."""
    h, w = shape
    mask = np.zeros((h, w), dtype=bool)
    if size is None:
        mask[:] = True
        return mask
    half = size // 2
    cy, cx = h // 2, w // 2
    mask[max(0, cy - half):cy - half + size, max(0, cx - half):cx - half + size] = True
    return mask
