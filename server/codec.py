"""Frame bytes -> RGB8 pixels -> model input (the tensor codec and enum tables: `xstreamvggt.wire`).

Everything that can go wrong with client bytes raises `FrameError` with the gRPC status code
the client should get; nothing here raises anything else for bad input.
"""

from __future__ import annotations

import io
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import grpc
import numpy as np

from xstreamvggt import images
from xstreamvggt.v1 import reconstruction_pb2 as pb
from xstreamvggt.wire import decode_tensor

_MAGIC = {b"\x89PNG\r\n\x1a\n": "PNG", b"\xff\xd8\xff": "JPEG"}


class FrameError(Exception):
    """Bad frame from a client: `code` is the gRPC status to end its session with."""

    def __init__(self, code: grpc.StatusCode, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


# ---- frames ----
@dataclass(frozen=True)
class CheckedFrame:
    """A frame whose size and layout were checked without decoding its pixels (for an encoded
    image: from its header only). `decode()` does the costly part: run it inside the decode pool."""

    sequence_number: int
    kind: str  # raw | encoded | pixels
    width: int
    height: int
    _decode: Callable[[], np.ndarray]

    def decode(self) -> np.ndarray:
        """`[height, width, 3]` uint8 RGB (8-bit input) or float32 in [0, 1] (`pixels`, 16-bit
        PNG). Raises FrameError (INVALID_ARGUMENT) for corrupt data."""
        return self._decode()


def check_frame(frame: pb.Frame, width: int, height: int, max_pixels: int) -> CheckedFrame:
    """Check a `Frame` against the session's `width` x `height` and the server's `max_pixels`
    before anything is decoded: raw and float frames by their declared size and byte count,
    JPEG/PNG by the size in their header (Pillow reads it without decoding; images above
    Pillow's decompression-bomb limit are refused there too). Raises FrameError
    (INVALID_ARGUMENT) for empty, unrecognised, oversized or wrongly sized frames."""
    kind = frame.WhichOneof("image")
    seq = frame.sequence_number
    if kind == "raw":
        return _check_raw(seq, frame.raw, width, height, max_pixels)
    if kind == "encoded":
        return _check_encoded(seq, frame.encoded, width, height, max_pixels)
    if kind == "pixels":
        return _check_pixels(seq, frame.pixels, width, height, max_pixels)
    raise FrameError(grpc.StatusCode.INVALID_ARGUMENT, f"frame {seq} has no image (set `encoded` or `raw`)")


def decode_frame(frame: pb.Frame, width: int, height: int, max_pixels: int) -> np.ndarray:
    """A `Frame` -> `[height, width, 3]` uint8 RGB for 8-bit images (raw, 8-bit JPEG/PNG), float32 in
    [0, 1] for `pixels` frames and 16-bit PNGs: read as `xstreamvggt.images.rgb_array` reads them (the
    client's and `reconstruct`'s readers). `check_frame` then `decode`; raises FrameError
    (INVALID_ARGUMENT) for empty, corrupt, oversized or wrongly sized images."""
    return check_frame(frame, width, height, max_pixels).decode()


def _check_size(seq: int, w: int, h: int, width: int, height: int, max_pixels: int) -> None:
    if w * h > max_pixels:
        raise FrameError(grpc.StatusCode.INVALID_ARGUMENT,
                         f"frame {seq} is {w}x{h} = {w * h} pixels, above the server's limit of {max_pixels}")
    if (w, h) != (width, height):
        raise FrameError(grpc.StatusCode.INVALID_ARGUMENT,
                         f"frame {seq} is {w}x{h}, but the session was opened for {width}x{height} frames")


def _check_raw(seq: int, raw: pb.RawImage, width: int, height: int, max_pixels: int) -> CheckedFrame:
    _check_size(seq, raw.width, raw.height, width, height, max_pixels)
    expected = raw.width * raw.height * 3
    if len(raw.data) != expected:
        raise FrameError(grpc.StatusCode.INVALID_ARGUMENT,
                         f"raw frame {seq} has {len(raw.data)} bytes; {raw.width}x{raw.height} RGB8 needs {expected}")
    data, w, h = raw.data, raw.width, raw.height
    return CheckedFrame(seq, "raw", w, h, lambda: np.frombuffer(data, dtype=np.uint8).reshape(h, w, 3))


def _check_pixels(seq: int, tensor: pb.Tensor, width: int, height: int, max_pixels: int) -> CheckedFrame:
    """Float pixels `[H, W, 3]` in [0, 1] (no 8-bit rounding)."""
    shape = list(tensor.shape)
    if tensor.dtype != pb.DTYPE_FLOAT32 or len(shape) != 3 or shape[2] != 3:
        raise FrameError(grpc.StatusCode.INVALID_ARGUMENT,
                         f"frame {seq}: pixels must be a DTYPE_FLOAT32 tensor [H, W, 3], got dtype "
                         f"{pb.DType.Name(tensor.dtype) if tensor.dtype in pb.DType.values() else tensor.dtype} "
                         f"shape {shape}")
    _check_size(seq, shape[1], shape[0], width, height, max_pixels)

    def decode() -> np.ndarray:
        try:
            arr = decode_tensor(tensor)
        except ValueError as e:
            raise FrameError(grpc.StatusCode.INVALID_ARGUMENT, f"frame {seq}: {e}") from None
        if not np.isfinite(arr).all() or arr.min() < 0.0 or arr.max() > 1.0:
            raise FrameError(grpc.StatusCode.INVALID_ARGUMENT,
                             f"frame {seq}: pixels must be finite values in [0, 1]")
        return arr

    return CheckedFrame(seq, "pixels", shape[1], shape[0], decode)


_IMAGE_ERRORS: tuple[type[BaseException], ...] = (OSError, ValueError, SyntaxError)


def _check_encoded(seq: int, data: bytes, width: int, height: int, max_pixels: int) -> CheckedFrame:
    from PIL import Image, UnidentifiedImageError

    if not data:
        raise FrameError(grpc.StatusCode.INVALID_ARGUMENT, f"frame {seq}: image is empty (0 bytes)")
    fmt = next((name for magic, name in _MAGIC.items() if data.startswith(magic)), None)
    if fmt is None:
        raise FrameError(grpc.StatusCode.INVALID_ARGUMENT,
                         f"frame {seq}: image is neither JPEG nor PNG (unrecognised leading bytes)")
    errors: tuple[type[BaseException], ...] = (UnidentifiedImageError, Image.DecompressionBombError,
                                               Image.DecompressionBombWarning, *_IMAGE_ERRORS)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)  # a bomb is refused, not decoded
            img = Image.open(io.BytesIO(data), formats=[fmt])  # reads the header only
    except errors as e:
        raise FrameError(grpc.StatusCode.INVALID_ARGUMENT, f"frame {seq}: corrupt {fmt} image: {e}") from None
    w, h = img.size
    _check_size(seq, w, h, width, height, max_pixels)

    def decode() -> np.ndarray:
        try:
            img.load()
            return images.rgb_array(img)  # only RGBA composited onto white, as the official loader does
        except errors as e:
            raise FrameError(grpc.StatusCode.INVALID_ARGUMENT, f"frame {seq}: corrupt {fmt} image: {e}") from None
        finally:
            img.close()

    return CheckedFrame(seq, "encoded", w, h, decode)


model_input_size = images.model_input_size  # (H, W) of the model input for frames of H x W; the one size rule


def to_model_input(rgb: np.ndarray, mode: str, target: int):
    """`[H, W, 3]` uint8 (or float32 in [0, 1]) -> `[3, H', W']` float32 torch tensor in [0, 1]
    (`xstreamvggt.images.to_model_input`: bit-identical to the official loader for 8-bit frames;
    `none` keeps the frame, uint8 / 255)."""
    from xstreamvggt.preprocess import to_tensor

    hwc, _mapping = images.to_model_input(rgb, target, mode)
    return to_tensor(hwc)


# ---- helpers for clients and tests ----
def raw_frame(rgb: np.ndarray, sequence_number: int, client_timestamp_us: int = 0) -> pb.Frame:
    """`[H, W, 3]` uint8 -> a raw `Frame`."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    h, w = rgb.shape[:2]
    return pb.Frame(sequence_number=sequence_number, client_timestamp_us=client_timestamp_us,
                    raw=pb.RawImage(data=rgb.tobytes(), width=w, height=h))
