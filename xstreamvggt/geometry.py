"""Camera geometry: the 9-value pose encoding <-> extrinsic/intrinsic, and depth unprojection.

Conventions (those the model was trained with):

- pose encoding ``[..., 9]``: translation t (3), quaternion (x, y, z, w) with the scalar last (4),
  field of view along the height and along the width (radians).
- extrinsic ``[..., 3, 4]`` = [R | t], camera-from-world (x_cam = R x_world + t), OpenCV axes
  (x right, y down, z forward). The world frame is the first camera's frame.
- intrinsic ``[..., 3, 3]`` in pixels of the model input: f_y = (H/2) / tan(fov_h/2),
  f_x = (W/2) / tan(fov_w/2), principal point (W/2, H/2); pixel (row i, column j) is (u, v) = (j, i).

Functions take and return torch tensors (numpy arrays are accepted and give numpy back).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

MIN_FOV = 1e-6  # radians; FoVs below this are clamped (keeps focal lengths finite)


def _as_tensor(x: Any) -> tuple[Tensor, bool]:
    if isinstance(x, Tensor):
        return x, False
    return torch.from_numpy(np.asarray(x)), True


def _out(x: Tensor, was_numpy: bool) -> Any:
    return x.numpy() if was_numpy else x


def quaternion_to_rotation(quat: Tensor) -> Tensor:
    """Quaternion ``[..., 4]`` (x, y, z, w), any norm (normalised here) -> rotation ``[..., 3, 3]``."""
    q = quat / quat.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(quat.dtype).tiny)
    x, y, z, w = q.unbind(-1)
    rot = torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], dim=-1)
    return rot.reshape(*quat.shape[:-1], 3, 3)


def rotation_to_quaternion(rot: Tensor) -> Tensor:
    """Rotation ``[..., 3, 3]`` -> unit quaternion ``[..., 4]`` (x, y, z, w) with w >= 0."""
    m = rot
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # Four candidate magnitudes (4w², 4x², 4y², 4z²); pick the largest for numerical stability.
    cand = torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22,
                        1 - m00 + m11 - m22, 1 - m00 - m11 + m22], dim=-1).clamp_min(0)
    r = torch.sqrt(cand)  # 2|w|, 2|x|, 2|y|, 2|z|
    # Each row: the quaternion (x, y, z, w) scaled by 4 * (chosen component), from the matrix entries.
    m01, m02, m10 = m[..., 0, 1], m[..., 0, 2], m[..., 1, 0]
    m12, m20, m21 = m[..., 1, 2], m[..., 2, 0], m[..., 2, 1]
    q_w = torch.stack([m21 - m12, m02 - m20, m10 - m01, r[..., 0] ** 2], -1)
    q_x = torch.stack([r[..., 1] ** 2, m01 + m10, m02 + m20, m21 - m12], -1)
    q_y = torch.stack([m01 + m10, r[..., 2] ** 2, m12 + m21, m02 - m20], -1)
    q_z = torch.stack([m02 + m20, m12 + m21, r[..., 3] ** 2, m10 - m01], -1)
    all_q = torch.stack([q_w, q_x, q_y, q_z], dim=-2)  # [..., 4, 4]
    best = cand.argmax(dim=-1)
    q = torch.gather(all_q, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., 3:4] < 0, -q, q)


def pose_encoding_to_camera(pose_enc: Any, image_size: tuple[int, int]) -> tuple[Any, Any]:
    """Pose encoding ``[..., 9]`` -> (extrinsic ``[..., 3, 4]`` camera-from-world, intrinsic ``[..., 3, 3]``).

    ``image_size`` is the model input (H, W) in pixels; the intrinsic is in those pixels.
    FoVs below `MIN_FOV` are clamped to it so the focal length stays finite.
    """
    enc, was_np = _as_tensor(pose_enc)
    if enc.shape[-1] != 9:
        raise ValueError(f"pose encoding must have 9 values in its last axis, got {list(enc.shape)}")
    height, width = image_size
    rot = quaternion_to_rotation(enc[..., 3:7])
    extrinsic = torch.cat([rot, enc[..., :3, None]], dim=-1)
    # The FoVs come out of a ReLU: a 0 (untrained weights) would mean an infinite focal length.
    fov = enc[..., 7:9].clamp_min(MIN_FOV)
    fy = (height / 2.0) / torch.tan(fov[..., 0] / 2.0)
    fx = (width / 2.0) / torch.tan(fov[..., 1] / 2.0)
    intrinsic = torch.zeros(*enc.shape[:-1], 3, 3, dtype=enc.dtype, device=enc.device)
    intrinsic[..., 0, 0] = fx
    intrinsic[..., 1, 1] = fy
    intrinsic[..., 0, 2] = width / 2.0
    intrinsic[..., 1, 2] = height / 2.0
    intrinsic[..., 2, 2] = 1.0
    return _out(extrinsic, was_np), _out(intrinsic, was_np)


def camera_to_pose_encoding(extrinsic: Any, intrinsic: Any, image_size: tuple[int, int]) -> Any:
    """Inverse of `pose_encoding_to_camera`: (extrinsic ``[..., 3, 4]``, intrinsic ``[..., 3, 3]``)
    -> pose encoding ``[..., 9]`` with a unit quaternion (w >= 0)."""
    ext, was_np = _as_tensor(extrinsic)
    intr, _ = _as_tensor(intrinsic)
    height, width = image_size
    quat = rotation_to_quaternion(ext[..., :3, :3])
    fov_h = 2.0 * torch.atan((height / 2.0) / intr[..., 1, 1])
    fov_w = 2.0 * torch.atan((width / 2.0) / intr[..., 0, 0])
    enc = torch.cat([ext[..., :3, 3], quat, fov_h[..., None], fov_w[..., None]], dim=-1)
    return _out(enc, was_np)


def camera_to_world(extrinsic: Any) -> Any:
    """Camera-from-world ``[..., 3, 4]`` -> world-from-camera ``[..., 3, 4]`` (the camera pose)."""
    ext, was_np = _as_tensor(extrinsic)
    rot_t = ext[..., :3, :3].transpose(-1, -2)
    centre = -(rot_t @ ext[..., :3, 3:4])
    return _out(torch.cat([rot_t, centre], dim=-1), was_np)


def unproject_depth(depth: Any, extrinsic: Any, intrinsic: Any) -> Any:
    """Depth maps ``[..., H, W]`` (or ``[..., H, W, 1]``) -> world points ``[..., H, W, 3]``.

    Pixel (i, j) is the ray through (u, v) = (j, i); the point is ``depth * K^-1 (u, v, 1)`` in the
    camera, moved to the world with the inverse of the camera-from-world ``extrinsic [..., 3, 4]``.
    """
    d, was_np = _as_tensor(depth)
    ext, _ = _as_tensor(extrinsic)
    intr, _ = _as_tensor(intrinsic)
    if d.ndim == ext.ndim + 1:  # [..., H, W, 1]: batch dims of the camera + 3
        d = d[..., 0]
    height, width = d.shape[-2:]
    dtype = torch.promote_types(d.dtype, intr.dtype)
    v, u = torch.meshgrid(torch.arange(height, dtype=dtype, device=d.device),
                          torch.arange(width, dtype=dtype, device=d.device), indexing="ij")
    fx, fy = intr[..., 0, 0, None, None], intr[..., 1, 1, None, None]
    cx, cy = intr[..., 0, 2, None, None], intr[..., 1, 2, None, None]
    x = (u - cx) / fx * d
    y = (v - cy) / fy * d
    cam = torch.stack([x, y, d.to(dtype)], dim=-1)  # [..., H, W, 3]
    pose = camera_to_world(ext).to(dtype)  # world-from-camera
    rot, centre = pose[..., None, None, :3, :3], pose[..., None, None, :3, 3]
    world = (rot @ cam[..., None])[..., 0] + centre
    return _out(world, was_np)

