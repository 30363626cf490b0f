"""Stream each evaluation sequence through a `StreamingSession` and score it; resumable.

Output folder layout (one folder per run):
  run.json                 the settings; a rerun into the same folder must use the same ones
  sequences/<name>.json    one file per finished sequence (metrics + timing); never recomputed
  results.json             mean and per-sequence metrics of every sequence finished in the folder
                           (a data set may be run in parts with --sequences)
  results.md               markdown table beside the paper's numbers
"""

from __future__ import annotations

import json
import math
import re
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..preprocess import PixelMapping, preprocess_image
from .datasets import EvalDataset, EvalSequence
from .datasets.recon import NeuralRGBD
from .metrics_depth import aggregate_depth, depth_metrics
from .metrics_pose import aggregate_pose, as_c2w, finite_number, pose_metrics
from .metrics_recon import aggregate_recon, align_prediction, recon_metrics
from .report import results_markdown
from .resample import center_crop_mask, model_to_original, original_to_model_nearest


class SettingsMismatch(ValueError):
    """The output folder holds results made with other settings."""


class SequenceError(ValueError):
    """A sequence cannot be scored (e.g. no ground-truth pose, no valid points); names the sequence."""


@dataclass(frozen=True)
class EvalSettings:
    """Everything that changes the numbers of a run (stored in run.json).

    align: depth alignment (metrics_depth.ALIGNMENTS) or recon alignment (metrics_recon).
    max_depth / post_clip_max: metres (depth). stride / max_frames: frame selection.
    image_size / preprocess: model input (`preprocess_image(target, mode)`).
    crop: recon centre crop on the model grid in pixels (None: whole image).
    icp_threshold: recon ICP correspondence distance in metres (None: no ICP).
    """

    task: str
    dataset: str
    model: str
    cache: dict
    align: str
    image_size: int = 518
    preprocess: str = "crop"
    max_depth: float | None = None
    post_clip_max: float | None = None
    stride: int = 1
    max_frames: int | None = None
    crop: int | None = None
    icp_threshold: float | None = None
    dtype: str = "float32"
    sequences: list[str] | None = field(default=None)

    def to_dict(self) -> dict:
        return asdict(self)


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name)


def select_frames(seq: EvalSequence, dataset: EvalDataset, settings: EvalSettings) -> EvalSequence:
    """Apply the stride (NRGBD: min(stride, n // 2)) and the truncation to `max_frames`."""
    stride = settings.stride
    if isinstance(dataset, NeuralRGBD):
        stride = NeuralRGBD.key_frame_stride(len(seq), stride)
    idx = list(range(0, len(seq), max(1, stride)))
    if settings.max_frames is not None:
        idx = idx[: settings.max_frames]
    return seq.subset(idx)


def mapping_for_grid(mapping: PixelMapping, grid: tuple[int, int]) -> PixelMapping:
    """The same image->model mapping seen from another grid over the original image (e.g. a GT
    depth map stored at another resolution): grid pixel centres are rescaled onto the image."""
    h, w = mapping.orig_size
    gh, gw = grid
    if (gh, gw) == (h, w):
        return mapping
    rx, ry = w / gw, h / gh  # grid pixel -> original pixel: u_o = (u_g + 0.5) * r - 0.5
    return PixelMapping(orig_size=(gh, gw), model_size=mapping.model_size,
                        scale_x=mapping.scale_x * rx, scale_y=mapping.scale_y * ry,
                        offset_x=mapping.scale_x * (0.5 * rx - 0.5) + mapping.offset_x,
                        offset_y=mapping.scale_y * (0.5 * ry - 0.5) + mapping.offset_y)


def gt_points_first_camera(depth: np.ndarray, intrinsics: np.ndarray, c2w: np.ndarray,
                           c2w_first: np.ndarray) -> np.ndarray:
    """GT depth `[h, w]` (metres) -> points `[h, w, 3]` in the first camera's frame (OpenCV axes)."""
    h, w = depth.shape
    v, u = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    cam = np.stack([(u - cx) / fx * depth, (v - cy) / fy * depth, depth], axis=-1)
    rel = np.linalg.inv(c2w_first) @ c2w  # camera i -> first camera
    return cam @ rel[:3, :3].T + rel[:3, 3]


class _Progress:
    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled and sys.stderr.isatty()

    def __call__(self, it, **kw):
        if not self.enabled:
            return it
        from tqdm import tqdm

        return tqdm(it, **kw)


