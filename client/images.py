"""Images -> model input with numpy and Pillow only (no torch): readers, the size rule, the resize.

Everything that turns pixels into model input lives here, so `reconstruct` (`xstreamvggt.io`), the
server (`xstreamvggt_server.codec`) and the client (`xstreamvggt_client.sources` / `runner`) give the
same tensor for the same bytes, and a robot can run the client without torch.
`xstreamvggt.preprocess.preprocess_image` wraps `to_model_input` into a torch tensor.

Two pixel paths:

- **8-bit** (uint8 arrays, 8-bit PIL images, JPEG/PNG files, raw RGB8 frames, and float input whose
  every value is an exact 8-bit level k/255): exactly the official StreamVGGT loader. PIL modes:
  only ``RGBA`` is composited onto white; every other mode (``LA``, ``P`` with transparency included)
  is ``convert("RGB")``. The 8-bit RGB image is resized with PIL ``BICUBIC`` (two passes, each
  rounded and clipped to 0..255), then divided by 255.
- **float** (16-bit images, float arrays in [0, 1]): each channel is resized in float32 with the same
  PIL bicubic filter and clipped to [0, 1]; no 8-bit rounding is forced on it.

The size rule (`model_input_size`, `resize_geometry`), modes as in the official loader:

- ``crop``: the width becomes ``target``; the height keeps the aspect ratio, rounded to a multiple
  of the patch size; if that height exceeds ``target`` the centre ``target`` rows are kept
  (first kept row ``(new_h - target) // 2``).
- ``pad``: the long side becomes ``target``, the short side keeps the aspect ratio (rounded the same
  way), and the image is padded with white (1.0) to ``target`` x ``target``, top/left getting the
  smaller half.
- ``none``: the frame already is model input: its size is kept, and a side that is not a multiple
  of the patch size is refused (ValueError), not resized.

Pixel coordinates follow the intrinsics' convention (the one `geometry.unproject_depth` uses):
pixel (row i, column j) sits at (u, v) = (j, i), so resizing about pixel centres is the affine map
``u_model = scale_x * u_orig + offset_x`` (likewise for v) that `PixelMapping` stores.
"""

from __future__ import annotations

import io
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

# StreamVGGT's patch: model-input sides are multiples of it (`ModelConfig().patch_size`, which
# tests/test_wire.py keeps equal; this module ships in the torch-free client distribution).
PATCH_SIZE: int = 14
RESIZE_MODES = ("crop", "pad")  # how frames of any size become model input
INPUT_MODES = (*RESIZE_MODES, "none")  # `none`: frames already are model input

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff")
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".gif")

# A crop-mode resize taller than this many pixels is computed for the kept rows only (an image
# hundreds of times taller than wide must not become a huge intermediate); below it, the whole
# image is resized and then cropped, as the official loader does, so the result is bit-identical.
_FULL_RESIZE_MAX_PIXELS = 1 << 24
_EXIF_ORIENTATION = 0x0112


class ImageReadError(ValueError):
    """A file that cannot be read as an image or image array (the message names it and the problem)."""


# ---------------------------------------------------------------- pixel mapping

@dataclass(frozen=True)
class PixelMapping:
    """Affine map between original-image pixels and model-input pixels, per axis.

    ``u_model = scale_x * u_orig + offset_x``, ``v_model = scale_y * v_orig + offset_y``
    (pixel-centre coordinates: pixel (i, j) is (u, v) = (j, i)).
    """

    orig_size: tuple[int, int]  # (H, W) of the original image
    model_size: tuple[int, int]  # (H, W) of the model input
    scale_x: float
    scale_y: float
    offset_x: float
    offset_y: float

    @property
    def matrix(self) -> np.ndarray:
        """[3, 3] float64 homogeneous map original pixels -> model-input pixels."""
        return np.array([[self.scale_x, 0.0, self.offset_x],
                         [0.0, self.scale_y, self.offset_y],
                         [0.0, 0.0, 1.0]])

    def to_model(self, uv: Any) -> np.ndarray:
        """Original pixel coordinates ``[..., 2]`` (u, v) -> model-input pixel coordinates."""
        uv = np.asarray(uv, dtype=np.float64)
        return np.stack([uv[..., 0] * self.scale_x + self.offset_x,
                         uv[..., 1] * self.scale_y + self.offset_y], axis=-1)

    def to_original(self, uv: Any) -> np.ndarray:
        """Model-input pixel coordinates ``[..., 2]`` (u, v) -> original pixel coordinates."""
        uv = np.asarray(uv, dtype=np.float64)
        return np.stack([(uv[..., 0] - self.offset_x) / self.scale_x,
                         (uv[..., 1] - self.offset_y) / self.scale_y], axis=-1)

    def intrinsic_to_original(self, intrinsic: Any) -> np.ndarray:
        """Intrinsics ``[..., 3, 3]`` in model-input pixels -> the same camera in original pixels."""
        k = np.asarray(intrinsic, dtype=np.float64)
        return np.linalg.inv(self.matrix) @ k

    def intrinsic_to_model(self, intrinsic: Any) -> np.ndarray:
        """Intrinsics ``[..., 3, 3]`` in original pixels -> model-input pixels."""
        return self.matrix @ np.asarray(intrinsic, dtype=np.float64)


