"""3D reconstruction data sets: 7-Scenes and Neural-RGBD (Spann3R / CUT3R layouts)."""

from __future__ import annotations

import re
from collections.abc import Sequence as Seq
from pathlib import Path

import numpy as np

from .base import DatasetSpec, EvalDataset, EvalSequence, read_matrix_blocks, read_png16

MAX_DEPTH_M = 10.0  # both loaders drop GT depth beyond 10 m and below 1 mm


def _millimetres(path: Path, invalid: int | None = None) -> np.ndarray:
    raw = read_png16(path)
    d = raw / 1000.0
    if invalid is not None:
        d[raw == invalid] = 0.0
    d[(d > MAX_DEPTH_M) | (d < 1e-3)] = 0.0
    return d


def read_7scenes_depth(path: Path) -> np.ndarray:
    """7-Scenes depth PNG: uint16 millimetres, 65535 = invalid; > 10 m or < 1 mm dropped."""
    return _millimetres(path, invalid=65535)


def read_nrgbd_depth(path: Path) -> np.ndarray:
    """Neural-RGBD depth PNG: uint16 millimetres; > 10 m or < 1 mm dropped."""
    return _millimetres(path)


class SevenScenes(EvalDataset):
    # SimpleRecon's intrinsics for the registered (projected) depth, 640x480.
    INTRINSICS = np.array([[525.0, 0.0, 320.0], [0.0, 525.0, 240.0], [0.0, 0.0, 1.0]])
    spec = DatasetSpec(
        name="7scenes", task="recon",
        layout=("ROOT/<scene>/TestSplit.txt ('sequenceN' lines) and ROOT/<scene>/seq-NN/frame-XXXXXX.color.png, "
                "frame-XXXXXX.depth.proj.png (uint16 mm, 65535 invalid), frame-XXXXXX.pose.txt (4x4 camera-to-world)"),
        stride=200)

    def sequences(self, root, names: Seq[str] | None = None) -> list[EvalSequence]:
        r = self._root(root)
        found = []
        for scene in sorted(p for p in r.iterdir() if p.is_dir()):
            split = scene / "TestSplit.txt"
            if not split.is_file():
                continue
            for line in split.read_text().split():
                digits = "".join(ch for ch in line if ch.isdigit())
                if digits:
                    found.append(f"{scene.name}/seq-{int(digits):02d}")
        out = []
        for name in self._pick(found, names):
            d = r / name
            images = sorted(d.glob("frame-*.color.png"))
            if not images:
                raise self.layout_error(f"sequence {name}: no frame-XXXXXX.color.png files in {d}")
            depths, poses = [], []
            for img in images:
                stem = img.name[: -len(".color.png")]
                dep = d / f"{stem}.depth.proj.png"
                if not dep.is_file():
                    dep = d / f"{stem}.depth.png"  # raw (unregistered) depth as a fallback
                pose = d / f"{stem}.pose.txt"
                if not dep.is_file() or not pose.is_file():
                    raise self.layout_error(f"sequence {name}: missing depth or pose for {img.name}")
                depths.append(dep)
                matrices = read_matrix_blocks(pose)
                if len(matrices) != 1:
                    raise self.layout_error(f"sequence {name}: {pose.name} holds {len(matrices)} 4x4 matrices, "
                                            f"expected one")
                poses.append(matrices[0])
            out.append(EvalSequence(name, images, depths, read_7scenes_depth, np.stack(poses), self.INTRINSICS.copy()))
        return out


class NeuralRGBD(EvalDataset):
    INTRINSICS = np.array([[554.2562584220408, 0.0, 320.0], [0.0, 554.2562584220408, 240.0], [0.0, 0.0, 1.0]])
    spec = DatasetSpec(
        name="nrgbd", task="recon",
        layout=("ROOT/<scene>/images/img<i>.png, ROOT/<scene>/depth/depth<i>.png (uint16 mm) and "
                "ROOT/<scene>/poses.txt (4x4 camera-to-world per 4 lines, OpenGL axes, 'nan' = no pose)"),
        stride=500)

    def sequences(self, root, names: Seq[str] | None = None) -> list[EvalSequence]:
        r = self._root(root)
        found = sorted(p.name for p in r.iterdir() if (p / "images").is_dir())
        out = []
        for name in self._pick(found, names):
            d = r / name
            idx = sorted(int(m.group(1)) for p in (d / "images").glob("img*.png")
                         if (m := re.fullmatch(r"img(\d+)\.png", p.name)))
            posefile = d / "poses.txt"
            if not idx or not posefile.is_file():
                problem = "no images/img<i>.png" if not idx else f"missing {posefile}"
                raise self.layout_error(f"scene {name}: {problem}")
            poses = read_matrix_blocks(posefile)
            if len(poses) <= idx[-1]:
                raise self.layout_error(f"scene {name}: {len(poses)} poses but images up to img{idx[-1]}.png")
            images = [d / "images" / f"img{i}.png" for i in idx]
            depths = [d / "depth" / f"depth{i}.png" for i in idx]
            if any(not p.is_file() for p in depths):
                raise self.layout_error(f"scene {name}: missing depth/depth<i>.png files")
            c2w = poses[idx].copy()
            c2w[:, :3, 1:3] *= -1.0  # OpenGL (y up, z back) -> OpenCV (y down, z forward)
            out.append(EvalSequence(name, images, depths, read_nrgbd_depth, c2w, self.INTRINSICS.copy()))
        return out

    @staticmethod
    def key_frame_stride(n_frames: int, stride: int) -> int:
        """The reference keeps every min(stride, n // 2)-th frame, so short scenes still give >= 2 views."""
        return max(1, min(stride, n_frames // 2))
