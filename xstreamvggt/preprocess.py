"""RGB images of any size -> model input tensors, with the pixel mapping back to the original.

The rule and the pixels come from `xstreamvggt.images` (numpy + Pillow, no torch; shared with the
server and the client): 8-bit input is resized exactly as the official StreamVGGT loader does
(8-bit RGB, PIL bicubic, ``/ 255``), 16-bit and float input in float32. This module adds torch
tensors in and out.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from .images import (
    INPUT_MODES,
    PATCH_SIZE,
    RESIZE_MODES,
    PixelMapping,
    ResizeGeometry,
    model_input_size,
    resize_geometry,
    to_model_input,
)

MODES = RESIZE_MODES

__all__ = ["INPUT_MODES", "MODES", "PATCH_SIZE", "PixelMapping", "ResizeGeometry", "model_input_size",
           "preprocess_image", "resize_geometry", "to_tensor"]


def preprocess_image(img: Any, target: int = 518, mode: str = "crop") -> tuple[torch.Tensor, PixelMapping]:
    """Turn one RGB image into model input.

    img: ``PIL.Image`` (any mode, 16-bit grey included), a numpy array ``[H, W, 3]`` (uint8 0..255,
        uint16 0..65535 or float in [0, 1]; ``[H, W]`` / ``[H, W, 1]`` grey and ``[H, W, 4]`` RGBA are accepted,
        RGBA composited on white), or a torch tensor ``[3, H, W]`` (uint8, or float in [0, 1]).
    mode: ``crop`` or ``pad`` (see `xstreamvggt.images`), or ``none`` (already model input).
    Returns ``([3, H', W'] float32 in [0, 1], PixelMapping)`` with H', W' multiples of the patch size.
    """
    if isinstance(img, torch.Tensor):
        if img.ndim != 3 or img.shape[0] != 3:
            raise ValueError(f"a torch image must be [3, H, W], got {list(img.shape)}")
        img = img.detach().cpu()
        img = (img if img.dtype == torch.uint8 else img.float()).permute(1, 2, 0).numpy()
    hwc, mapping = to_model_input(img, target, mode)
    return to_tensor(hwc), mapping


def to_tensor(hwc: np.ndarray) -> torch.Tensor:
    """``[H, W, 3]`` float32 -> ``[3, H, W]`` float32 tensor (contiguous)."""
    return torch.from_numpy(np.ascontiguousarray(hwc.transpose(2, 0, 1), dtype=np.float32))