def stream_sequence(session_factory: Callable[[], Any], seq: EvalSequence, settings: EvalSettings,
                    on_frame: Callable[[int, Any, PixelMapping], None], progress: _Progress) -> dict:
    """Stream all frames of `seq` through one fresh session; `on_frame(i, FrameResult, mapping)`
    consumes each output. Returns timing and cache statistics."""
    session = session_factory()
    compute = 0.0
    peak_cache = 0
    try:
        for i in progress(range(len(seq)), desc=seq.name, leave=False, unit="frame"):
            frame, mapping = preprocess_image(seq.image(i), target=settings.image_size, mode=settings.preprocess)
            t0 = time.perf_counter()
            result = session.step(frame)
            compute += time.perf_counter() - t0
            peak_cache = max(peak_cache, int(result.cache_bytes))
            on_frame(i, result, mapping)
    finally:
        session.close()
    n = len(seq)
    return {"frames": n, "seconds": compute, "fps": n / compute if compute > 0 else float("nan"),
            "peak_cache_bytes": peak_cache}


def score_depth(seq: EvalSequence, settings: EvalSettings, session_factory, progress) -> dict:
    preds, gts, masks = [], [], []

    def on_frame(i, r, mapping):
        gt = seq.depth(i)
        pred, inside = model_to_original(r.depth, mapping_for_grid(mapping, gt.shape))
        preds.append(pred)
        gts.append(gt)
        masks.append(inside)

    timing = stream_sequence(session_factory, seq, settings, on_frame, progress)
    m = depth_metrics(np.stack(preds), np.stack(gts), align=settings.align, max_depth=settings.max_depth,
                      mask=np.stack(masks), post_clip_max=settings.post_clip_max)
    return {**m.to_dict(), **timing}


def check_ground_truth(seq: EvalSequence, task: str) -> None:
    """`SequenceError` if `seq` (its frames selected) cannot be scored for want of ground-truth poses:
    recon needs one frame with a pose, pose metrics two (an alignment and a relative motion)."""
    if task not in ("pose", "recon"):
        return
    valid = np.flatnonzero(np.isfinite(seq.gt_poses()).all(axis=(1, 2)))
    if valid.size == 0:
        raise SequenceError(f"sequence {seq.name}: no selected frame has a ground-truth pose")
    if task == "pose" and valid.size < 2:
        raise SequenceError(f"sequence {seq.name}: only one selected frame (frame {int(valid[0])} of {len(seq)}) "
                            f"has a ground-truth pose; the pose metrics need at least two")


def check_sequences(dataset: EvalDataset, root: str | Path, settings: EvalSettings,
                    out_dir: str | Path | None = None) -> list[EvalSequence]:
    """The selected sequences, each checked for the ground truth its task needs (before any frame is
    streamed or a model loaded); those already finished in `out_dir` are not checked again.
    Raises `LayoutError` (files) or `SequenceError` (ground truth)."""
    sequences = dataset.sequences(root, settings.sequences)
    done = Path(out_dir) / "sequences" if out_dir is not None else None
    for seq in sequences:
        if done is not None and (done / f"{_safe(seq.name)}.json").is_file():
            continue
        check_ground_truth(select_frames(seq, dataset, settings), settings.task)
    return sequences


def score_pose(seq: EvalSequence, settings: EvalSettings, session_factory, progress) -> dict:
    check_ground_truth(seq, "pose")  # before streaming: the metrics would be NaN
    extrinsics = []
    timing = stream_sequence(session_factory, seq, settings, lambda i, r, m: extrinsics.append(r.extrinsic), progress)
    bad = np.flatnonzero(~np.isfinite(np.stack(extrinsics)).all(axis=(1, 2)))
    if bad.size:  # the SVD of the alignment would fail with a LinAlgError instead
        raise SequenceError(f"sequence {seq.name}: the model predicted non-finite camera poses at frame(s) "
                            f"{', '.join(str(i) for i in bad[:5])}{' ...' if bad.size > 5 else ''} "
                            f"(try --dtype float32)")
    m = pose_metrics(as_c2w(np.stack(extrinsics)), seq.gt_poses())
    return {**m.to_dict(), **timing}


def score_recon(seq: EvalSequence, settings: EvalSettings, session_factory, progress) -> dict:
    check_ground_truth(seq, "recon")
    poses, intrinsics = seq.gt_poses(), seq.gt_intrinsics()
    valid_poses = np.asarray(np.isfinite(poses).all(axis=(1, 2)))  # [N] bool
    if not valid_poses[0]:
        first = int(np.argmax(valid_poses))
        seq = seq.subset(range(first, len(seq)))
        poses = seq.gt_poses()
        valid_poses = valid_poses[first:]
    pred_pts, gt_pts = [], []

    def on_frame(i, r, mapping):
        if not valid_poses[i]:
            return
        depth = seq.depth(i)
        gt = gt_points_first_camera(depth, intrinsics, poses[i], poses[0])
        grid_map = mapping_for_grid(mapping, depth.shape)
        gt_model, inside = original_to_model_nearest(gt, grid_map)
        d_model, _ = original_to_model_nearest(depth, grid_map)
        keep = inside & (d_model > 0) & center_crop_mask(d_model.shape, settings.crop)
        keep &= np.isfinite(r.world_points).all(axis=-1)
        pred_pts.append(r.world_points[keep].astype(np.float64))
        gt_pts.append(gt_model[keep])

    timing = stream_sequence(session_factory, seq, settings, on_frame, progress)
    pred, gt = np.concatenate(pred_pts), np.concatenate(gt_pts)
    if len(gt) < 3:
        raise SequenceError(f"sequence {seq.name}: fewer than 3 valid ground-truth points")
    aligned = align_prediction(pred, gt, align=settings.align, icp_threshold=settings.icp_threshold)
    m = recon_metrics(aligned, gt)
    return {**m.to_dict(), **timing}


