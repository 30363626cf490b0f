"""Camera pose helpers for the sinks: numpy in, numpy out (`xstreamvggt_client.geometry`, no torch)."""

from __future__ import annotations

import numpy as np

from xstreamvggt_client import geometry
from xstreamvggt_client.geometry import nearest_rotation

__all__ = ["camera_to_world", "nearest_rotation", "rotation_to_quaternion"]


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """[3, 3] rotation -> unit quaternion [4] float64 as (x, y, z, w), w >= 0."""
    return geometry.rotation_to_quaternion(nearest_rotation(R))


def camera_to_world(extrinsic: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-from-world [3, 4] -> (R_wc [3, 3], camera centre [3]) float64: the camera's pose in the world."""
    E = np.asarray(extrinsic, dtype=np.float64).copy()
    E[:3, :3] = nearest_rotation(E[:3, :3])
    pose = geometry.camera_to_world(E)
    return pose[:, :3], pose[:, 3]
