"""Frame sources: a folder of images, a video file, a webcam, or an `.npz` with `images` [S, 3, H, W].

Unlike `xstreamvggt.io` (which yields preprocessed model input for in-process runs), these yield
frames as a camera would send them: original pixels, the file's own JPEG/PNG bytes, timestamps.
Files are read with `xstreamvggt_client.images`, the readers `xstreamvggt.io` uses and the server decodes
with (numpy + Pillow, no torch), so a streamed folder gives the model exactly what `reconstruct` gives.

Every source yields `SourceFrame`s of one size (a session's frames all have the frame size it
was opened with). `paced(frames, fps)` releases them no faster than a camera running at `fps`.
Timestamps are seconds: a video's presentation times, a webcam's capture times (from the first
frame), and `index / fps` for folders and arrays (`fps` = the target FPS, else 30).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from xstreamvggt_client.extras import install_hint
from xstreamvggt_client.images import (
    IMAGE_SUFFIXES,
    VIDEO_SUFFIXES,
    ImageReadError,
    list_image_files,
    open_image,
    read_npz_images,
    rgb_array,
)

DEFAULT_FPS = 30.0


class SourceError(ValueError):
    """The source cannot be opened or read (message names the problem)."""


@dataclass
class SourceFrame:
    """One frame. Exactly one of `rgb` (8-bit images) / `pixels` (16-bit and float images) is set;
    `encoded` is the file's bytes when a JPEG/PNG decodes (on the server) to exactly these pixels."""

    index: int
    name: str  # file-system friendly, e.g. "0.jpg" or "frame_000003"
    timestamp: float  # seconds
    rgb: np.ndarray | None = None  # [H, W, 3] uint8
    pixels: np.ndarray | None = None  # [H, W, 3] float32 in [0, 1]
    encoded: bytes | None = None  # JPEG or PNG file bytes decoding to `rgb` / `pixels`

    @property
    def size(self) -> tuple[int, int]:
        """(H, W) in pixels."""
        a = self.rgb if self.rgb is not None else self.pixels
        assert a is not None, "a SourceFrame has rgb or pixels"
        return int(a.shape[0]), int(a.shape[1])

    def as_float(self) -> np.ndarray:
        """[H, W, 3] float32 in [0, 1] (uint8 / 255, the same conversion the model input uses)."""
        if self.pixels is not None:
            return self.pixels
        assert self.rgb is not None, "a SourceFrame has rgb or pixels"
        return self.rgb.astype(np.float32) / np.float32(255)


class Source:
    """Iterable of `SourceFrame`s with a fixed frame size; `kind` names what it reads."""

    kind = "source"
    live = False  # a camera: frames come at its own rate

    def __init__(self, max_frames: int | None = None) -> None:
        self.max_frames = max_frames
        self._first: SourceFrame | None = None
        self._iter: Iterator[SourceFrame] | None = None
        # Unix time of timestamp 0. Timestamps count seconds from the first frame (index / fps for
        # files, presentation time for videos, time since the first capture for cameras); the wall
        # clock when that frame is read anchors them, so robotics stamps are "now" for a camera and
        # now + the frame period for files, never 1970.
        self.epoch_s: float | None = None

    def _frames(self) -> Iterator[SourceFrame]:
        raise NotImplementedError

    def peek(self) -> SourceFrame:
        """The first frame (read once, then yielded again by iteration)."""
        if self._first is None:
            self._iter = self._frames()
            self._first = next(self._iter, None)
            if self._first is None:
                raise SourceError(f"{self.describe()}: no frames")
            self.epoch_s = time.time() - self._first.timestamp
        return self._first

    def unix_time(self, timestamp: float) -> float:
        """A frame timestamp (seconds) -> Unix seconds (`epoch_s` + timestamp; the first frame is read if needed)."""
        if self.epoch_s is None:
            self.peek()
        assert self.epoch_s is not None
        return self.epoch_s + timestamp

    @property
    def frame_size(self) -> tuple[int, int]:
        """(H, W) of every frame."""
        return self.peek().size

    def __iter__(self) -> Iterator[SourceFrame]:
        first = self.peek()
        H, W = first.size
        frames = [first]
        count = 0
        for frame in _chain(frames, self._iter):
            if self.max_frames is not None and count >= self.max_frames:
                break
            if frame.size != (H, W):
                raise SourceError(
                    f"{self.describe()}: frame {frame.name} is {frame.size[1]}x{frame.size[0]}, but the first "
                    f"frame is {W}x{H}; a session needs frames of one size"
                )
            count += 1
            yield frame

    @property
    def num_frames(self) -> int | None:
        """How many frames iteration will give, when known in advance (None for videos and cameras)."""
        n = self._count()
        if n is None:
            return self.max_frames
        return n if self.max_frames is None else min(n, self.max_frames)

    def _count(self) -> int | None:
        return None

    def describe(self) -> str:
        return self.kind

    def close(self) -> None:
        pass

    def __enter__(self) -> Source:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _chain(first: list, rest: Iterator | None) -> Iterator:
    yield from first
    if rest is not None:
        yield from rest