# ---------------------------------------------------------------- the size rule

@dataclass(frozen=True)
class ResizeGeometry:
    """Where an image of ``orig`` (H, W) lands in the model input: it is resized to ``resized``
    (H, W), then placed with its top-left pixel at ``offset`` (top, left) of a ``size`` (H, W)
    canvas (a negative top: crop mode cut that many rows off the top)."""

    orig: tuple[int, int]
    resized: tuple[int, int]
    size: tuple[int, int]
    offset: tuple[int, int]

    def mapping(self) -> PixelMapping:
        (h, w), (new_h, new_w), (top, left) = self.orig, self.resized, self.offset
        sx, sy = new_w / w, new_h / h
        # resizing maps pixel centres: (u + 0.5) * s - 0.5
        return PixelMapping(orig_size=self.orig, model_size=self.size, scale_x=sx, scale_y=sy,
                            offset_x=0.5 * (sx - 1.0) + left, offset_y=0.5 * (sy - 1.0) + top)


def max_target_size(img_size: int = 518) -> int:
    """The largest model-input side (pixels) a model trained at ``img_size`` takes: twice it. A frame's
    tokens, and its activation memory, grow with the square of the side."""
    return 2 * img_size


# For the official model (`ModelConfig().img_size` 518): what clients check before they send.
MAX_TARGET_SIZE: int = max_target_size()

# The largest frame (width * height, pixels) a server decodes by default (`serve --max-frame-pixels`).
DEFAULT_MAX_FRAME_PIXELS: int = 4096 * 4096


def check_target(target: int, patch_size: int = PATCH_SIZE, max_target: int = MAX_TARGET_SIZE,
                 name: str = "target size") -> None:
    """ValueError unless ``target`` (pixels) is a positive multiple of the patch size, at most ``max_target``;
    the message calls it ``name`` (e.g. the flag that set it)."""
    if target < patch_size or target % patch_size or target > max_target:
        raise ValueError(f"{name} must be a positive multiple of {patch_size} up to {max_target}, got {target}")


