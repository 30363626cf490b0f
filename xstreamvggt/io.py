"""Reading recorded sequences: a folder of images, a video file, or an `.npz` of model inputs.

`open_sequence(path, ...)` checks the input up front (clear `InputError`s) and returns a
`FrameSequence` whose frames are produced lazily, one `[3, H, W]` float32 model input at a time,
so long videos never sit in memory whole.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .images import (
    IMAGE_SUFFIXES,
    PATCH_SIZE,
    VIDEO_SUFFIXES,
    ImageReadError,
    PixelMapping,
    list_image_files,
    read_image_file,
    read_npz_images,
    to_model_input,
)
from .preprocess import preprocess_image, to_tensor

__all__ = ["IMAGE_SUFFIXES", "VIDEO_SUFFIXES", "Frame", "FrameSequence", "InputError", "open_sequence"]


class InputError(ValueError):
    """An input sequence that cannot be read (the message names the file and the problem)."""


@dataclass
class Frame:
    """One model-input frame: ``image [3, H, W]`` float32 in [0, 1], where it came from, and the
    pixel mapping back to the original (None when the input already was model input)."""

    image: torch.Tensor
    name: str
    mapping: PixelMapping | None


@dataclass
class FrameSequence:
    """A lazily read sequence; ``num_frames`` is how many frames it will produce (None when a
    video does not say)."""

    kind: str  # "images" | "video" | "npz"
    source: Path
    num_frames: int | None
    _frames: Callable[[], Iterator[Frame]]

    def __iter__(self) -> Iterator[Frame]:
        return self._frames()


def open_sequence(path: str | Path, target: int = 518, mode: str = "crop",
                  max_frames: int | None = None) -> FrameSequence:
    """Open a folder of images (natural sort order), a video, or an ``.npz`` with ``images``
    ``[S, 3, H, W]`` uint8 or float in [0, 1] (used as model input as is, uint8 / 255, when H and W
    are multiples of the patch size, else preprocessed). Images and video frames are preprocessed
    with (target, mode); files are read with `xstreamvggt.images`, the readers the client uses."""
    path = Path(path)
    if max_frames is not None and max_frames < 1:
        raise InputError(f"max_frames must be >= 1, got {max_frames}")
    if not path.exists():
        raise InputError(f"input not found: {path}")
    if path.is_dir():
        return _image_folder(path, target, mode, max_frames)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return _npz(path, target, mode, max_frames)
    if suffix in VIDEO_SUFFIXES:
        return _video(path, target, mode, max_frames)
    if suffix in IMAGE_SUFFIXES:
        raise InputError(f"{path} is a single image; put the frames of a sequence into one folder")
    raise InputError(f"unsupported input {path}: expected a folder of images, a video "
                     f"({', '.join(VIDEO_SUFFIXES)}) or an .npz with 'images'")


# ---------------------------------------------------------------- image folders

def _image_folder(path: Path, target: int, mode: str, max_frames: int | None) -> FrameSequence:
    files = list_image_files(path)
    if not files:
        raise InputError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in folder {path}")
    files = files[:max_frames] if max_frames else files

    def frames() -> Iterator[Frame]:
        size = None
        for f in files:
            try:
                pixels = read_image_file(f)
            except ImageReadError as e:
                raise InputError(str(e)) from None
            image, mapping = preprocess_image(pixels, target, mode)
            size = _same_size(size, image, f.name)
            yield Frame(image, f.name, mapping)

    return FrameSequence("images", path, len(files), frames)


def _same_size(size: tuple | None, image: torch.Tensor, name: str) -> tuple:
    here = tuple(image.shape[1:])
    if size is not None and here != size:
        raise InputError(f"{name} gives a {here[0]}x{here[1]} model input but the sequence is {size[0]}x{size[1]}: "
                         f"all frames need the same aspect ratio (or use --resize pad)")
    return here


# ---------------------------------------------------------------- videos

def first_line(e: BaseException) -> str:
    """The first line of an exception's message (its type's name if it has none): one line for our errors."""
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def _video(path: Path, target: int, mode: str, max_frames: int | None) -> FrameSequence:
    try:
        import imageio.v3 as iio
        import imageio_ffmpeg  # noqa: F401  (the plugin that decodes mp4/mov/...)
    except ImportError:
        raise InputError(f"reading video {path.name} needs imageio and imageio-ffmpeg: "
                         f"pip install 'xstreamvggt[video]'") from None
    try:
        props = iio.improps(path)
    except Exception as e:  # imageio raises plugin-specific errors for broken files
        raise InputError(f"cannot read video {path}: {first_line(e)}") from None
    # frames in the file (grey or palette GIFs report [n, H, W]); ffmpeg often reports inf
    count = getattr(props, "n_images", None)
    if count is None and getattr(props, "is_batch", False) and props.shape:
        count = props.shape[0]
    count = int(count) if count is not None and np.isfinite(count) else None
    if count is not None and max_frames:
        count = min(count, max_frames)

    def frames() -> Iterator[Frame]:
        size = None
        produced = 0
        try:
            for i, arr in enumerate(iio.imiter(path)):
                if max_frames and i >= max_frames:
                    break
                # [H, W] grey / palette frames and [H, W, 4] RGBA go to preprocess_image as they are
                image, mapping = preprocess_image(np.asarray(arr), target, mode)
                size = _same_size(size, image, f"frame {i}")
                produced += 1
                yield Frame(image, f"{path.name}#{i}", mapping)
        except InputError:
            raise
        except Exception as e:
            raise InputError(f"cannot decode video {path}: {first_line(e)}") from None
        if produced == 0:
            raise InputError(f"video {path} has no frames")

    return FrameSequence("video", path, count, frames)


# ---------------------------------------------------------------- npz of model inputs

def _npz(path: Path, target: int, mode: str, max_frames: int | None) -> FrameSequence:
    try:
        images = read_npz_images(path)
    except ImageReadError as e:
        raise InputError(str(e)) from None
    if max_frames:
        images = images[:max_frames]
    h, w = images.shape[2:]
    as_is = h % PATCH_SIZE == 0 and w % PATCH_SIZE == 0

    def frames() -> Iterator[Frame]:
        for i, img in enumerate(images):
            hwc, mapping = to_model_input(img.transpose(1, 2, 0), target, "none" if as_is else mode)
            yield Frame(to_tensor(hwc), f"{path.name}[{i}]", None if as_is else mapping)

    return FrameSequence("npz", path, len(images), frames)