class FolderSource(Source):
    """Image files in a folder, in natural order (2.jpg before 10.jpg)."""

    kind = "folder"

    def __init__(self, folder: str | Path, fps: float | None = None, max_frames: int | None = None) -> None:
        super().__init__(max_frames)
        self.folder = Path(folder)
        self.fps = fps or DEFAULT_FPS
        self.files = list_image_files(self.folder)
        if not self.files:
            raise SourceError(f"{self.folder}: no images ({', '.join(IMAGE_SUFFIXES)})")

    def describe(self) -> str:
        return f"folder {self.folder}"

    def _count(self) -> int:
        return len(self.files)

    def _frames(self) -> Iterator[SourceFrame]:
        for i, path in enumerate(self.files):
            try:
                file = open_image(path)
            except ImageReadError as e:  # its message names the file
                raise SourceError(str(e)) from None
            try:
                pixels = rgb_array(file.image)
            except ValueError as e:
                raise SourceError(f"cannot read image {path}: {e}") from None
            # JPEG/PNG go over the wire as they are when the server's decoding of the bytes gives these
            # pixels (it reads them with the same rgb_array); an EXIF-rotated photo is sent as pixels.
            encoded = file.data if file.format in ("JPEG", "PNG") and not file.rotated else None
            if pixels.dtype == np.uint8:
                yield SourceFrame(i, path.name, i / self.fps, rgb=pixels, encoded=encoded)
            else:
                yield SourceFrame(i, path.name, i / self.fps, pixels=pixels, encoded=encoded)


class NpzSource(Source):
    """`images` [S, 3, H, W] (float in [0, 1] or uint8) from an .npz file."""

    kind = "npz"

    def __init__(self, path: str | Path, fps: float | None = None, max_frames: int | None = None, key: str = "images"):
        super().__init__(max_frames)
        self.path = Path(path)
        self.fps = fps or DEFAULT_FPS
        try:
            self.images = read_npz_images(self.path, key)
        except ImageReadError as e:
            raise SourceError(str(e)) from None

    def describe(self) -> str:
        return f"npz {self.path}"

    def _count(self) -> int:
        return len(self.images)

    def _frames(self) -> Iterator[SourceFrame]:
        for i, chw in enumerate(self.images):
            hwc = np.ascontiguousarray(np.moveaxis(chw, 0, -1))
            name = f"frame_{i:06d}"
            if hwc.dtype == np.uint8:
                yield SourceFrame(i, name, i / self.fps, rgb=hwc)
                continue
            yield SourceFrame(i, name, i / self.fps, pixels=hwc.astype(np.float32))


def _cv2():
    try:
        import cv2
    except ImportError:
        return None
    return cv2


