"""Writing a finished recording into an output folder in every standard format.

    DIR/results.npz            arrays of `recording.Recording.arrays`
    DIR/scene.ply, scene.glb   the accumulated coloured cloud (confidence-filtered, voxel-downsampled)
    DIR/depth/<name>.png/.npy  per-frame depth: 16-bit depth x DEPTH_PNG_SCALE (0 = invalid) and float32
    DIR/depth_vis/<name>.png   the same depth colour-mapped (8-bit RGB, one range for the sequence)
    DIR/trajectory.txt         TUM trajectory (camera-to-world), one line per frame
    DIR/colmap/                cameras.txt, images.txt, points3D.txt (+ images/ of the model input)

`remove_previous_outputs` clears an earlier run's files of these names (and nothing else) first.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from xstreamvggt_client.sinks import (
    PointSet,
    select_points,
    voxel_downsample,
    write_colmap_text,
    write_depth_maps,
    write_glb_points,
    write_ply_points,
    write_tum_trajectory,
)
from xstreamvggt_client.sinks.depth import DEPTH_PNG_SCALE, depth_range
from xstreamvggt_client.sinks.pointcloud import confidence_mask, to_uint8_rgb

AUTO_VOXEL_DIVISIONS = 512  # auto voxel = robust scene diagonal / this


@dataclass(frozen=True)
class ExportOptions:
    """conf_threshold: keep confidences >= this (heads give 1 + exp(x) >= 1); conf_percentile: also drop
    the lowest P percent; voxel_size: world units, 0 = none, None = auto (scene diagonal / 512);
    points_from: "pointmap" (the point head) or "depth" (depth unprojected with the predicted camera)."""

    conf_threshold: float = 1.0
    conf_percentile: float = 0.0
    voxel_size: float | None = None
    points_from: str = "pointmap"
    colmap_images: bool = True


# What a run writes into its output folder (`write_outputs` and `runner.run_stream`), and all that
# `remove_previous_outputs` may delete: files by name, and in the per-frame folders the files of the
# kinds written there (their names are the frames', unknown beforehand). preview.png is the
# picture `preview` and `make demo` draw of the folder: it shows the run it was made from.
OUTPUT_FILES = ("results.npz", "results.npz.partial", "scene.ply", "scene.glb", "trajectory.txt", "summary.json",
                "recording.rrd", "foxglove.mcap", "preview.png",
                "colmap/cameras.txt", "colmap/images.txt", "colmap/points3D.txt")
FRAME_FOLDERS = {"depth": (".png", ".npy"), "depth_vis": (".png",), "colmap/images": (".png",)}


def holds_previous_run(out_dir: str | Path) -> bool:
    """Whether `out_dir` holds an earlier run's outputs: its summary.json is one `runner.run_stream` wrote.
    Anything else (a data set's folder with a depth/ of its own, say) is never cleared."""
    try:
        summary = json.loads((Path(out_dir) / "summary.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(summary, dict) and {"session_id", "outputs", "frames_sent"} <= summary.keys()


def remove_previous_outputs(out_dir: str | Path, keep: set[Path] | frozenset[Path] = frozenset()) -> list[Path]:
    """Delete what an earlier run left in `out_dir` under the names a run writes (`OUTPUT_FILES`,
    `FRAME_FOLDERS`), except the paths in `keep`; only where the folder holds an earlier run
    (`holds_previous_run`). A folder goes only once empty, and every other file stays (symbolic links
    to folders are not followed). Returns the paths removed."""
    out = Path(out_dir)
    if not holds_previous_run(out):
        return []
    kept = {k.resolve() for k in keep}
    removed: list[Path] = []
    for name in OUTPUT_FILES:
        path = out / name
        if (path.is_file() or path.is_symlink()) and path.resolve() not in kept:
            path.unlink()
            removed.append(path)
    for name, suffixes in sorted(FRAME_FOLDERS.items(), key=lambda kv: -kv[0].count("/")):  # inner first
        folder = out / name
        if folder.is_symlink() or not folder.is_dir():
            continue
        for path in folder.iterdir():
            if path.suffix.lower() in suffixes and (path.is_file() or path.is_symlink()):
                path.unlink()
                removed.append(path)
    for name in ("colmap/images", "colmap", "depth", "depth_vis"):
        folder = out / name
        if folder.is_dir() and not folder.is_symlink() and not any(folder.iterdir()):
            folder.rmdir()
    return removed


def safe_names(names: list[str]) -> list[str]:
    """File-system and COLMAP friendly, unique stems (no spaces, no extension)."""
    out, seen = [], set()
    for i, n in enumerate(names):
        stem = re.sub(r"[^A-Za-z0-9._-]+", "_", Path(n).stem) or f"frame_{i:06d}"
        while stem in seen:
            stem = f"{stem}_{i}"
        seen.add(stem)
        out.append(stem)
    return out


def frame_points(arrays: dict, options: ExportOptions) -> tuple[np.ndarray, np.ndarray]:
    """(points [S, H, W, 3] float32, confidence [S, H, W]) by `options.points_from`."""
    if options.points_from == "depth":
        from xstreamvggt_client.geometry import unproject_depth

        if "depth" not in arrays or "extrinsic" not in arrays:
            raise ValueError("points from depth need the depth and camera outputs")
        pts = unproject_depth(arrays["depth"].astype(np.float32), arrays["extrinsic"], arrays["intrinsic"])
        return np.asarray(pts, np.float32), arrays.get("depth_conf", np.full(pts.shape[:3], np.inf))
    if options.points_from != "pointmap":
        raise ValueError(f"points_from must be pointmap or depth, got {options.points_from!r}")
    if "world_points" not in arrays:
        raise ValueError("the point cloud needs the world_points output")
    pts = arrays["world_points"].astype(np.float32)
    return pts, arrays.get("world_points_conf", np.full(pts.shape[:3], np.inf))


def auto_voxel_size(points: np.ndarray) -> float:
    """Robust scene diagonal (1st-99th percentile box) / AUTO_VOXEL_DIVISIONS; 0 for degenerate clouds."""
    if len(points) < 2:
        return 0.0
    lo, hi = np.percentile(points, [1, 99], axis=0)
    return float(np.linalg.norm(hi - lo) / AUTO_VOXEL_DIVISIONS)


def scene_cloud(arrays: dict, options: ExportOptions) -> tuple[PointSet, float]:
    """The accumulated cloud over all frames and the voxel size used."""
    pts, conf = frame_points(arrays, options)
    colors = to_uint8_rgb(arrays["images"])  # [S, H, W, 3]
    cloud = select_points(pts, conf, colors, options.conf_threshold, options.conf_percentile)
    voxel = auto_voxel_size(cloud.points) if options.voxel_size is None else float(options.voxel_size)
    return voxel_downsample(cloud, voxel), voxel


def write_npz(path: Path, arrays: dict) -> Path:
    tmp = path.with_name(path.name + ".partial")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, path)
    return path


def write_outputs(out_dir: str | Path, arrays: dict, names: list[str], options: ExportOptions) -> dict:
    """Write every format into `out_dir`; return what was written (for summary.json)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stems = safe_names(names)
    S = len(arrays["images"])
    H, W = arrays["images"].shape[2:]
    written: dict = {"results_npz": str(write_npz(out / "results.npz", arrays).name)}

    cloud = None
    if "world_points" in arrays or options.points_from == "depth":
        cloud, voxel = scene_cloud(arrays, options)
        write_ply_points(out / "scene.ply", cloud.points, cloud.colors)
        write_glb_points(out / "scene.glb", cloud.points, cloud.colors)
        written.update(points=len(cloud), voxel_size=voxel, ply="scene.ply", glb="scene.glb")

    if "depth" in arrays:
        valid = None
        if "depth_conf" in arrays:
            valid = confidence_mask(arrays["depth_conf"], options.conf_threshold, options.conf_percentile)
        write_depth_maps(out / "depth", arrays["depth"], valid, stems, vis_dir=out / "depth_vis")
        near, far = depth_range(np.asarray(arrays["depth"], np.float32)[..., 0], valid)
        written.update(depth_maps=S, depth_png_scale=DEPTH_PNG_SCALE, depth_vis="depth_vis",
                       depth_vis_range=[round(near, 6), round(far, 6)])

    if "extrinsic" in arrays:
        write_tum_trajectory(out / "trajectory.txt", arrays["timestamp"], arrays["extrinsic"])
        image_names = [f"{s}.png" for s in stems]
        write_colmap_text(out / "colmap", arrays["extrinsic"], arrays["intrinsic"], (H, W), image_names, cloud)
        if options.colmap_images:
            from PIL import Image

            (out / "colmap" / "images").mkdir(exist_ok=True)
            for img, name in zip(to_uint8_rgb(arrays["images"]), image_names, strict=False):
                Image.fromarray(img).save(out / "colmap" / "images" / name)
        written.update(trajectory="trajectory.txt", colmap="colmap")
    return written
