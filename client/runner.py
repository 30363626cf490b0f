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

from xstreamvggt_client.errors import ServerUnavailable, XStreamError
from xstreamvggt_client.export import (
    ExportOptions,
    auto_voxel_size,
    frame_points,
    remove_previous_outputs,
    write_outputs,
)
from xstreamvggt_client.images import to_model_input
from xstreamvggt_client.recording import Recording
from xstreamvggt_client.retry import RetryPolicy
from xstreamvggt_client.sinks.pointcloud import confidence_mask, select_points, to_uint8_rgb, voxel_downsample
from xstreamvggt_client.sources import Source, SourceError, SourceFrame, paced
from xstreamvggt_client.v1.wire import POLICIES, RESIZE_MODES
from xstreamvggt_client.wire import CacheRequest, SessionConfig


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


DEFAULT_TARGET_SIZE = 518  # only for servers that do not report their --size (older than Limits field 11)
PROGRESS_EVERY_S = 10.0  # progress lines when stderr is not a terminal (logs, CI)


def server_limits(client: Any, timeout_s: float = 10.0) -> Any:
    """The server's `GetServerInfo` limits, retrying UNAVAILABLE like the client's session opens."""
    policy = getattr(client, "retry", None) or RetryPolicy(max_attempts=1)
    for attempt in range(policy.max_attempts):  # a restarting server: the same patience as the open
        try:
            return client.server_info(timeout=timeout_s).limits
        except ServerUnavailable:
            if attempt + 1 >= policy.max_attempts or not policy.retry_unavailable:
                raise
            time.sleep(policy.delay(attempt, None))
    raise AssertionError("unreachable: the last attempt raises")


def _needs_frame_count(cfg: SessionConfig, frame_count: int | None) -> bool:
    return bool(frame_count) and cfg.cache.policy is None and not cfg.cache.max_frames


def _with_count(cfg: SessionConfig, limits: Any, frame_count: int | None) -> SessionConfig:
    if _needs_frame_count(cfg, frame_count) and POLICIES.name(limits.default_cache.policy, default="") == "full":
        return replace(cfg, cache=replace(cfg.cache, max_frames=int(frame_count or 0)))
    return cfg


def with_frame_count(client: Any, cfg: SessionConfig, frame_count: int | None,
                     timeout_s: float = 10.0) -> SessionConfig:
    """`cfg` with max_frames = `frame_count` when it leaves the policy and the count to a server whose
    default policy is `full`: such a server refuses a session it cannot size, and a bounded default
    needs no count (the client sends nothing it was not given). Asks GetServerInfo only then."""
    if not _needs_frame_count(cfg, frame_count):
        return cfg
    return _with_count(cfg, server_limits(client, timeout_s), frame_count)


def with_server_defaults(client: Any, cfg: SessionConfig, timeout_s: float = 10.0,
                         frame_count: int | None = None) -> SessionConfig:
    """`cfg` with an unset resize mode and target size filled in from the server's GetServerInfo
    (its --resize and --size), so that the colours computed here match the server's model input;
    with `frame_count`, also `with_frame_count`'s max_frames (one GetServerInfo for both)."""
    if cfg.resize and cfg.target_size and not _needs_frame_count(cfg, frame_count):
        return cfg
    limits = server_limits(client, timeout_s)
    resize = cfg.resize or RESIZE_MODES.name(limits.default_resize_mode, default="crop")
    target = cfg.target_size or int(limits.default_target_size) or DEFAULT_TARGET_SIZE
    return replace(_with_count(cfg, limits, frame_count), resize=resize, target_size=target)


