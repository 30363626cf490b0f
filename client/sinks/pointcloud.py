"""Turning per-frame point maps into one scene cloud: confidence filtering and voxel downsampling."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class PointSet:
    """A coloured point cloud.

    points [N, 3] float32 (world frame); colors [N, 3] uint8 RGB; source [N, 3] int32 rows of
    (frame index, pixel row, pixel column) each point was taken from (for COLMAP tracks).
    """

    points: np.ndarray
    colors: np.ndarray
    source: np.ndarray

    def __len__(self) -> int:
        return int(self.points.shape[0])


def confidence_mask(conf: np.ndarray, threshold: float = 0.0, percentile: float = 0.0) -> np.ndarray:
    """Boolean mask of `conf` [...] keeping values >= `threshold` and >= the given percentile of `conf`.

    Confidences of VGGT-family heads are 1 + exp(x) >= 1, so a threshold <= 1 keeps everything.
    """
    # compare in float64: a float16 array would round the threshold to float16 (1.0004 -> 1.0) or
    # overflow it to inf, keeping or dropping the wrong points
    conf = np.asarray(conf, dtype=np.float64)
    keep = np.isfinite(conf) & (conf >= threshold)
    if percentile > 0 and keep.any():
        keep &= conf >= np.percentile(conf[keep], percentile)
    return keep


def to_uint8_rgb(images: np.ndarray) -> np.ndarray:
    """[..., 3, H, W] or [..., H, W, 3], float in [0, 1] or uint8 -> [..., H, W, 3] uint8."""
    a = np.asarray(images)
    if a.shape[-1] != 3 and a.ndim >= 3 and a.shape[-3] == 3:
        a = np.moveaxis(a, -3, -1)
    if a.dtype != np.uint8:
        a = np.clip(np.rint(a.astype(np.float32) * 255.0), 0, 255).astype(np.uint8)
    return a


def select_points(
    world_points: np.ndarray,
    conf: np.ndarray,
    colors: np.ndarray,
    threshold: float = 0.0,
    percentile: float = 0.0,
) -> PointSet:
    """Keep the confident, finite points of `world_points` [S, H, W, 3] (conf [S, H, W], colors [S, H, W, 3])."""
    world_points = np.asarray(world_points, dtype=np.float32)
    if world_points.ndim == 3:  # a single frame
        world_points, conf, colors = world_points[None], np.asarray(conf)[None], np.asarray(colors)[None]
    keep = confidence_mask(conf, threshold, percentile) & np.isfinite(world_points).all(axis=-1)
    src = np.argwhere(keep).astype(np.int32)
    return PointSet(world_points[keep], to_uint8_rgb(colors)[keep], src)


def voxel_downsample(cloud: PointSet, voxel_size: float) -> PointSet:
    """One point per occupied voxel of edge `voxel_size` (world units): mean position and mean colour.

    `source` keeps the first contributing point's origin. voxel_size <= 0 returns the cloud unchanged.
    """
    if voxel_size <= 0 or len(cloud) == 0:
        return cloud
    cells = np.floor(cloud.points.astype(np.float64) / voxel_size).astype(np.int64)
    cells -= cells.min(axis=0)
    extent = cells.max(axis=0) + 1
    if np.prod(extent.astype(np.float64)) < 2**62:  # one int64 key per cell: much faster than unique(axis=0)
        keys = np.ravel_multi_index(cells.T, tuple(int(e) for e in extent))
        _, first, inverse, counts = np.unique(keys, return_index=True, return_inverse=True, return_counts=True)
    else:
        _, first, inverse, counts = np.unique(cells, axis=0, return_index=True, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    n = counts.shape[0]

    def cell_sums(values: np.ndarray) -> np.ndarray:  # [N, 3] -> [n, 3] float64 (bincount with weights)
        return np.stack([np.bincount(inverse, values[:, d].astype(np.float64), n) for d in range(3)], axis=1)

    pts, cols = cell_sums(cloud.points), cell_sums(cloud.colors)
    pts /= counts[:, None]
    cols /= counts[:, None]
    return PointSet(pts.astype(np.float32), np.clip(np.rint(cols), 0, 255).astype(np.uint8), cloud.source[first])
