"""What every evaluation data set loader returns, plus the shared file readers."""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence as Seq
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

TASKS = ("depth", "pose", "recon")


class LayoutError(ValueError):
    """The data set root does not hold the expected preprocessed layout (message names it)."""


@dataclass
class EvalSequence:
    """One evaluation sequence, files read lazily frame by frame.

    images: RGB files in stream order. depths: GT depth files (same order) or None.
    depth_reader: path -> `[h, w]` float64 metres, <= 0 where invalid.
    poses: `[N, 4, 4]` camera-to-world, OpenCV axes (x right, y down, z forward), metres; rows
    with non-finite values are frames without GT. intrinsics: `[3, 3]` in original pixels (recon).
    """

    name: str
    images: list[Path]
    depths: list[Path] | None = None
    depth_reader: Callable[[Path], np.ndarray] | None = None
    poses: np.ndarray | None = None
    intrinsics: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.images)

    def image(self, i: int) -> np.ndarray:
        """Frame i as `[h, w, 3]` uint8 RGB."""
        return read_rgb(self.images[i])

    def depth(self, i: int) -> np.ndarray:
        """GT depth of frame i, `[h, w]` float64 metres (<= 0 invalid)."""
        if self.depths is None or self.depth_reader is None:
            raise LayoutError(f"sequence {self.name} has no ground-truth depth")
        return self.depth_reader(self.depths[i])

    def gt_poses(self) -> np.ndarray:
        """`poses` `[N, 4, 4]` camera-to-world; a LayoutError if this sequence has none."""
        if self.poses is None:
            raise LayoutError(f"sequence {self.name} has no ground-truth poses")
        return self.poses

    def gt_intrinsics(self) -> np.ndarray:
        """`intrinsics` `[3, 3]` in original pixels; a LayoutError if this sequence has none."""
        if self.intrinsics is None:
            raise LayoutError(f"sequence {self.name} has no ground-truth intrinsics")
        return self.intrinsics

    def subset(self, indices: Seq[int]) -> EvalSequence:
        """The same sequence restricted to `indices` (stride / truncation)."""
        idx = list(indices)
        return EvalSequence(
            name=self.name,
            images=[self.images[i] for i in idx],
            depths=None if self.depths is None else [self.depths[i] for i in idx],
            depth_reader=self.depth_reader,
            poses=None if self.poses is None else self.poses[idx],
            intrinsics=self.intrinsics,
            meta=dict(self.meta),
        )


@dataclass(frozen=True)
class DatasetSpec:
    """A data set's protocol defaults (see docs/eval.md for their sources).

    task: depth | pose | recon. layout: one-line description of the expected files.
    max_depth: GT depth cap (metres) for video depth, None for none. post_clip_max: clip of the
    aligned prediction (metres). stride: keep every stride-th frame (recon key frames).
    max_frames: truncate each sequence to this many frames (after the stride), None for all.
    """

    name: str
    task: str
    layout: str
    max_depth: float | None = None
    post_clip_max: float | None = None
    stride: int = 1
    max_frames: int | None = None


class EvalDataset:
    """Base class: `spec` plus `sequences(root, names)`."""

    spec: DatasetSpec

    def sequences(self, root: str | Path, names: Seq[str] | None = None) -> list[EvalSequence]:
        raise NotImplementedError

    # helpers for subclasses
    def _root(self, root: str | Path) -> Path:
        r = Path(root).expanduser()
        if not r.is_dir():
            raise self.layout_error(f"root {r} is not a directory")
        return r

    def layout_error(self, what: str) -> LayoutError:
        return LayoutError(f"{self.spec.name}: {what}; expected layout: {self.spec.layout} "
                           f"(see docs/eval.md, section '{self.spec.name}')")

    def _pick(self, found: Seq[str], names: Seq[str] | None, default: Seq[str] | None = None) -> list[str]:
        """Sequence names to run: `names` if given (all must exist), else the official `default`
        list where present (others warned about), else everything found."""
        found = list(found)
        if names:
            missing = [n for n in names if n not in found]
            if missing:
                raise self.layout_error(
                    f"sequence(s) {', '.join(missing)} not found (found: {', '.join(found) or 'none'})"
                )
            return list(names)
        if default:
            present = [n for n in default if n in found]
            if not present:
                raise self.layout_error(f"none of the official sequences ({', '.join(default)}) found")
            if len(present) < len(default):  # a logged line, not a Python warning with its source line
                logging.getLogger("xstreamvggt.eval").warning(
                    "%s: %d official sequence(s) missing: %s", self.spec.name, len(default) - len(present),
                    ", ".join(n for n in default if n not in found))
            return present
        if not found:
            raise self.layout_error("no sequences found")
        return found


