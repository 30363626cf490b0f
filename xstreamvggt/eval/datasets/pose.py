"""Camera pose data sets: TUM dynamics and ScanNet, 90-frame sequences (MonST3R / CUT3R layouts)."""

from __future__ import annotations

from collections.abc import Sequence as Seq

from .base import DatasetSpec, EvalDataset, EvalSequence, read_matrix_rows, read_tum_trajectory, sorted_files


class Tum(EvalDataset):
    spec = DatasetSpec(
        name="tum", task="pose",
        layout=("ROOT/<seq>/rgb_90/*.png with ROOT/<seq>/groundtruth_90.txt, one 'timestamp tx ty tz qx qy qz qw' "
                "line per frame in the same order (every 3rd associated frame, 90 frames)"),
        max_frames=90)

    def sequences(self, root, names: Seq[str] | None = None) -> list[EvalSequence]:
        r = self._root(root)
        found = sorted(p.name for p in r.iterdir() if (p / "rgb_90").is_dir())
        out = []
        for name in self._pick(found, names):
            d = r / name
            images = sorted_files(d / "rgb_90", ["*.png", "*.jpg"])
            gt = d / "groundtruth_90.txt"
            if not gt.is_file():
                raise self.layout_error(f"missing {gt}")
            _, poses = read_tum_trajectory(gt)
            if len(poses) != len(images):
                raise self.layout_error(f"sequence {name}: {len(images)} frames but {len(poses)} poses in {gt.name}")
            out.append(EvalSequence(name, images, poses=poses))
        return out


class ScanNet(EvalDataset):
    spec = DatasetSpec(
        name="scannet", task="pose",
        layout=("ROOT/<scene>/color_90/frame_XXXX.jpg with ROOT/<scene>/pose_90.txt, one flattened 4x4 "
                "camera-to-world matrix per line (every 3rd frame, 90 frames; 'inf' rows = no GT)"),
        max_frames=90)

    def sequences(self, root, names: Seq[str] | None = None) -> list[EvalSequence]:
        r = self._root(root)
        found = sorted(p.name for p in r.iterdir() if (p / "color_90").is_dir())
        out = []
        for name in self._pick(found, names):
            d = r / name
            images = sorted_files(d / "color_90", ["*.jpg", "*.png"])
            gt = d / "pose_90.txt"
            if not gt.is_file():
                raise self.layout_error(f"missing {gt}")
            poses = read_matrix_rows(gt)
            if len(poses) != len(images):
                raise self.layout_error(f"sequence {name}: {len(images)} frames but {len(poses)} poses in {gt.name}")
            out.append(EvalSequence(name, images, poses=poses))
        return out
