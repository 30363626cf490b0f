"""Video depth data sets: Sintel, Bonn, KITTI (the MonST3R / CUT3R preprocessed layouts)."""

from __future__ import annotations

from collections.abc import Sequence as Seq
from pathlib import Path

import numpy as np

from .base import DatasetSpec, EvalDataset, EvalSequence, LayoutError, read_png16, sorted_files

SINTEL_TAG = 202021.25
# The 14 'final'-pass training sequences CUT3R / Point3R / StreamVGGT evaluate (eval/video_depth/metadata.py).
SINTEL_SEQUENCES = ("alley_2", "ambush_4", "ambush_5", "ambush_6", "cave_2", "cave_4", "market_2", "market_5",
                    "market_6", "shaman_3", "sleeping_1", "sleeping_2", "temple_2", "temple_3")
BONN_SEQUENCES = ("balloon2", "crowd2", "crowd3", "person_tracking2", "synchronous")


def read_sintel_depth(path: Path) -> np.ndarray:
    """Sintel `.dpt`: float32 tag 202021.25, int32 width, int32 height, then float32 depth rows (metres)."""
    with open(path, "rb") as f:
        tag = np.fromfile(f, dtype="<f4", count=1)
        if tag.size != 1 or tag[0] != np.float32(SINTEL_TAG):
            raise LayoutError(f"{path}: not a Sintel .dpt file (bad tag)")
        w, h = (int(x) for x in np.fromfile(f, dtype="<i4", count=2))
        data = np.fromfile(f, dtype="<f4", count=-1)
    if w <= 0 or h <= 0 or data.size != w * h:
        raise LayoutError(f"{path}: .dpt header says {w}x{h} but holds {data.size} values")
    return data.reshape(h, w).astype(np.float64)


def read_bonn_depth(path: Path) -> np.ndarray:
    """Bonn RGB-D depth PNG: uint16, metres = value / 5000, 0 = no depth."""
    return read_png16(path) / 5000.0


def read_kitti_depth(path: Path) -> np.ndarray:
    """KITTI depth-completion GT PNG: uint16, metres = value / 256, 0 = no LiDAR point."""
    return read_png16(path) / 256.0


class Sintel(EvalDataset):
    spec = DatasetSpec(
        name="sintel", task="depth",
        layout="ROOT/training/final/<seq>/frame_XXXX.png and ROOT/training/depth/<seq>/frame_XXXX.dpt",
        max_depth=70.0, post_clip_max=70.0)

    def sequences(self, root, names: Seq[str] | None = None) -> list[EvalSequence]:
        r = self._root(root)
        img_root, dep_root = r / "training" / "final", r / "training" / "depth"
        if not img_root.is_dir() or not dep_root.is_dir():
            raise self.layout_error(f"missing {img_root if not img_root.is_dir() else dep_root}")
        found = sorted(p.name for p in img_root.iterdir() if p.is_dir())
        out = []
        for name in self._pick(found, names, SINTEL_SEQUENCES):
            images = sorted_files(img_root / name, ["*.png"])
            depths = [dep_root / name / (p.stem + ".dpt") for p in images]
            missing = [d for d in depths if not d.is_file()]
            if not images or missing:
                raise self.layout_error(f"sequence {name}: " + ("no frames" if not images else f"missing {missing[0]}"))
            out.append(EvalSequence(name, images, depths, read_sintel_depth))
        return out


class Bonn(EvalDataset):
    spec = DatasetSpec(
        name="bonn", task="depth",
        layout=("ROOT/rgbd_bonn_dataset/rgbd_bonn_<seq>/rgb_110/*.png and .../depth_110/*.png "
                "(frames 30-139 of each sequence, paired in sorted order; depth uint16 / 5000 m)"),
        max_depth=70.0)

    def sequences(self, root, names: Seq[str] | None = None) -> list[EvalSequence]:
        r = self._root(root)
        base = r / "rgbd_bonn_dataset"
        if not base.is_dir():
            raise self.layout_error(f"missing {base}")
        found = sorted(p.name[len("rgbd_bonn_"):] for p in base.glob("rgbd_bonn_*") if (p / "rgb_110").is_dir())
        out = []
        for name in self._pick(found, names, BONN_SEQUENCES):
            d = base / f"rgbd_bonn_{name}"
            images = sorted_files(d / "rgb_110", ["*.png"])
            depths = sorted_files(d / "depth_110", ["*.png"])
            if not images or len(images) != len(depths):
                raise self.layout_error(
                    f"sequence {name}: {len(images)} rgb_110 frames but {len(depths)} depth_110 maps"
                )
            out.append(EvalSequence(name, images, depths, read_bonn_depth))
        return out


class Kitti(EvalDataset):
    spec = DatasetSpec(
        name="kitti", task="depth",
        layout=("ROOT/depth_selection/val_selection_cropped/image_gathered/<seq>/*.png and "
                ".../groundtruth_depth_gathered/<seq>/*.png (same file names; depth uint16 / 256 m)"),
        max_depth=None)

    def sequences(self, root, names: Seq[str] | None = None) -> list[EvalSequence]:
        r = self._root(root)
        base = r / "depth_selection" / "val_selection_cropped"
        img_root, dep_root = base / "image_gathered", base / "groundtruth_depth_gathered"
        if not img_root.is_dir() or not dep_root.is_dir():
            raise self.layout_error(f"missing {img_root if not img_root.is_dir() else dep_root}")
        found = sorted(p.name for p in img_root.iterdir() if p.is_dir())
        out = []
        for name in self._pick(found, names):
            images = sorted_files(img_root / name, ["*.png"])
            depths = [dep_root / name / p.name for p in images]
            missing = [d for d in depths if not d.is_file()]
            if not images or missing:
                raise self.layout_error(f"sequence {name}: " + ("no frames" if not images else f"missing {missing[0]}"))
            out.append(EvalSequence(name, images, depths, read_kitti_depth))
        return out