def sorted_files(folder: Path, patterns: Seq[str]) -> list[Path]:
    files: list[Path] = []
    for p in patterns:
        files.extend(folder.glob(p))
    return sorted(set(files))


def _open_image(path: Path, convert: str | None = None) -> np.ndarray:
    """Decode an image file; an unreadable or corrupt one is a `LayoutError` naming it."""
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert(convert) if convert else im)
    except (OSError, ValueError) as e:  # PIL.UnidentifiedImageError is an OSError; truncated files too
        raise LayoutError(f"{path}: cannot read image ({e})") from None


def read_rgb(path: Path) -> np.ndarray:
    """An image file as `[h, w, 3]` uint8 RGB."""
    return _open_image(path, "RGB").astype(np.uint8, copy=False)


def read_png16(path: Path) -> np.ndarray:
    """A 16-bit PNG as an integer array."""
    arr = _open_image(path)
    if arr.dtype == np.uint8:
        raise LayoutError(f"{path} is an 8-bit PNG; ground-truth depth must be 16-bit")
    return arr.astype(np.int64)


def quaternion_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternions `[..., 4]` (x, y, z, w; normalised here) -> rotations `[..., 3, 3]`."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _numbers(path: Path, words: Seq[str]) -> list[float]:
    """Parse the numbers of a text file; anything else is a `LayoutError` naming the file."""
    out = []
    for v in words:
        try:
            out.append(float(v))
        except ValueError:
            raise LayoutError(f"{path}: {v!r} is not a number") from None
    return out


def read_tum_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """TUM trajectory text ('timestamp tx ty tz qx qy qz qw' per line, '#' comments) ->
    (timestamps `[N]`, camera-to-world `[N, 4, 4]`)."""
    rows = []
    for line in Path(path).read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        vals = line.replace(",", " ").split()
        if len(vals) != 8:
            raise LayoutError(f"{path}: expected 8 numbers per line (timestamp tx ty tz qx qy qz qw), got {len(vals)}")
        rows.append(_numbers(path, vals))
    arr = np.asarray(rows, dtype=np.float64).reshape(-1, 8)
    c2w = np.tile(np.eye(4), (len(arr), 1, 1))
    c2w[:, :3, :3] = quaternion_xyzw_to_matrix(arr[:, 4:8])
    c2w[:, :3, 3] = arr[:, 1:4]
    return arr[:, 0], c2w


def read_matrix_rows(path: Path) -> np.ndarray:
    """One flattened 4x4 camera-to-world matrix per line (16 numbers) -> `[N, 4, 4]`; lines with
    'inf'/'nan' stay non-finite (frames without GT)."""
    rows = []
    for line in Path(path).read_text().splitlines():
        vals = line.split()
        if not vals:
            continue
        if len(vals) != 16:
            raise LayoutError(f"{path}: expected 16 numbers per line (a flattened 4x4 pose), got {len(vals)}")
        rows.append(_numbers(path, vals))
    return np.asarray(rows, dtype=np.float64).reshape(-1, 4, 4)


def read_matrix_blocks(path: Path) -> np.ndarray:
    """4x4 matrices written as 4 lines of 4 numbers each -> `[N, 4, 4]` (nan kept)."""
    vals = _numbers(path, Path(path).read_text().split())
    if len(vals) % 16:
        raise LayoutError(f"{path}: {len(vals)} numbers is not a whole number of 4x4 matrices")
    return np.asarray(vals, dtype=np.float64).reshape(-1, 4, 4)
