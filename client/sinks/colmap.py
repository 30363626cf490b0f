"""A reconstruction as a COLMAP text model: cameras.txt, images.txt, points3D.txt.

Pixels are those of the model input (the size the server resized frames to), with COLMAP's
convention that the top-left corner of the image is (0, 0) and pixel centres sit at +0.5; the
model's own intrinsics put pixel centres at integers, so 0.5 is added to the principal point.
One PINHOLE camera per frame (the model predicts intrinsics per frame).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from xstreamvggt_client.sinks.camera import nearest_rotation, rotation_to_quaternion
from xstreamvggt_client.sinks.pointcloud import PointSet


def _reprojection_errors(cloud: PointSet, extrinsics: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Pixel distance between each point's projection into its source frame and its source pixel."""
    f = cloud.source[:, 0]
    E, K = extrinsics[f].astype(np.float64), intrinsics[f].astype(np.float64)
    cam = np.einsum("nij,nj->ni", E[:, :, :3], cloud.points.astype(np.float64)) + E[:, :, 3]
    uv = np.einsum("nij,nj->ni", K, cam)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uv[:, :2] / uv[:, 2:3]
    err = np.linalg.norm(uv - cloud.source[:, [2, 1]], axis=1)
    return np.where(np.isfinite(err), err, -1.0)


def write_colmap_text(
    out_dir: str | Path,
    extrinsics: np.ndarray,
    intrinsics: np.ndarray,
    image_size: tuple[int, int],
    names: list[str],
    cloud: PointSet | None = None,
) -> Path:
    """Write the model into `out_dir`.

    extrinsics [S, 3, 4] camera-from-world (COLMAP's images.txt pose is world-to-camera too);
    intrinsics [S, 3, 3] in model-input pixels; image_size (H, W); names S image file names;
    cloud points with `source` (frame, row, col), written with a one-observation track each.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    extrinsics, intrinsics = np.asarray(extrinsics, np.float64), np.asarray(intrinsics, np.float64)
    H, W = image_size
    S = len(extrinsics)

    cams = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    cams.append(f"# Number of cameras: {S}")
    for i, K in enumerate(intrinsics):
        cams.append(f"{i + 1} PINHOLE {W} {H} {K[0, 0]:.9g} {K[1, 1]:.9g} {K[0, 2] + 0.5:.9g} {K[1, 2] + 0.5:.9g}")
    (out_dir / "cameras.txt").write_text("\n".join(cams) + "\n")

    if cloud is None:
        cloud = PointSet(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), np.zeros((0, 3), np.int32))
    point_ids = np.arange(1, len(cloud) + 1)
    by_frame = [np.flatnonzero(cloud.source[:, 0] == i) for i in range(S)] if len(cloud) else [np.zeros(0, np.intp)] * S
    imgs = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {S}",
    ]
    for i, E in enumerate(extrinsics):
        qx, qy, qz, qw = rotation_to_quaternion(nearest_rotation(E[:, :3]))
        tx, ty, tz = E[:, 3]
        pose = " ".join(f"{v:.9g}" for v in (qw, qx, qy, qz, tx, ty, tz))
        imgs.append(f"{i + 1} {pose} {i + 1} {names[i]}")
        obs = [f"{cloud.source[j, 2] + 0.5:.1f} {cloud.source[j, 1] + 0.5:.1f} {point_ids[j]}" for j in by_frame[i]]
        imgs.append(" ".join(obs))
    (out_dir / "images.txt").write_text("\n".join(imgs) + "\n")

    errors = _reprojection_errors(cloud, extrinsics, intrinsics) if len(cloud) else np.zeros(0)
    # The POINT2D_IDX of a point is its position in its image's POINTS2D line.
    idx_in_image = np.zeros(len(cloud), dtype=np.int64)
    for rows in by_frame:
        idx_in_image[rows] = np.arange(len(rows))
    pts = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
        f"# Number of points: {len(cloud)}",
    ]
    for j in range(len(cloud)):
        x, y, z = cloud.points[j]
        r, g, b = cloud.colors[j]
        pts.append(
            f"{point_ids[j]} {x:.9g} {y:.9g} {z:.9g} {r} {g} {b} {errors[j]:.6g} "
            f"{cloud.source[j, 0] + 1} {idx_in_image[j]}"
        )
    (out_dir / "points3D.txt").write_text("\n".join(pts) + "\n")
    return out_dir


def read_colmap_text(model_dir: str | Path) -> dict:
    """Parse a COLMAP text model (enough for tests and quick checks).

    Returns {"cameras": {id: (model, W, H, params)}, "images": {id: (qvec wxyz, tvec, cam_id, name, xys, ids)},
    "points": {id: (xyz, rgb, error, track)}}.
    """
    model_dir = Path(model_dir)

    def data_lines(name: str) -> list[str]:
        return [ln for ln in (model_dir / name).read_text().splitlines() if not ln.startswith("#")]

    cameras = {}
    for ln in data_lines("cameras.txt"):
        if ln.strip():
            e = ln.split()
            cameras[int(e[0])] = (e[1], int(e[2]), int(e[3]), np.array([float(v) for v in e[4:]]))
    images = {}
    lines = data_lines("images.txt")
    for head, obs in zip(lines[0::2], lines[1::2], strict=False):
        e = head.split()
        o = np.array([float(v) for v in obs.split()]).reshape(-1, 3)
        images[int(e[0])] = (
            np.array([float(v) for v in e[1:5]]),
            np.array([float(v) for v in e[5:8]]),
            int(e[8]),
            e[9],
            o[:, :2],
            o[:, 2].astype(np.int64),
        )
    points = {}
    for ln in data_lines("points3D.txt"):
        if ln.strip():
            e = ln.split()
            track = np.array([int(v) for v in e[8:]]).reshape(-1, 2)
            xyz, rgb = np.array([float(v) for v in e[1:4]]), np.array([int(v) for v in e[4:7]])
            points[int(e[0])] = (xyz, rgb, float(e[7]), track)
    return {"cameras": cameras, "images": images, "points": points}
