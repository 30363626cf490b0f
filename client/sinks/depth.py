"""Per-frame depth maps: 16-bit PNG (depth x DEPTH_PNG_SCALE, 0 = invalid), float32 .npy, and a
colour-mapped 8-bit PNG for people (`depth_vis/`).

The 16-bit PNG stores ``round(depth * DEPTH_PNG_SCALE)``: millimetres when the model's unit is the
metre (the usual convention of RGB-D datasets such as TUM and ScanNet). The scale is also written to
summary.json (`outputs.depth_png_scale`), so a reader never has to guess it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

DEPTH_PNG_SCALE = 1000.0  # 16-bit PNG value per model depth unit (millimetres for metres)
UINT16_MAX = 65535
UINT16_MAX_MM = UINT16_MAX  # older name

# Colour ramp for depth_vis/: near = warm yellow, far = dark violet (perceptually ordered, readable in
# greyscale print); linear interpolation between these RGB anchors at equal spacing.
_RAMP = np.array(
    [[252, 255, 164], [249, 190, 38], [237, 105, 37], [187, 55, 84], [120, 28, 109], [50, 10, 94], [0, 0, 4]],
    dtype=np.float64,
)


def depth_to_millimetres(depth: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """[H, W] depth (model units) -> [H, W] uint16 of depth x DEPTH_PNG_SCALE; 0 where invalid, non-finite,
    <= 0 or beyond the 16-bit range (65.535 units)."""
    d = np.asarray(depth, dtype=np.float64)
    scaled = np.rint(d * DEPTH_PNG_SCALE)
    ok = np.isfinite(scaled) & (scaled > 0) & (scaled <= UINT16_MAX)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    return np.where(ok, scaled, 0).astype(np.uint16)


def colormap(values: np.ndarray) -> np.ndarray:
    """[...] floats in [0, 1] -> [..., 3] uint8 RGB along the depth ramp (values outside are clipped)."""
    v = np.clip(np.nan_to_num(np.asarray(values, np.float64), nan=0.0), 0.0, 1.0)
    pos = v * (len(_RAMP) - 1)
    lo = np.minimum(np.floor(pos).astype(np.int64), len(_RAMP) - 2)
    frac = (pos - lo)[..., None]
    rgb = _RAMP[lo] * (1.0 - frac) + _RAMP[lo + 1] * frac
    return np.rint(rgb).astype(np.uint8)


def depth_range(depth: np.ndarray, valid: np.ndarray | None = None, percentiles=(2.0, 98.0)) -> tuple[float, float]:
    """Robust (near, far) of the valid, finite, positive depths (model units); (0, 1) when there are none."""
    d = np.asarray(depth, np.float64)
    ok = np.isfinite(d) & (d > 0)
    if valid is not None:
        ok &= np.asarray(valid, bool).reshape(d.shape)
    if not ok.any():
        return 0.0, 1.0
    near, far = np.percentile(d[ok], percentiles)
    return float(near), float(max(far, near + 1e-6))


def colorize_depth(depth: np.ndarray, near: float, far: float, valid: np.ndarray | None = None) -> np.ndarray:
    """[H, W] depth -> [H, W, 3] uint8: `near` maps to the bright end, `far` to the dark end; invalid
    (masked, non-finite, <= 0) pixels are black."""
    d = np.asarray(depth, np.float64)
    rgb = colormap((d - near) / max(far - near, 1e-12))
    ok = np.isfinite(d) & (d > 0)
    if valid is not None:
        ok &= np.asarray(valid, bool)
    rgb[~ok] = 0
    return rgb


def write_depth_maps(
    out_dir: str | Path,
    depth: np.ndarray,
    valid: np.ndarray | None = None,
    names: list[str] | None = None,
    vis_dir: str | Path | None = None,
) -> list[Path]:
    """Write depth [S, H, W] (or [S, H, W, 1], model units) as `<name>.png` (uint16, depth x DEPTH_PNG_SCALE)
    and `<name>.npy` (float32); with `vis_dir`, also `<vis_dir>/<name>.png`, 8-bit colour over one range
    for the whole sequence (so colours compare across frames).

    `valid` [S, H, W] bool marks pixels to keep in the PNGs (e.g. confident ones); the .npy keeps all values.
    Names default to frame_000000, frame_000001, ... Returns the 16-bit PNG paths.
    """
    from PIL import Image

    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim == 4:
        depth = depth[..., 0]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = names or [f"frame_{i:06d}" for i in range(len(depth))]
    near, far = depth_range(depth, valid)
    if vis_dir is not None:
        vis_dir = Path(vis_dir)
        vis_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, (d, name) in enumerate(zip(depth, names, strict=False)):
        keep = None if valid is None else valid[i]
        mm = depth_to_millimetres(d, keep)
        png = out_dir / f"{name}.png"
        Image.fromarray(mm).save(png)  # uint16 array -> 16-bit greyscale PNG
        np.save(out_dir / f"{name}.npy", d)
        if vis_dir is not None:
            Image.fromarray(colorize_depth(d, near, far, keep)).save(vis_dir / f"{name}.png")
        paths.append(png)
    return paths
