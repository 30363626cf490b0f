"""Live view in Foxglove (optional extra `foxglove`: the `foxglove-sdk` package), recorded to MCAP.

While the stream runs, a Foxglove WebSocket server (`--foxglove HOST:PORT`, open it in Foxglove
with "Open connection" -> `ws://HOST:PORT`) and an `.mcap` file receive the same messages:

  /xstreamvggt/points       foxglove.PointCloud         frame "world": every frame's confident points so far
                                                        (voxel-downsampled), x y z float32 + red green blue alpha uint8
  /tf                       foxglove.FrameTransforms    world -> camera_optical_frame (the camera pose)
  /xstreamvggt/image        foxglove.RawImage           frame "camera_optical_frame": rgb8 model input
  /xstreamvggt/depth        foxglove.RawImage           frame "camera_optical_frame": 32FC1, metres, 0 = invalid
  /xstreamvggt/camera_info  foxglove.CameraCalibration  frame "camera_optical_frame": K, P in model-input pixels

Frames, axes and stamps are those of the ROS bag (`robotics`: REP 103 `world`, OpenCV optical frame,
the source's Unix time).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from xstreamvggt_client.extras import install_hint
from xstreamvggt_client.sinks.pointcloud import PointSet, voxel_downsample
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

DEFAULT_ADDRESS = "127.0.0.1:8765"  # Foxglove's default WebSocket port, loopback only unless asked


def parse_address(spec: str) -> tuple[str, int]:
    """"HOST:PORT" (or ":PORT", "PORT") -> (host, port); ValueError naming the expected form."""
    host, _, port = spec.rpartition(":")
    try:
        number = int(port)
    except ValueError:
        raise ValueError(f"--foxglove wants HOST:PORT, got {spec!r}") from None
    if not 0 <= number < 65536:
        raise ValueError(f"--foxglove port must be in 0..65535, got {number}")
    return host or "127.0.0.1", number


class FoxgloveSink:
    """Publish stream results live on a Foxglove WebSocket server and/or write them to an MCAP file.

    address: "HOST:PORT" for the live server (port 0 picks a free one, see `port`), None for none;
    mcap_path: the .mcap file (must not exist unless `overwrite`), None for none. voxel_size: edge for downsampling the
    accumulated cloud, world units (0 = keep every point; None = `auto_voxel_size` of the first frame's
    points)."""

    def __init__(self, address: str | None = DEFAULT_ADDRESS, mcap_path: str | Path | None = None,
                 voxel_size: float | None = None, overwrite: bool = False) -> None:
        try:
            import foxglove
            from foxglove import channels
        except ImportError as e:
            raise RuntimeError(f"--foxglove needs the Foxglove SDK: {install_hint('foxglove')}") from e
        if address is None and mcap_path is None:
            raise ValueError("FoxgloveSink needs an address or an MCAP path")
        self._fg = foxglove
        from foxglove import messages

        self.M: Any = messages
        self.context = foxglove.Context()  # this sink's channels go to its own server and file only
        self.mcap_path = Path(mcap_path) if mcap_path is not None else None
        self.server: Any = None
        self.mcap: Any = None
        if self.mcap_path is not None:
            if self.mcap_path.exists() and not overwrite:
                raise FileExistsError(f"{self.mcap_path} exists")
            self.mcap_path.parent.mkdir(parents=True, exist_ok=True)
            self.mcap = foxglove.open_mcap(self.mcap_path, allow_overwrite=overwrite, context=self.context)
        if address is not None:
            host, port = parse_address(address)
            try:
                self.server = foxglove.start_server(name="xstreamvggt", host=host, port=port, context=self.context)
            except Exception as e:  # the SDK raises its own error type for a port in use or a bad host
                self.close()
                raise RuntimeError(f"--foxglove {address}: cannot start the WebSocket server: {e}") from None
        ctx = self.context
        self.channels: dict[str, Any] = {
            TOPIC_POINTS: channels.PointCloudChannel(TOPIC_POINTS, context=ctx),
            TOPIC_TF: channels.FrameTransformsChannel(TOPIC_TF, context=ctx),
            TOPIC_IMAGE: channels.RawImageChannel(TOPIC_IMAGE, context=ctx),
            TOPIC_DEPTH: channels.RawImageChannel(TOPIC_DEPTH, context=ctx),
            TOPIC_CAMERA_INFO: channels.CameraCalibrationChannel(TOPIC_CAMERA_INFO, context=ctx),
        }
        self.voxel_size = voxel_size
        self.cloud = PointSet(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), np.zeros((0, 3), np.int32))
        self._clock = StampClock()

    @property
    def port(self) -> int | None:
        """The live server's port (the one picked when asked for port 0), None without a server."""
        return None if self.server is None else int(self.server.port)

    def _timestamp(self, stamp_ns: int) -> Any:
        sec, nsec = divmod(stamp_ns, 1_000_000_000)
        return self.M.Timestamp(sec=sec, nsec=nsec)

    def _image(self, array: np.ndarray, encoding: str, stamp: Any) -> Any:
        data = np.ascontiguousarray(array)
        H, W = data.shape[:2]
        return self.M.RawImage(timestamp=stamp, frame_id=CAMERA_FRAME, width=W, height=H, encoding=encoding,
                               step=data.nbytes // H, data=data.tobytes())

    def _points(self, stamp: Any) -> Any:
        M, F = self.M, self.M.PackedElementFieldNumericType
        n = len(self.cloud)
        rec = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
                                 ("blue", "u1"), ("alpha", "u1")])
        xyz = world_points_rep103(self.cloud.points)
        rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        rgb = self.cloud.colors
        rec["red"], rec["green"], rec["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
        rec["alpha"] = 255
        fields = [M.PackedElementField(name=k, offset=4 * i, type=F.Float32) for i, k in enumerate("xyz")]
        fields += [M.PackedElementField(name=k, offset=12 + i, type=F.Uint8)
                   for i, k in enumerate(("red", "green", "blue", "alpha"))]
        identity = M.Pose(position=M.Vector3(x=0.0, y=0.0, z=0.0), orientation=M.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
        return M.PointCloud(timestamp=stamp, frame_id=WORLD_FRAME, pose=identity, point_stride=16, fields=fields,
                            data=rec.tobytes())

    def log_frame(self, timestamp: float, extrinsic: np.ndarray, intrinsic: np.ndarray, depth: np.ndarray,
                  points: np.ndarray, colors: np.ndarray, image: np.ndarray | None = None,
                  depth_valid: np.ndarray | None = None) -> None:
        """One frame, as `RosbagSink.log_frame`: timestamp Unix seconds; extrinsic [3, 4] and points [N, 3]
        in the model's world (published in REP 103 axes); intrinsic [3, 3]; depth [H, W] metres;
        colors [N, 3] uint8; image [H, W, 3] uint8. The points join the accumulated cloud."""
        M = self.M
        stamp_ns = self._clock(timestamp)
        stamp = self._timestamp(stamp_ns)
        t, q = camera_pose_rep103(extrinsic)
        tf = M.FrameTransform(timestamp=stamp, parent_frame_id=WORLD_FRAME, child_frame_id=CAMERA_FRAME,
                              translation=M.Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                              rotation=M.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))
        self.channels[TOPIC_TF].log(M.FrameTransforms(transforms=[tf]), log_time=stamp_ns)
        d = np.asarray(depth, np.float32)
        if depth_valid is not None:
            d = np.where(depth_valid, d, np.float32(0))
        H, W = d.shape[:2]
        K = np.asarray(intrinsic, np.float64)
        P = np.concatenate([K, np.zeros((3, 1))], axis=1)
        info = M.CameraCalibration(timestamp=stamp, frame_id=CAMERA_FRAME, width=W, height=H,
                                   distortion_model="plumb_bob", D=[0.0] * 5, K=K.reshape(-1).tolist(),
                                   R=np.eye(3).reshape(-1).tolist(), P=P.reshape(-1).tolist())
        self.channels[TOPIC_CAMERA_INFO].log(info, log_time=stamp_ns)
        self.channels[TOPIC_DEPTH].log(self._image(d.astype("<f4"), "32FC1", stamp), log_time=stamp_ns)
        if image is not None:
            self.channels[TOPIC_IMAGE].log(self._image(np.asarray(image, np.uint8), "rgb8", stamp), log_time=stamp_ns)
        pts = np.asarray(points, np.float32).reshape(-1, 3)
        new = PointSet(pts, np.asarray(colors, np.uint8).reshape(-1, 3), np.zeros((len(pts), 3), np.int32))
        merged = PointSet(np.concatenate([self.cloud.points, new.points]),
                          np.concatenate([self.cloud.colors, new.colors]),
                          np.concatenate([self.cloud.source, new.source]))
        if self.voxel_size is None and len(pts):
            from xstreamvggt_client.export import auto_voxel_size

            self.voxel_size = auto_voxel_size(pts)
        self.cloud = voxel_downsample(merged, self.voxel_size or 0.0)
        self.channels[TOPIC_POINTS].log(self._points(stamp), log_time=stamp_ns)

    def close(self) -> None:
        """Finish the MCAP file and stop the live server."""
        if self.mcap is not None:
            self.mcap.close()
            self.mcap = None
        if self.server is not None:
            self.server.stop()
            self.server = None

    def __enter__(self) -> FoxgloveSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
