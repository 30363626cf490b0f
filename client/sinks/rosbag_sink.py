"""ROS 2 bags (rosbag2, MCAP storage) written in pure Python with `rosbags` (optional extra `ros`).

Topics per frame (stamp = the frame's Unix time, see `robotics`):
  /xstreamvggt/points       sensor_msgs/msg/PointCloud2  frame "world": x, y, z float32 + rgb (packed float32)
  /xstreamvggt/depth        sensor_msgs/msg/Image        frame "camera_optical_frame": 32FC1, metres, 0 = invalid
  /xstreamvggt/image        sensor_msgs/msg/Image        frame "camera_optical_frame": rgb8 model input (when given)
  /xstreamvggt/camera_info  sensor_msgs/msg/CameraInfo   frame "camera_optical_frame": K / P in model-input pixels
  /tf                       tf2_msgs/msg/TFMessage       world -> camera_optical_frame (the camera pose)
"world" has REP 103 axes (x forward, y left, z up); the optical frame has OpenCV axes (`robotics`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from xstreamvggt_client.extras import install_hint
from xstreamvggt_client.sinks.robotics import (
    CAMERA_FRAME,
    TOPIC_CAMERA_INFO,
    TOPIC_DEPTH,
    TOPIC_IMAGE,
    TOPIC_POINTS,
    TOPIC_TF,
    WORLD_FRAME,
    StampClock,
    camera_pose_rep103,
    world_points_rep103,
)

__all__ = ["CAMERA_FRAME", "WORLD_FRAME", "RosbagSink"]


class RosbagSink:
    """Write stream results to a rosbag2 directory `path` (must not exist yet)."""

    def __init__(self, path: str | Path) -> None:
        try:
            from rosbags.rosbag2 import StoragePlugin, Writer
            from rosbags.typesys import Stores, get_typestore
        except ImportError as e:
            raise RuntimeError(f"--rosbag needs the rosbags package: {install_hint('ros')}") from e
        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(f"{self.path} exists: rosbag2 writes a new directory")
        self.ts = get_typestore(Stores.ROS2_HUMBLE)
        self.T = self.ts.types
        self.writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self.writer.open()
        self.conn = {
            topic: self.writer.add_connection(topic, msgtype, typestore=self.ts)
            for topic, msgtype in (
                (TOPIC_POINTS, "sensor_msgs/msg/PointCloud2"),
                (TOPIC_DEPTH, "sensor_msgs/msg/Image"),
                (TOPIC_IMAGE, "sensor_msgs/msg/Image"),
                (TOPIC_CAMERA_INFO, "sensor_msgs/msg/CameraInfo"),
                (TOPIC_TF, "tf2_msgs/msg/TFMessage"),
            )
        }
        self._clock = StampClock()

    def _header(self, stamp_ns: int, frame_id: str):
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        return self.T["std_msgs/msg/Header"](
            stamp=self.T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame_id
        )

    def _write(self, topic: str, msg, stamp_ns: int) -> None:
        self.writer.write(self.conn[topic], stamp_ns, self.ts.serialize_cdr(msg, msg.__msgtype__))

    def _pointcloud(self, points: np.ndarray, colors: np.ndarray, stamp_ns: int):
        n = len(points)
        rec = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4")])
        rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
        c = np.asarray(colors, np.uint32)
        rec["rgb"] = (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]  # PCL packs 0x00RRGGBB into a float32 field
        Field: Any = self.T["sensor_msgs/msg/PointField"]  # the typestore's class; its constants are not typed
        fields = [
            Field(name=k, offset=4 * i, datatype=Field.FLOAT32, count=1) for i, k in enumerate(("x", "y", "z", "rgb"))
        ]
        return self.T["sensor_msgs/msg/PointCloud2"](
            header=self._header(stamp_ns, WORLD_FRAME),
            height=1,
            width=n,
            fields=fields,
            is_bigendian=False,
            point_step=16,
            row_step=16 * n,
            data=np.frombuffer(rec.tobytes(), np.uint8),
            is_dense=True,
        )

    def _image(self, array: np.ndarray, encoding: str, stamp_ns: int):
        H, W = array.shape[:2]
        data = np.ascontiguousarray(array)
        return self.T["sensor_msgs/msg/Image"](
            header=self._header(stamp_ns, CAMERA_FRAME),
            height=H,
            width=W,
            encoding=encoding,
            is_bigendian=0,
            step=data.nbytes // H,
            data=np.frombuffer(data.tobytes(), np.uint8),
        )

    def _camera_info(self, K: np.ndarray, H: int, W: int, stamp_ns: int):
        K = np.asarray(K, np.float64)
        P = np.concatenate([K, np.zeros((3, 1))], axis=1)
        return self.T["sensor_msgs/msg/CameraInfo"](
            header=self._header(stamp_ns, CAMERA_FRAME),
            height=H,
            width=W,
            distortion_model="plumb_bob",
            d=np.zeros(5),
            k=K.reshape(-1),
            r=np.eye(3).reshape(-1),
            p=P.reshape(-1),
            binning_x=0,
            binning_y=0,
            roi=self.T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
        )

    def _tf(self, extrinsic: np.ndarray, stamp_ns: int):
        t, (qx, qy, qz, qw) = camera_pose_rep103(extrinsic)
        T = self.T
        tf = T["geometry_msgs/msg/TransformStamped"](
            header=self._header(stamp_ns, WORLD_FRAME),
            child_frame_id=CAMERA_FRAME,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=float(t[0]), y=float(t[1]), z=float(t[2])),
                rotation=T["geometry_msgs/msg/Quaternion"](x=float(qx), y=float(qy), z=float(qz), w=float(qw)),
            ),
        )
        return T["tf2_msgs/msg/TFMessage"](transforms=[tf])

    def log_frame(
        self,
        timestamp: float,
        extrinsic: np.ndarray,
        intrinsic: np.ndarray,
        depth: np.ndarray,
        points: np.ndarray,
        colors: np.ndarray,
        image: np.ndarray | None = None,
        depth_valid: np.ndarray | None = None,
    ) -> None:
        """One frame: timestamp Unix seconds, extrinsic [3, 4] camera-from-world and points [N, 3] in the
        model's world (OpenCV axes; written in REP 103 axes), intrinsic [3, 3], depth [H, W] metres
        (`depth_valid` [H, W] bool: others written as 0), colors [N, 3] uint8, image [H, W, 3] uint8."""
        stamp_ns = self._clock(timestamp)  # bag time never goes backwards: equal times get +1 ns
        d = np.asarray(depth, np.float32)
        if depth_valid is not None:
            d = np.where(depth_valid, d, np.float32(0))
        H, W = d.shape[:2]
        self._write(TOPIC_TF, self._tf(extrinsic, stamp_ns), stamp_ns)
        self._write(TOPIC_CAMERA_INFO, self._camera_info(intrinsic, H, W, stamp_ns), stamp_ns)
        self._write(TOPIC_DEPTH, self._image(d.astype("<f4"), "32FC1", stamp_ns), stamp_ns)
        if image is not None:
            self._write(TOPIC_IMAGE, self._image(np.asarray(image, np.uint8), "rgb8", stamp_ns), stamp_ns)
        pts = world_points_rep103(points)
        self._write(TOPIC_POINTS, self._pointcloud(pts, np.asarray(colors).reshape(-1, 3), stamp_ns), stamp_ns)

    def close(self) -> None:
        self.writer.close()

    def __enter__(self) -> RosbagSink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