SCORERS = {"depth": score_depth, "pose": score_pose, "recon": score_recon}
AGGREGATORS = {"depth": aggregate_depth, "pose": aggregate_pose, "recon": aggregate_recon}


def check_run_settings(out_dir: str | Path, settings: EvalSettings) -> None:
    """Raise `SettingsMismatch` if `out_dir` already holds a run with other settings (the
    sequence selection may differ: a data set can be run in parts)."""
    run_file = Path(out_dir) / "run.json"
    if not run_file.is_file():
        return
    have, wanted = json.loads(run_file.read_text()), settings.to_dict()
    diff = sorted(k for k in set(have) | set(wanted) if have.get(k) != wanted.get(k) and k != "sequences")
    if diff:
        raise SettingsMismatch(f"{out_dir} holds results made with other settings ({', '.join(diff)} differ); "
                               f"use another --out or delete that folder")


def run_evaluation(dataset: EvalDataset, root: str | Path, settings: EvalSettings, session_factory: Callable[[], Any],
                   out_dir: str | Path, label: str = "ours", progress: bool = True,
                   log: Callable[[str], None] = lambda s: None) -> dict:
    """Evaluate every selected sequence (skipping those already in `out_dir`) and write the results.

    session_factory: returns a fresh `StreamingSession` (one per sequence). Returns the
    results.json content: {"mean": {...}, "sequences": {name: {...}}, "settings": {...}}.
    """
    task = settings.task
    out = Path(out_dir)
    check_run_settings(out, settings)
    sequences = check_sequences(dataset, root, settings, out)  # every pending one, before the first frame
    (out / "sequences").mkdir(parents=True, exist_ok=True)
    wanted = settings.to_dict()
    (out / "run.json").write_text(json_text(wanted))

    bar = _Progress(progress)
    per_seq: dict[str, dict] = {}
    selected = set()
    for seq in bar(sequences, desc=f"{task}/{dataset.spec.name}", unit="seq"):
        path = out / "sequences" / f"{_safe(seq.name)}.json"
        selected.add(path.name)
        if path.is_file():
            per_seq[seq.name] = json.loads(path.read_text())
            log(f"{seq.name}: done before, skipped")
            continue
        seq = select_frames(seq, dataset, settings)
        metrics = {"sequence": seq.name, **SCORERS[task](seq, settings, session_factory, bar)}
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json_text(metrics))
        tmp.replace(path)  # atomic: an interrupted run never leaves half a result
        per_seq[seq.name] = metrics
        log(f"{seq.name}: " + ", ".join(f"{k}={v:.4g}" for k, v in metrics.items()
                                        if isinstance(v, float) and k in _HEADLINE[task]))
    # A data set run in parts (--sequences) into one folder: the results cover every sequence
    # finished there with these settings, not only this part.
    for path in sorted((out / "sequences").glob("*.json")):
        if path.name not in selected:
            record = json.loads(path.read_text())
            per_seq.setdefault(record.get("sequence", path.stem), record)
    mean = AGGREGATORS[task](per_seq.values())
    fps = [r["fps"] for r in per_seq.values() if finite_number(r.get("fps"))]
    mean["fps"] = float(np.mean(fps)) if fps else float("nan")  # null in results.json
    results = {"mean": mean, "sequences": per_seq, "settings": wanted, "label": label}
    (out / "results.json").write_text(json_text(results))
    (out / "results.md").write_text(results_markdown(task, dataset.spec.name, label, mean, per_seq, wanted))
    return results


def json_safe(obj: Any) -> Any:
    """`obj` with every NaN / infinite float replaced by None (JSON has no NaN: null means "no value")."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def json_text(obj: Any) -> str:
    """Strict JSON (never NaN) of `obj`, indented, with a final newline."""
    return json.dumps(json_safe(obj), indent=2, allow_nan=False) + "\n"


_HEADLINE = {"depth": ("abs_rel", "delta_1_25"), "pose": ("ate", "rpe_trans", "rpe_rot"),
             "recon": ("acc", "comp", "nc")}