class ProgressLines:
    """One line on stderr every `every_s` seconds (and at the end): frames, FPS, latency, cache.

    The terminal gets a tqdm bar instead; these lines are for logs and CI, where a bar shows nothing."""

    def __init__(self, total: int | None, every_s: float = PROGRESS_EVERY_S, file: Any = None,
                 label: str = "stream") -> None:
        self.total, self.every_s, self.label = total, every_s, label
        self.file = file if file is not None else sys.stderr
        self.t0 = self.last = time.monotonic()
        self.frames = 0

    def update(self, latency_s: float, cache_bytes: int, force: bool = False) -> None:
        self.frames += 1
        now = time.monotonic()
        if not force and now - self.last < self.every_s:
            return
        self.last = now
        of = f"/{self.total}" if self.total else ""
        elapsed = now - self.t0
        fps = f"{self.frames / elapsed:.2f}" if elapsed > 1e-3 else "-"  # no rate before any time passed
        print(f"{self.label}: {self.frames}{of} frames, {fps} FPS, latency {1000 * latency_s:.0f} ms, "
              f"cache {cache_bytes / 2**20:.2f} MiB", file=self.file, flush=True)

    def close(self, failed: bool = False) -> None:
        """The last line: `done`, or `stopped` when the run broke off (`failed`)."""
        of = f"/{self.total}" if self.total else ""
        elapsed = time.monotonic() - self.t0
        how = "stopped after" if failed else "done,"
        print(f"{self.label}: {how} {self.frames}{of} frames in {elapsed:.1f} s", file=self.file, flush=True)


@dataclass
class StreamJob:
    """Everything a run needs. `rerun`: None, "spawn", an .rrd path or a viewer URL; `rosbag`: a bag folder;
    `foxglove`: HOST:PORT of a live Foxglove server (also recorded to out_dir/foxglove.mcap).
    `progress`: a tqdm bar (for terminals); `progress_lines`: a line every that many seconds (for logs).
    `size_full_cache`: see `with_frame_count` (off: the config's max_frames, 0 included, is final)."""

    source: Source
    client: Any  # XStreamClient
    config: SessionConfig
    out_dir: Path
    export: ExportOptions = field(default_factory=ExportOptions)
    fps: float | None = None
    rerun: str | None = None
    rosbag: Path | None = None
    progress: bool = False
    progress_lines: float | None = None
    timeout: float | None = None
    server: str = ""
    foxglove: str | None = None
    size_full_cache: bool = True  # send the source's frame count where the server's default cache is `full`


class _LiveSinks:
    """Per-frame logging to Rerun, a rosbag and/or Foxglove while the stream runs."""

    def __init__(self, job: StreamJob) -> None:
        self.rr = self.bag = self.fox = None
        self.options = job.export
        self.unix_time = job.source.unix_time  # robotics stamps: the source's time, never 1970
        if job.rerun:
            from xstreamvggt_client.sinks.rerun_sink import RerunSink

            spec = job.rerun
            fallback = job.out_dir / "recording.rrd"  # where a live view goes when no viewer is there
            if spec == "spawn":
                self.rr = RerunSink(spawn=True, fallback_path=fallback)
            elif "://" in spec:
                self.rr = RerunSink(url=spec, fallback_path=fallback)
            else:
                self.rr = RerunSink(path=spec)
        if job.rosbag:
            from xstreamvggt_client.sinks.rosbag_sink import RosbagSink

            self.bag = RosbagSink(job.rosbag)
        if job.foxglove:
            from xstreamvggt_client.sinks.foxglove_sink import FoxgloveSink

            self.fox = FoxgloveSink(job.foxglove, job.out_dir / "foxglove.mcap", job.export.voxel_size, overwrite=True)

    def log(self, index: int, result, image: np.ndarray) -> None:
        if self.rr is None and self.bag is None and self.fox is None:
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
        for robotics in (self.bag, self.fox):
            if robotics is not None and depth is not None:
                valid = None
                if result.depth_conf is not None:
                    valid = confidence_mask(result.depth_conf, self.options.conf_threshold,
                                            self.options.conf_percentile)
                robotics.log_frame(self.unix_time(result.timestamp), result.extrinsic, result.intrinsic, depth, pts,
                                   cols, image=rgb, depth_valid=valid)

    def paths(self) -> set[Path]:
        """The files these sinks write (a Rerun recording, the Foxglove MCAP)."""
        found = (self.rr.saved_to if self.rr is not None else None,
                 self.fox.mcap_path if self.fox is not None else None)
        return {p for p in found if p is not None}

    def close(self) -> None:
        for sink in (self.rr, self.bag, self.fox):
            if sink is not None:
                sink.close()


