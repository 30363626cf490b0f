"""Live 3D view / recording with Rerun (optional extra `rerun`, see `xstreamvggt_client.extras.install_hint`).

Entity layout (timeline `frame` = frame index, `capture_time` = the frame's timestamp):
  world                      first camera's frame, OpenCV axes (RDF: x right, y down, z forward)
  world/points               this frame's confident points, coloured
  world/trajectory           camera centres so far
  world/camera               camera-to-world transform of the current frame
  world/camera/image         pinhole (model-input pixels) + RGB image + depth image (metres)
"""

from __future__ import annotations

import socket
import sys
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np

from xstreamvggt_client.extras import install_hint
from xstreamvggt_client.sinks.camera import camera_to_world

DEFAULT_VIEWER_PORT = 9876  # the port a spawned Rerun viewer listens on
PROBE_TIMEOUT_S = 1.0


def viewer_listening(url: str | None, timeout_s: float = PROBE_TIMEOUT_S) -> bool:
    """Whether something accepts TCP connections at the viewer `url` (None: a local viewer's default port)."""
    parts = urlsplit(url) if url else None
    host = (parts.hostname if parts else None) or "127.0.0.1"
    port = (parts.port if parts else None) or DEFAULT_VIEWER_PORT
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


class RerunSink:
    """Log stream results to an .rrd file (`path`), a spawned viewer (`spawn=True`) or a viewer at `url`.

    With `fallback_path`, a viewer that cannot be spawned or reached (a headless machine, nothing
    listening at `url`) is not an error: a warning goes to stderr and the recording is saved there;
    `saved_to` then names the file.
    """

    def __init__(
        self,
        path: str | Path | None = None,
        *,
        spawn: bool = False,
        url: str | None = None,
        application_id: str = "xstreamvggt",
        fallback_path: str | Path | None = None,
    ) -> None:
        try:
            import rerun as rr
        except ImportError as e:
            raise RuntimeError(f"--rerun needs the rerun SDK: {install_hint('rerun')}") from e
        self._rr = rr
        self.rec = rr.RecordingStream(application_id)
        self.saved_to: Path | None = None
        if path is not None:
            self.rec.save(str(path))
            self.saved_to = Path(path)
        elif url is not None or spawn:
            problem = self._connect(url)
            if problem is not None:
                if fallback_path is None:
                    raise RuntimeError(problem)
                print(f"warning: {problem}; saving the recording to {fallback_path} instead "
                      f"(open it with `rerun {fallback_path}`)", file=sys.stderr)
                self.rec = rr.RecordingStream(application_id)
                self.rec.save(str(fallback_path))
                self.saved_to = Path(fallback_path)
        else:
            raise ValueError("RerunSink needs a path, spawn=True or a url")
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)
        self._centres: list[np.ndarray] = []

    def _connect(self, url: str | None) -> str | None:
        """Connect to the viewer at `url`, or spawn one; None on success, else what went wrong."""
        if url is None:
            try:
                self.rec.spawn()  # starts a local viewer (or reuses one on the default port), then connects
            except RuntimeError as e:
                return f"cannot start a Rerun viewer ({str(e).splitlines()[0]})"
            return None
        if not viewer_listening(url):
            return f"no Rerun viewer listens at {url}"
        self.rec.connect_grpc(url)
        return None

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