def resize_geometry(height: int, width: int, mode: str, target: int = 518,
                    patch_size: int = PATCH_SIZE) -> ResizeGeometry:
    """The size rule for a ``height`` x ``width`` image (pixels) in ``mode`` (crop, pad or none)."""
    _check_mode(mode)
    if height < 1 or width < 1:
        raise ValueError(f"empty image ({height}x{width})")
    if mode == "none":
        if height % patch_size or width % patch_size:
            raise ValueError(f"preprocess mode 'none' keeps the image's size, so both sides must be multiples of "
                             f"the patch size {patch_size}; got {height}x{width} (height x width): use mode "
                             f"'crop' or 'pad' to resize it")
        return ResizeGeometry((height, width), (height, width), (height, width), (0, 0))
    check_target(target, patch_size)

    def rounded(x: float) -> int:  # round(x / patch) * patch (Python's round), at least one patch
        return max(patch_size, int(round(x / patch_size)) * patch_size)

    if mode == "crop" or width >= height:
        new_w, new_h = target, rounded(height * target / width)
    else:
        new_h, new_w = target, rounded(width * target / height)
    if mode == "crop":
        return ResizeGeometry((height, width), (new_h, new_w), (min(new_h, target), new_w),
                              (-((new_h - target) // 2) if new_h > target else 0, 0))
    return ResizeGeometry((height, width), (new_h, new_w), (target, target),
                          ((target - new_h) // 2, (target - new_w) // 2))


def _check_mode(mode: str) -> None:
    if mode not in INPUT_MODES:
        raise ValueError(f"unknown preprocess mode {mode!r}; choose one of {', '.join(INPUT_MODES)}")


def model_input_size(height: int, width: int, mode: str, target: int = 518,
                     patch_size: int = PATCH_SIZE) -> tuple[int, int]:
    """(H, W) of the model input for frames of ``height`` x ``width`` pixels in ``mode``."""
    return resize_geometry(height, width, mode, target, patch_size).size


# ---------------------------------------------------------------- any image -> RGB array

def rgb_array(img: Any) -> np.ndarray:
    """Any supported image -> ``[H, W, 3]``: uint8 for 8-bit input (the 8-bit path), float32 in
    [0, 1] for 16-bit and float input (the float path).

    img: a ``PIL.Image`` of any mode, or a numpy array ``[H, W, 3]`` (uint8, uint16, or float in
    [0, 1]); ``[H, W]`` / ``[H, W, 1]`` grey is replicated, ``[H, W, 4]`` RGBA composited onto white.
    Float input whose values all are exact 8-bit levels (``uint8 / 255`` in float32) is that 8-bit
    image and takes the 8-bit path, so it gives the same model input as the uint8 array.
    """
    if isinstance(img, Image.Image):
        return _pil_rgb(img)
    arr = np.asarray(img)
    if arr.ndim == 3 and arr.shape[2] == 1:  # [H, W, 1] grey (e.g. cv2 / imageio single-channel reads)
        arr = arr[..., 0]
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=2)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4):
        raise ValueError(f"expected an RGB image [H, W, 3], got shape {list(arr.shape)}")
    if arr.dtype.kind == "u" and arr.dtype.itemsize == 2:  # 16-bit PNG/TIFF (any byte order)
        arr = arr.astype(np.float32) / np.float32(65535)
    elif np.issubdtype(arr.dtype, np.floating):
        arr = _checked_float(arr)
        levels = _as_8bit(arr)
        arr = levels if levels is not None else arr
    elif arr.dtype != np.uint8:
        raise ValueError(f"unsupported image dtype {arr.dtype}; use uint8, uint16 or float in [0, 1]")
    if arr.shape[2] == 3:
        return np.ascontiguousarray(arr)
    if arr.dtype == np.uint8:  # the same compositing as a PIL RGBA image
        return _pil_rgb(Image.fromarray(np.ascontiguousarray(arr), "RGBA"))
    alpha = arr[..., 3:4]
    return np.ascontiguousarray(arr[..., :3] * alpha + (1.0 - alpha), dtype=np.float32)


def _checked_float(arr: np.ndarray) -> np.ndarray:
    arr = arr.astype(np.float32, copy=False)
    if not np.isfinite(arr).all():
        raise ValueError("image contains NaN or infinite values")
    if arr.size and (arr.min() < 0.0 or arr.max() > 1.0):
        raise ValueError(f"float images must lie in [0, 1], got [{arr.min():.3g}, {arr.max():.3g}]")
    return arr


def _as_8bit(arr: np.ndarray) -> np.ndarray | None:
    """float32 [0, 1] -> the uint8 image it exactly is (``uint8 / 255``), or None if it is not one."""
    levels = np.rint(arr * np.float32(255)).astype(np.uint8)
    return levels if np.array_equal(levels.astype(np.float32) / np.float32(255), arr) else None


def _pil_rgb(img: Image.Image) -> np.ndarray:
    """A PIL image -> ``[H, W, 3]`` uint8, as the official loader reads it (only ``RGBA`` composited
    onto white); 16-bit, 32-bit and float grey modes -> float32 in [0, 1] (convert('RGB') would
    saturate them)."""
    if img.mode.startswith("I;16"):
        return rgb_array(np.asarray(img))
    if img.mode == "I":  # 32-bit grey, what Pillow makes of many 16-bit PNGs
        arr = np.asarray(img)
        if arr.size and (arr.min() < 0 or arr.max() > 65535):
            raise ValueError(f"32-bit grey image values must lie in [0, 65535], got [{arr.min()}, {arr.max()}]")
        return rgb_array(arr.astype(np.uint16))
    if img.mode == "F":  # float grey: checked against [0, 1] like float arrays
        return rgb_array(np.asarray(img, dtype=np.float32))
    if img.mode == "RGBA":
        img = Image.alpha_composite(Image.new("RGBA", img.size, (255, 255, 255, 255)), img)
    return np.asarray(img.convert("RGB"), dtype=np.uint8)


# ---------------------------------------------------------------- resize

def to_model_input(img: Any, target: int = 518, mode: str = "crop",
                   patch_size: int = PATCH_SIZE) -> tuple[np.ndarray, PixelMapping]:
    """One image -> ``([H', W', 3] float32 in [0, 1], PixelMapping)``, H' and W' multiples of the
    patch size (``none``: the image as it is, ``uint8 / 255`` or float unchanged; its sides must
    already be multiples of the patch size, or ValueError says so).

    img: anything `rgb_array` takes. 8-bit input is resized as 8-bit RGB (bit-identical to the
    official loader), 16-bit and float input in float32 (see the module docstring).
    """
    _check_mode(mode)
    if mode != "none":
        check_target(target, patch_size)
    rgb = rgb_array(img)
    geo = resize_geometry(rgb.shape[0], rgb.shape[1], mode, target, patch_size)
    (new_h, new_w), (out_h, out_w), (top, left) = geo.resized, geo.size, geo.offset
    rows = (-top, out_h) if top < 0 else None  # crop mode: the kept rows of the resized image
    if rgb.dtype == np.uint8:
        resized = _to_float(_resize_rgb8(rgb, new_h, new_w, rows))
    else:
        resized = _resize_float(rgb, new_h, new_w, rows)
    if geo.size == resized.shape[:2]:
        out = resized
    else:  # pad mode: white canvas
        out = np.ones((out_h, out_w, 3), dtype=np.float32)
        out[top:top + new_h, left:left + new_w] = resized
    return np.ascontiguousarray(out), geo.mapping()


def _to_float(rgb8: np.ndarray) -> np.ndarray:
    """uint8 -> float32 ``/ 255`` (what ToTensor does)."""
    return rgb8.astype(np.float32) / np.float32(255)


def _resize_rgb8(rgb: np.ndarray, new_h: int, new_w: int, rows: tuple[int, int] | None = None) -> np.ndarray:
    """PIL bicubic resize of ``[H, W, 3]`` uint8 to ``[new_h, new_w, 3]`` uint8; ``rows`` = (first,
    count) of the resized rows to return instead of all."""
    h, w = rgb.shape[:2]
    if rows is None or new_h * new_w <= _FULL_RESIZE_MAX_PIXELS:
        out = np.asarray(Image.fromarray(rgb, "RGB").resize((new_w, new_h), Image.Resampling.BICUBIC))
        return out if rows is None else out[rows[0]:rows[0] + rows[1]]
    # Very tall image: the horizontal pass (row by row, exact) on the source rows the kept rows
    # need, then the vertical pass over a box of them (its centres may round differently: a rare
    # one-level difference from resizing everything).
    first, count = rows
    sy = new_h / h
    support = 2.0 * max(1.0, 1.0 / sy) + 2.0  # bicubic reaches 2 source pixels (scaled when shrinking)
    r0 = max(0, int(np.floor(first / sy - support)))
    r1 = min(h, int(np.ceil((first + count) / sy + support)))
    band = Image.fromarray(np.ascontiguousarray(rgb[r0:r1]), "RGB")
    band = band.resize((new_w, r1 - r0), Image.Resampling.BICUBIC)
    box = (0.0, first / sy - r0, float(new_w), (first + count) / sy - r0)
    return np.asarray(band.resize((new_w, count), Image.Resampling.BICUBIC, box=box))


def _resize_float(rgb: np.ndarray, new_h: int, new_w: int, rows: tuple[int, int] | None = None) -> np.ndarray:
    """Bicubic resize (PIL's filter, per channel in float32) of ``[H, W, 3]`` float32 to
    ``[new_h, new_w, 3]``, clipped to [0, 1]; ``rows`` = (first, count) of the resized rows to
    compute instead of all (a box of the source: same samples, no huge intermediate)."""
    h, w = rgb.shape[:2]
    if rows is None and (h, w) == (new_h, new_w):
        return rgb.copy()
    out_h, box = new_h, None
    if rows is not None:
        sy = new_h / h
        out_h, box = rows[1], (0.0, rows[0] / sy, float(w), (rows[0] + rows[1]) / sy)
    chans = [np.asarray(Image.fromarray(np.ascontiguousarray(rgb[..., c])).resize(
        (new_w, out_h), Image.Resampling.BICUBIC, box=box)) for c in range(3)]
    return np.clip(np.stack(chans, axis=2), 0.0, 1.0).astype(np.float32)


# ---------------------------------------------------------------- files

def natural_key(name: str) -> list:
    """Sort key putting "2.jpg" before "10.jpg"."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def list_image_files(folder: Path) -> list[Path]:
    """The image files of a folder in natural order; hidden files are skipped (macOS leaves
    "._0.jpg" resource forks next to copied photos)."""
    return sorted((p for p in folder.iterdir()
                   if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")),
                  key=lambda p: natural_key(p.name))


@dataclass(frozen=True)
class ImageFile:
    """An image file as read: ``image`` upright (EXIF orientation applied: phone photos store
    portrait shots as landscape pixels plus a rotation tag), the file's ``data`` and ``format``
    ("JPEG", "PNG", ...), and whether the orientation turned the decoded pixels (``rotated``)."""

    image: Image.Image
    data: bytes
    format: str | None
    rotated: bool


def open_image(path: Path) -> ImageFile:
    """Read and decode one image file (`ImageReadError` naming it when it cannot be)."""
    from PIL import ImageOps, UnidentifiedImageError

    try:
        data = Path(path).read_bytes()
        with Image.open(io.BytesIO(data)) as im:
            im.load()
            rotated = im.getexif().get(_EXIF_ORIENTATION, 1) != 1
            return ImageFile(ImageOps.exif_transpose(im), data, im.format, rotated)
    except UnidentifiedImageError:  # its message names the BytesIO, not the file
        raise ImageReadError(f"cannot read image {path}: not an image format Pillow knows, or a damaged file") \
            from None
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as e:
        reason = e.strerror if isinstance(e, OSError) and e.strerror else str(e)  # strerror: without the path again
        raise ImageReadError(f"cannot read image {path}: {reason}") from None


def read_image_file(path: Path) -> np.ndarray:
    """An image file -> ``[H, W, 3]`` (`rgb_array`: uint8 for 8-bit files, float32 for 16-bit)."""
    return rgb_array(open_image(path).image)


def read_npz_images(path: Path, key: str = "images") -> np.ndarray:
    """``key`` of an .npz: ``[S, 3, H, W]`` uint8 or float in [0, 1] (checked)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            if key not in data.files:
                raise ImageReadError(f"{path} has no '{key}' array (found: {', '.join(data.files) or 'nothing'})")
            images = data[key]
    except ImageReadError:
        raise
    except (OSError, ValueError, EOFError) as e:
        raise ImageReadError(f"cannot read {path}: {e}") from None
    if images.ndim == 4 and images.shape[0] == 0:
        raise ImageReadError(f"{path}: '{key}' holds no frames (shape {list(images.shape)})")
    if images.ndim != 4 or images.shape[1] != 3 or 0 in images.shape:
        raise ImageReadError(f"{path}: '{key}' must be [S, 3, H, W], got shape {list(images.shape)}")
    if images.dtype == np.uint8:
        return images
    if not np.issubdtype(images.dtype, np.floating):
        raise ImageReadError(f"{path}: '{key}' must be uint8 or float in [0, 1], got {images.dtype}")
    if not np.isfinite(images).all() or images.min() < 0.0 or images.max() > 1.0:
        finite = images[np.isfinite(images)]  # the range of what is a number (all NaN: say so, no numpy warning)
        got = "only NaN or inf" if not finite.size else f"[{finite.min():.3g}, {finite.max():.3g}]" + (
            ", and NaN or inf" if finite.size < images.size else "")
        raise ImageReadError(f"{path}: '{key}' must be finite and lie in [0, 1] (got {got})")
    return images
