"""Per-frame depth maps: 16-bit PNG in millimetres (0 = invalid) and float32 .npy."""

from __future__ import annotations

from pathlib import Path

import numpy as np

UINT16_MAX_MM = 65535


def depth_to_millimetres(depth: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """[H, W] depth in metres -> [H, W] uint16 millimetres; 0 where invalid, non-finite, <= 0 or > 65.535 m."""
    d = np.asarray(depth, dtype=np.float64)
    mm = np.rint(d * 1000.0)
    ok = np.isfinite(mm) & (mm > 0) & (mm <= UINT16_MAX_MM)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    return np.where(ok, mm, 0).astype(np.uint16)


def write_depth_maps(
    out_dir: str | Path,
    depth: np.ndarray,
    valid: np.ndarray | None = None,
    names: list[str] | None = None,
) -> list[Path]:
    """Write depth [S, H, W] (or [S, H, W, 1], metres) as `<name>.png` (uint16 mm) and `<name>.npy` (float32).

    `valid` [S, H, W] bool marks pixels to keep in the PNG (e.g. confident ones); the .npy keeps all values.
    Names default to frame_000000, frame_000001, ... Returns the PNG paths.
    """
    from PIL import Image

    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim == 4:
        depth = depth[..., 0]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = names or [f"frame_{i:06d}" for i in range(len(depth))]
    paths = []
    for i, (d, name) in enumerate(zip(depth, names, strict=False)):
        mm = depth_to_millimetres(d, None if valid is None else valid[i])
        png = out_dir / f"{name}.png"
        Image.fromarray(mm).save(png)  # uint16 array -> 16-bit greyscale PNG
        np.save(out_dir / f"{name}.npy", d)
        paths.append(png)
    return paths