class VideoSource(Source):
    """A video file, read with OpenCV if installed, else imageio (extra `video`)."""

    kind = "video"

    def __init__(self, path: str | Path, max_frames: int | None = None) -> None:
        super().__init__(max_frames)
        self.path = Path(path)
        if not self.path.is_file():
            raise SourceError(f"{self.path}: no such video file")
        self._reader: Any = None  # the open imageio reader or cv2.VideoCapture

    def describe(self) -> str:
        return f"video {self.path}"

    def _frames(self) -> Iterator[SourceFrame]:
        cv2 = _cv2()
        if cv2 is not None:
            yield from self._frames_cv2(cv2)
            return
        try:
            import imageio.v2 as iio
        except ImportError:
            raise SourceError(
                f"reading videos needs imageio or OpenCV: {install_hint('video')} (or {install_hint('opencv')})"
            ) from None
        try:
            reader: Any = iio.get_reader(str(self.path))  # imageio types its Reader as not iterable
            fps = float(reader.get_meta_data().get("fps") or DEFAULT_FPS)
        except Exception as e:  # imageio raises a variety of plugin errors for unreadable files
            raise SourceError(f"{self.path}: cannot open video: {e}") from None
        self._reader = reader
        for i, frame in enumerate(reader):
            # grey and RGBA frames (GIFs) as `reconstruct` reads them: replicated, composited onto white
            yield SourceFrame(i, f"frame_{i:06d}", i / fps, rgb=rgb_array(np.asarray(frame, dtype=np.uint8)))

    def _frames_cv2(self, cv2) -> Iterator[SourceFrame]:
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise SourceError(f"{self.path}: OpenCV cannot open this video")
        self._reader = cap
        i = 0
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            ts = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
            yield SourceFrame(i, f"frame_{i:06d}", ts, rgb=np.ascontiguousarray(bgr[..., ::-1]))
            i += 1

    def close(self) -> None:
        if self._reader is not None:
            (self._reader.release if hasattr(self._reader, "release") else self._reader.close)()
            self._reader = None


class WebcamSource(Source):
    """A camera by OpenCV index (needs OpenCV, extra `opencv`); timestamps are capture times."""

    kind = "webcam"
    live = True

    def __init__(self, index: int, max_frames: int | None = None, width: int | None = None, height: int | None = None):
        super().__init__(max_frames)
        cv2 = _cv2()
        if cv2 is None:
            raise SourceError(f"a webcam source needs OpenCV: {install_hint('opencv')}")
        self.index = index
        self.cap = cv2.VideoCapture(index)
        if not self.cap.isOpened():
            raise SourceError(f"cannot open camera {index} (is it connected, and free?)")
        if width:
            self.cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        if height:
            self.cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)

    def describe(self) -> str:
        return f"camera {self.index}"

    def _frames(self) -> Iterator[SourceFrame]:
        t0 = None
        i = 0
        while True:
            ok, bgr = self.cap.read()
            if not ok:
                if i == 0:
                    raise SourceError(f"camera {self.index} gave no frame")
                return
            now = time.monotonic()
            t0 = now if t0 is None else t0
            yield SourceFrame(i, f"frame_{i:06d}", now - t0, rgb=np.ascontiguousarray(bgr[..., ::-1]))
            i += 1

    def close(self) -> None:
        self.cap.release()


def open_source(spec: str, *, fps: float | None = None, max_frames: int | None = None) -> Source:
    """A source from a CLI argument: a folder, a video file, an .npz, or a webcam index ("0")."""
    if max_frames is not None and max_frames < 1:
        raise SourceError(f"max_frames must be >= 1, got {max_frames}")
    if spec.isdigit() and not Path(spec).exists():
        return WebcamSource(int(spec), max_frames=max_frames)
    path = Path(spec)
    if path.is_dir():
        return FolderSource(path, fps=fps, max_frames=max_frames)
    if not path.exists():
        raise SourceError(f"{spec}: no such file or folder (or a webcam index like 0)")
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return NpzSource(path, fps=fps, max_frames=max_frames)
    if suffix in VIDEO_SUFFIXES:
        return VideoSource(path, max_frames=max_frames)
    if suffix in IMAGE_SUFFIXES:
        raise SourceError(f"{spec}: a single image; pass its folder to stream every image in it")
    raise SourceError(f"{spec}: unknown source type '{suffix}' "
                      f"(folder, video {', '.join(VIDEO_SUFFIXES)}, .npz, or a webcam index)")


def paced(frames, fps: float | None, clock=time.monotonic, sleep=time.sleep) -> Iterator:
    """Yield from `frames` no faster than `fps` frames per second (like a live camera); None/0 = as fast as read.

    Frame i is released at start + i / fps; a late frame goes at once (no catch-up burst beyond schedule).
    """
    if not fps:
        yield from frames
        return
    period = 1.0 / fps
    start = None
    for i, frame in enumerate(frames):
        now = clock()
        if start is None:
            start = now
        due = start + i * period
        if due > now:
            sleep(due - now)
        elif now - due > period:
            start = now - i * period  # fell behind (slow source/server): re-anchor instead of bursting
        yield frame
