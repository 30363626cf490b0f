"""One streaming run from a source to an output folder: what `xstreamvggt stream` does.

Frames are sent as they are (a folder's JPEG/PNG bytes, raw RGB8 for video and cameras, float
pixels for .npz arrays); the model-input image that colours the outputs is computed here with
the same `xstreamvggt.images.to_model_input` the server applies (numpy + Pillow, no torch), so
colours line up with the predictions, pixel for pixel.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from xstreamvggt.images import to_model_input
from xstreamvggt_client.errors import XStreamError
from xstreamvggt_client.export import ExportOptions, auto_voxel_size, frame_points, write_outputs
from xstreamvggt_client.recording import Recording
from xstreamvggt_client.sinks.pointcloud import confidence_mask, select_points, to_uint8_rgb, voxel_downsample
from xstreamvggt_client.sources import Source, SourceFrame, paced
from xstreamvggt_client.wire import SessionConfig


def latency_summary(latencies_s) -> dict:
    """p50/p95/p99/mean/max in milliseconds (None when empty)."""
    a = np.asarray([x for x in latencies_s if np.isfinite(x)], dtype=np.float64) * 1000.0
    if a.size == 0:
        return {"p50": None, "p95": None, "p99": None, "mean": None, "max": None}
    p50, p95, p99 = np.percentile(a, [50, 95, 99])
    return {"p50": round(p50, 3), "p95": round(p95, 3), "p99": round(p99, 3), "mean": round(a.mean(), 3),
            "max": round(a.max(), 3)}


def model_input_image(frame: SourceFrame, resize: str, target: int) -> np.ndarray:
    """[H, W, 3] float32 in [0, 1]: what the server feeds the model for this frame."""
    image, _mapping = to_model_input(frame.rgb if frame.rgb is not None else frame.pixels, target, resize)
    return image


@dataclass
class StreamJob:
    """Everything a run needs. `rerun`: None, "spawn", an .rrd path or a viewer URL; `rosbag`: a bag folder."""

    source: Source
    client: Any  # XStreamClient
    config: SessionConfig
    out_dir: Path
    export: ExportOptions = field(default_factory=ExportOptions)
    fps: float | None = None
    rerun: str | None = None
    rosbag: Path | None = None
    progress: bool = False
    timeout: float | None = None
    server: str = ""


class _LiveSinks:
    """Per-frame logging to Rerun and/or a rosbag while the stream runs."""

    def __init__(self, job: StreamJob) -> None:
        self.rr = self.bag = None
        self.options = job.export
        if job.rerun:
            from xstreamvggt_client.sinks.rerun_sink import RerunSink

            spec = job.rerun
            if spec == "spawn":
                self.rr = RerunSink(spawn=True)
            elif "://" in spec:
                self.rr = RerunSink(url=spec)
            else:
                self.rr = RerunSink(path=spec)
        if job.rosbag:
            from xstreamvggt_client.sinks.rosbag_sink import RosbagSink

            self.bag = RosbagSink(job.rosbag)

    def log(self, index: int, result, image: np.ndarray) -> None:
        if self.rr is None and self.bag is None:
            return
        one = {k: getattr(result, k)[None] for k in ("world_points", "world_points_conf", "extrinsic", "intrinsic",
                                                     "depth_conf") if getattr(result, k) is not None}
        if result.depth is not None:
            one["depth"] = result.depth[None, ..., None]
        rgb = to_uint8_rgb(image)
        pts = np.zeros((0, 3), np.float32)
        cols = np.zeros((0, 3), np.uint8)
        try:
            p, c = frame_points(one, self.options)
            cloud = select_points(p, c, rgb[None], self.options.conf_threshold, self.options.conf_percentile)
            voxel = auto_voxel_size(cloud.points) if self.options.voxel_size is None else self.options.voxel_size
            cloud = voxel_downsample(cloud, voxel)
            pts, cols = cloud.points, cloud.colors
        except ValueError:
            pass  # points not requested: log cameras and depth only
        depth = None if result.depth is None else result.depth.astype(np.float32)
        if self.rr is not None:
            self.rr.log_frame(index, result.timestamp, result.extrinsic, result.intrinsic, rgb, depth, pts, cols)
        if self.bag is not None and depth is not None:
            valid = None
            if result.depth_conf is not None:
                valid = confidence_mask(result.depth_conf, self.options.conf_threshold, self.options.conf_percentile)
            self.bag.log_frame(result.timestamp, result.extrinsic, result.intrinsic, depth, pts, cols, image=rgb,
                               depth_valid=valid)

    def close(self) -> None:
        for sink in (self.rr, self.bag):
            if sink is not None:
                sink.close()


def run_stream(job: StreamJob) -> dict:
    """Stream `job.source` through the server and write every output; return the summary (also in summary.json)."""
    source, cfg = job.source, job.config
    first = source.peek()
    if cfg.frame_size is None:
        cfg = replace(cfg, frame_size=first.size)
    resize = cfg.resize or "crop"
    target = cfg.target_size or 518
    job.out_dir.mkdir(parents=True, exist_ok=True)

    pending: dict[int, tuple[np.ndarray, str]] = {}

    def frames():
        for seq, frame in enumerate(paced(source, job.fps)):
            pending[seq] = (model_input_image(frame, resize, target), frame.name)
            yield frame

    recording = Recording()
    sinks = _LiveSinks(job)
    sessions: list = []
    bar = None
    if job.progress:
        from tqdm import tqdm

        bar = tqdm(total=source.num_frames, unit="frame", desc="stream", file=sys.stderr, dynamic_ncols=True)
    t0 = time.monotonic()
    interrupted: XStreamError | None = None  # the session failed (e.g. the server drained): keep what arrived
    try:
        for r in job.client.stream(frames(), cfg, timeout=job.timeout, session_out=sessions):
            image, name = pending.pop(r.sequence_number)
            for seq in [k for k in list(pending) if k < r.sequence_number]:
                del pending[seq]  # dropped by the server (results come in order)
            if image.shape[:2] != sessions[0].info.input_size:
                raise ValueError(
                    f"the server's model input is {sessions[0].info.input_size}, but resizing here gave "
                    f"{image.shape[:2]}: pass the server's --resize/--size settings"
                )
            recording.add(r, image, name)
            sinks.log(len(recording) - 1, r, image)
            if bar is not None:
                elapsed = time.monotonic() - t0
                bar.set_postfix(fps=f"{len(recording) / elapsed:.2f}", latency_ms=f"{1000 * r.latency_s:.0f}")
                bar.update(1)
    except XStreamError as e:
        interrupted = e
    finally:
        if bar is not None:
            bar.close()
        sinks.close()
        source.close()
    wall = time.monotonic() - t0
    session = sessions[0] if sessions else None
    if not len(recording):
        raise interrupted or ValueError("the server returned no results")

    arrays = recording.arrays()
    written = write_outputs(job.out_dir, arrays, recording.names, job.export)
    if job.rerun and job.rerun not in ("spawn",) and "://" not in job.rerun:
        written["rerun"] = str(job.rerun)
    if job.rosbag:
        written["rosbag"] = str(job.rosbag)
    summary = build_summary(job, session, recording, arrays, wall, written, cfg)
    if interrupted is not None:
        summary["error"] = str(interrupted)
    (job.out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if interrupted is not None:
        raise interrupted  # after writing the partial outputs: the caller still fails
    return summary


def build_summary(job, session, recording, arrays, wall, written, cfg) -> dict:
    st = session.stats
    span = st.last_result_at - st.first_sent_at
    info, end = session.info, session.end
    return {
        "source": job.source.describe(),
        "server": job.server,
        "session_id": info.session_id,
        "model": info.model_name,
        "frames": len(recording),
        "frames_sent": st.sent,
        "frames_dropped": len(st.dropped),
        "dropped_sequence_numbers": [d.sequence_number for d in st.dropped],
        "input_size": list(info.input_size),
        "frame_size": list(cfg.frame_size),
        "precision": info.precision,
        "cache": {"policy": cfg.cache.policy or "server default", "max_tokens": cfg.cache.max_tokens or None,
                  "kv_bits": cfg.cache.kv_bits or None, "max_frames": cfg.cache.max_frames or None},
        "target_fps": job.fps,
        "wall_seconds": round(wall, 3),
        "fps": round(len(recording) / span, 3) if span > 0 else None,
        "latency_ms": latency_summary(st.latencies_s),
        "server_queue_ms_mean": round(1000 * float(np.mean(arrays["queue_seconds"])), 3),
        "server_compute_ms_mean": round(1000 * float(np.mean(arrays["compute_seconds"])), 3),
        "refusals": st.open.refusals,
        "retries": st.open.retries,
        "admission": st.open.as_dict(),
        "reconnects": {"count": st.reconnects, "frames_resent": st.resent, "duplicate_results": st.duplicates},
        "granted_budget_bytes": info.granted_budget_bytes,
        "cache_budget_bytes": info.cache_budget_bytes,
        "workspace_bytes": info.workspace_bytes,
        "peak_cache_bytes": int(arrays["cache_bytes"].max()),
        "final_cache_len_global": arrays["cache_len_global"][-1].tolist(),
        "end": None if end is None else {"reason": end.reason, "message": end.message,
                                         "frames_received": end.frames_received,
                                         "frames_processed": end.frames_processed,
                                         "frames_dropped": end.frames_dropped},
        "outputs": written,
    }