def partial_outputs(error: BaseException) -> Path | None:
    """The folder where `run_stream` wrote the outputs of the results that arrived before `error`
    ended its run; None when it wrote none (whatever the folder holds is then an older run's)."""
    return getattr(error, "partial_outputs", None)


def run_stream(job: StreamJob) -> dict:
    """Stream `job.source` through the server and write every output; return the summary (also in summary.json).

    If the run breaks off (the session fails, the source cannot read a frame, Ctrl-C), the results
    that arrived are still written (`summary.json` gets `error`) and the error is raised again;
    `partial_outputs(error)` then names the folder. A source that fails mid-way ends the session
    normally first, so the frames it already sent are answered and written too."""
    source, cfg = job.source, job.config
    first = source.peek()
    if cfg.frame_size is None:
        cfg = replace(cfg, frame_size=first.size)
    cfg = with_server_defaults(job.client, cfg, frame_count=source.num_frames if job.size_full_cache else None)
    resize, target = cfg.resize or "crop", cfg.target_size
    job.out_dir.mkdir(parents=True, exist_ok=True)

    pending: dict[int, tuple[np.ndarray, str]] = {}
    source_error: list[SourceError] = []

    def frames():
        try:
            for seq, frame in enumerate(paced(source, job.fps)):
                pending[seq] = (model_input_image(frame, resize, target), frame.name)
                yield frame
        except SourceError as e:  # stop sending: the session closes and the server answers what it has
            source_error.append(e)

    recording = Recording()
    sinks = _LiveSinks(job)
    sessions: list = []
    bar = None
    if job.progress:
        from tqdm import tqdm

        bar = tqdm(total=source.num_frames, unit="frame", desc="stream", file=sys.stderr, dynamic_ncols=True)
    lines = ProgressLines(source.num_frames, job.progress_lines) if job.progress_lines and bar is None else None
    t0 = time.monotonic()
    # The run broke off (the session failed, the server drained or died, the source failed, Ctrl-C):
    # the results that arrived are still written, then the error is raised again.
    interrupted: BaseException | None = None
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
            if lines is not None:
                lines.update(r.latency_s, r.cache_bytes, force=len(recording) == 1)
    except (XStreamError, SourceError, KeyboardInterrupt) as e:
        interrupted = e
    finally:
        if source_error and interrupted is None:
            interrupted = source_error[0]
        if bar is not None:
            bar.close()
        if lines is not None:
            lines.close(failed=interrupted is not None or sys.exc_info()[0] is not None)
        sinks.close()
        source.close()
    wall = time.monotonic() - t0
    session = sessions[0] if sessions else None
    if not len(recording):
        raise interrupted or ValueError("the server returned no results")

    arrays = recording.arrays()
    remove_previous_outputs(job.out_dir, keep=sinks.paths())  # a shorter run must not leave a longer one's frames
    written = write_outputs(job.out_dir, arrays, recording.names, job.export)
    if sinks.rr is not None and sinks.rr.saved_to is not None:
        written["rerun"] = str(sinks.rr.saved_to)
    if job.rosbag:
        written["rosbag"] = str(job.rosbag)
    if job.foxglove:
        written["foxglove_mcap"] = str(job.out_dir / "foxglove.mcap")
    summary = build_summary(job, session, recording, arrays, wall, written, cfg)
    if interrupted is not None:
        summary["error"] = str(interrupted) or type(interrupted).__name__
    (job.out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if interrupted is not None:
        interrupted.partial_outputs = job.out_dir  # type: ignore[attr-defined]  # see partial_outputs()
        raise interrupted  # after writing the partial outputs: the caller still fails
    return summary


def cache_summary(granted: CacheRequest | None, requested: CacheRequest) -> dict:
    """The cache settings in effect, as the server's SessionAccepted reports them (defaults filled
    in); servers that do not report them: what was asked for, with None for the server's defaults."""
    c = granted or requested
    return {"policy": c.policy or "server default", "max_tokens": c.max_tokens, "kv_bits": c.kv_bits,
            "pool_size": c.pool_size, "group_size": c.group_size, "quantize_camera": c.quantize_camera,
            "max_frames": c.max_frames or None, "reported_by": "server" if granted is not None else "client"}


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
        "cache": cache_summary(info.cache, cfg.cache),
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
