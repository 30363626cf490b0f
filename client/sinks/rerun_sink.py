"""Live 3D view / recording with Rerun (optional extra `rerun`: `pip install 'xstreamvggt-client[rerun]'`).

Entity layout (timeline `frame` = frame index, `capture_time` = the frame's timestamp):
  world                      first camera's frame, OpenCV axes (RDF: x right, y down, z forward)
  world/points               this frame's confident points, coloured
  world/trajectory           camera centres so far
  world/camera               camera-to-world transform of the current frame
  world/camera/image         pinhole (model-input pixels) + RGB image + depth image (metres)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from xstreamvggt_client.sinks.camera import camera_to_world


class RerunSink:
    """Log stream results to an .rrd file (`path`), a spawned viewer (`spawn=True`) or a viewer at `url`."""

    def __init__(
        self,
        path: str | Path | None = None,
        *,
        spawn: bool = False,
        url: str | None = None,
        application_id: str = "xstreamvggt",
    ) -> None:
        try:
            import rerun as rr
        except ImportError as e:
            raise RuntimeError("--rerun needs the rerun SDK: pip install 'xstreamvggt-client[rerun]'") from e
        self._rr = rr
        self.rec = rr.RecordingStream(application_id)
        if path is not None:
            self.rec.save(str(path))
        elif url is not None:
            self.rec.connect_grpc(url)
        elif spawn:
            self.rec.spawn()
        else:
            raise ValueError("RerunSink needs a path, spawn=True or a url")
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)
        self._centres: list[np.ndarray] = []

    def log_frame(
        self,
        index: int,
        timestamp: float,
        extrinsic: np.ndarray,
        intrinsic: np.ndarray,
        image: np.ndarray | None = None,
        depth: np.ndarray | None = None,
        points: np.ndarray | None = None,
        colors: np.ndarray | None = None,
    ) -> None:
        """Log one frame: extrinsic [3, 4] camera-from-world, intrinsic [3, 3], image [H, W, 3] uint8,
        depth [H, W] metres, points [N, 3] world, colors [N, 3] uint8."""
        rr, rec = self._rr, self.rec
        rec.set_time("frame", sequence=int(index))
        rec.set_time("capture_time", duration=float(timestamp))
        R, t = camera_to_world(extrinsic)
        self._centres.append(t)
        rec.log("world/camera", rr.Transform3D(translation=t, mat3x3=R))
        frame = image if image is not None else depth
        if frame is not None:
            H, W = frame.shape[:2]
        else:  # principal point at the image centre
            H, W = int(round(2 * intrinsic[1, 2])), int(round(2 * intrinsic[0, 2]))
        rec.log(
            "world/camera/image",
            rr.Pinhole(
                image_from_camera=np.asarray(intrinsic, np.float32),
                resolution=[W, H],
                camera_xyz=rr.ViewCoordinates.RDF,
            ),
        )
        if image is not None:
            rec.log("world/camera/image/rgb", rr.Image(np.asarray(image, np.uint8)))
        if depth is not None:
            rec.log("world/camera/image/depth", rr.DepthImage(np.asarray(depth, np.float32), meter=1.0))
        if points is not None:
            rec.log("world/points", rr.Points3D(np.asarray(points, np.float32), colors=colors))
        rec.log("world/trajectory", rr.LineStrips3D([np.stack(self._centres).astype(np.float32)]))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()

    def __enter__(self) -> RerunSink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
