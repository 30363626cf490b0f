"""Camera geometry for the client in numpy (no torch): poses, quaternions, depth unprojection, and
the axes of the robotics world frame.

The same conventions as `xstreamvggt.geometry` (which works on torch tensors for the model):
extrinsic = camera-from-world ``[R | t]`` in OpenCV axes (x right, y down, z forward), intrinsics in
model-input pixels with pixel (row i, column j) at (u, v) = (j, i); tests/test_client_dist.py keeps
the two modules equal.
"""

from __future__ import annotations

import numpy as np

# World axes of the model (OpenCV: x right, y down, z forward) -> ROS REP 103 body axes (x forward,
# y left, z up): x_ros = z_cv, y_ros = -x_cv, z_ros = -y_cv. Rows: the ROS axes in OpenCV coordinates.
OPENCV_TO_REP103 = np.array([[0.0, 0.0, 1.0],
                             [-1.0, 0.0, 0.0],
                             [0.0, -1.0, 0.0]])


def nearest_rotation(R: np.ndarray) -> np.ndarray:
    """Project a [3, 3] matrix onto SO(3) (SVD), so float16 poses still give exact unit quaternions."""
    u, _, vt = np.linalg.svd(np.asarray(R, dtype=np.float64))
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Rotation [..., 3, 3] -> unit quaternion [..., 4] float64 as (x, y, z, w), w >= 0."""
    m = np.asarray(R, dtype=np.float64)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # 4w², 4x², 4y², 4z²: the largest is computed from the diagonal, the others from it (stable).
    cand = np.clip(np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22,
                             1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=-1), 0, None)
    m01, m02, m10 = m[..., 0, 1], m[..., 0, 2], m[..., 1, 0]
    m12, m20, m21 = m[..., 1, 2], m[..., 2, 0], m[..., 2, 1]
    rows = np.stack([  # each (x, y, z, w) scaled by 4 * the chosen component
        np.stack([m21 - m12, m02 - m20, m10 - m01, cand[..., 0]], -1),
        np.stack([cand[..., 1], m01 + m10, m02 + m20, m21 - m12], -1),
        np.stack([m01 + m10, cand[..., 2], m12 + m21, m02 - m20], -1),
        np.stack([m02 + m20, m12 + m21, cand[..., 3], m10 - m01], -1),
    ], axis=-2)  # [..., 4, 4]
    best = cand.argmax(axis=-1)
    q = np.take_along_axis(rows, best[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def camera_to_world(extrinsic: np.ndarray) -> np.ndarray:
    """Camera-from-world [..., 3, 4] -> world-from-camera [..., 3, 4] (the camera pose), float64."""
    E = np.asarray(extrinsic, dtype=np.float64)
    rot_t = np.swapaxes(E[..., :3, :3], -1, -2)
    return np.concatenate([rot_t, -(rot_t @ E[..., :3, 3:4])], axis=-1)


def unproject_depth(depth: np.ndarray, extrinsic: np.ndarray, intrinsic: np.ndarray) -> np.ndarray:
    """Depth [..., H, W] (or [..., H, W, 1]) -> world points [..., H, W, 3] float32.

    Pixel (i, j) is the ray through (u, v) = (j, i); the point is ``depth * K^-1 (u, v, 1)`` in the
    camera, moved to the world with the inverse of the camera-from-world ``extrinsic [..., 3, 4]``."""
    d = np.asarray(depth, dtype=np.float32)
    ext = np.asarray(extrinsic, dtype=np.float32)
    intr = np.asarray(intrinsic, dtype=np.float32)
    if d.ndim == ext.ndim + 1:  # [..., H, W, 1]
        d = d[..., 0]
    height, width = d.shape[-2:]
    v, u = np.meshgrid(np.arange(height, dtype=np.float32), np.arange(width, dtype=np.float32), indexing="ij")
    fx, fy = intr[..., 0, 0, None, None], intr[..., 1, 1, None, None]
    cx, cy = intr[..., 0, 2, None, None], intr[..., 1, 2, None, None]
    cam = np.stack([(u - cx) / fx * d, (v - cy) / fy * d, d], axis=-1)  # [..., H, W, 3]
    pose = camera_to_world(ext).astype(np.float32)
    rot, centre = pose[..., None, None, :3, :3], pose[..., None, None, :3, 3]
    return ((rot @ cam[..., None])[..., 0] + centre).astype(np.float32)
