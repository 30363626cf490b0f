"""The frames, axes and stamps the robotics outputs share (ROS 2 bag, Foxglove): ROS conventions.

- ``world`` follows REP 103 (x forward, y left, z up): the model's world (the first camera's
  frame, OpenCV axes x right, y down, z forward) turned by `OPENCV_TO_REP103`, so a point straight
  ahead of the first camera is at +x and "up" in its image is +z.
- ``camera_optical_frame`` is each frame's camera with OpenCV axes (REP 103's optical-frame
  convention, the frame images, depth and CameraInfo are in); the transform world -> it is the
  camera pose.
- Stamps are Unix time in nanoseconds: the source's own time (`Source.epoch_s` + frame timestamp),
  strictly increasing.
"""

from __future__ import annotations

import numpy as np

from xstreamvggt_client.geometry import OPENCV_TO_REP103
from xstreamvggt_client.sinks.camera import camera_to_world, rotation_to_quaternion

WORLD_FRAME = "world"
CAMERA_FRAME = "camera_optical_frame"
# Topics of the live Foxglove view and the rosbag2 file (the same names in both).
TOPIC_POINTS = "/xstreamvggt/points"
TOPIC_TF = "/tf"
TOPIC_IMAGE = "/xstreamvggt/image"
TOPIC_DEPTH = "/xstreamvggt/depth"
TOPIC_CAMERA_INFO = "/xstreamvggt/camera_info"


def world_points_rep103(points: np.ndarray) -> np.ndarray:
    """[N, 3] points in the model's world (OpenCV axes) -> [N, 3] float32 in the REP 103 `world`."""
    return (np.asarray(points, np.float64).reshape(-1, 3) @ OPENCV_TO_REP103.T).astype(np.float32)


def camera_pose_rep103(extrinsic: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-from-world [3, 4] (model axes) -> the optical frame's pose in the REP 103 `world`:
    (translation [3], rotation quaternion [4] as x, y, z, w), float64."""
    R_wc, centre = camera_to_world(extrinsic)
    return OPENCV_TO_REP103 @ centre, rotation_to_quaternion(OPENCV_TO_REP103 @ R_wc)


class StampClock:
    """Unix seconds -> strictly increasing nanoseconds (equal times, e.g. repeated timestamps, get +1 ns)."""

    def __init__(self) -> None:
        self._last_ns = -1

    def __call__(self, unix_seconds: float) -> int:
        ns = max(int(round(float(unix_seconds) * 1e9)), self._last_ns + 1)
        self._last_ns = ns
        return ns
