"""A web page for the service (Gradio, extra `ui`): upload photos or a video, or take webcam shots;
the page streams them through a server with the client SDK (the same `runner.run_stream` as
`xstreamvggt stream`) and shows the accumulated point cloud (glTF), a frame's depth and confidence, a
confidence slider that re-filters the cloud without streaming again, and the session's memory and FPS.

    xstreamvggt ui --server HOST:PORT [--host 127.0.0.1] [--port 7860]

Torch-free: numpy, Pillow, grpcio and gradio. Everything the page shows comes from the output folder
that `run_stream` writes (results.npz, summary.json), one folder per run under `work_dir`.
"""

from __future__ import annotations

import itertools
import shutil
import tempfile
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from xstreamvggt_client.export import ExportOptions, scene_cloud
from xstreamvggt_client.sinks.depth import colorize_depth, colormap, depth_range
from xstreamvggt_client.sinks.glb import write_glb_points

VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".gif")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff")
MAX_PERCENTILE = 95.0  # the slider's top: dropping more leaves too few points to look at


@dataclass
class Run:
    """One finished stream: its folder, arrays (results.npz) and summary (summary.json)."""

    out_dir: Path
    arrays: dict[str, np.ndarray]
    summary: dict


def memory_text(summary: dict) -> str:
    """Markdown lines with the session's memory (bytes from SessionAccepted and the results) and FPS."""
    mib = 2**20
    lat = summary.get("latency_ms") or {}
    fps = summary.get("fps")
    lines = [
        f"**{summary['frames']} frames** from `{summary.get('server', '')}` "
        f"(model `{summary.get('model', '')}`, input {summary['input_size'][1]} x {summary['input_size'][0]})",
        f"- FPS: **{fps:.2f}**" if fps else "- FPS: n/a (one frame)",
        f"- latency p50 / p95: {lat.get('p50')} / {lat.get('p95')} ms",
        f"- cache: peak **{summary['peak_cache_bytes'] / mib:.2f} MiB** of a "
        f"{summary['cache_budget_bytes'] / mib:.2f} MiB budget; session granted "
        f"{summary['granted_budget_bytes'] / mib:.2f} MiB "
        f"(cache + workspace {summary['workspace_bytes'] / mib:.2f} MiB)",
        f"- frames dropped: {summary['frames_dropped']}",
    ]
    return "\n".join(lines)


def confidence_image(conf: np.ndarray, threshold: float) -> np.ndarray:
    """[H, W] confidences -> [H, W, 3] uint8 on a log scale (confidences are >= 1); below `threshold`: grey."""
    c = np.log(np.maximum(np.asarray(conf, np.float64), 1.0))
    lo, hi = np.percentile(c, [2, 98])
    rgb = colormap(1.0 - (c - lo) / max(hi - lo, 1e-12))  # confident = bright
    rgb[np.asarray(conf) < threshold] = 80
    return rgb


class UIBackend:
    """What the page does, without the page: stream inputs through the server, render a run.

    `make_client()` returns an XStreamClient (or anything with `stream` and `server_info`).
    """

    def __init__(self, make_client: Callable[[], Any], server: str, work_dir: Path | None = None) -> None:
        self.make_client, self.server = make_client, server
        self.work_dir = Path(work_dir or tempfile.mkdtemp(prefix="xstreamvggt-ui-"))
        self._ids = itertools.count()
        self._lock = threading.Lock()

    def _new_dir(self) -> Path:
        with self._lock:
            path = self.work_dir / f"run_{next(self._ids):04d}"
        path.mkdir(parents=True)
        return path

    def stage_inputs(self, files: list[str], webcam_frames: list[np.ndarray], run_dir: Path) -> Path:
        """A source path for `open_source`: one uploaded video as it is, else a folder of the images
        (uploads in name order, then webcam shots in capture order)."""
        from PIL import Image

        paths = [Path(f) for f in files or []]
        videos = [p for p in paths if p.suffix.lower() in VIDEO_SUFFIXES]
        if videos:
            if len(paths) > 1 or webcam_frames:
                raise ValueError("give one video, or images (uploads and webcam shots), not both")
            return videos[0]
        folder = run_dir / "input"
        folder.mkdir()
        images = sorted((p for p in paths if p.suffix.lower() in IMAGE_SUFFIXES), key=lambda p: p.name)
        if len(images) != len(paths):
            odd = sorted({p.suffix or p.name for p in paths} - set(IMAGE_SUFFIXES))
            raise ValueError(f"not an image or video: {', '.join(odd)}")
        for i, p in enumerate(images):
            shutil.copy(p, folder / f"{i:05d}_{p.name}")  # keeps the file's own bytes (sent as they are)
        for j, frame in enumerate(webcam_frames or []):
            Image.fromarray(np.asarray(frame, np.uint8)).save(folder / f"{len(images) + j:05d}_webcam.png")
        if not any(folder.iterdir()):
            raise ValueError("upload photos or a video, or take webcam shots first")
        return folder

    def reconstruct(self, files: list[str], webcam_frames: list[np.ndarray], percentile: float = 0.0) -> Run:
        """Stream the inputs through the server; the run's outputs land in a new folder."""
        from xstreamvggt_client.runner import StreamJob, run_stream
        from xstreamvggt_client.sources import open_source
        from xstreamvggt_client.wire import SessionConfig

        run_dir = self._new_dir()
        source = open_source(str(self.stage_inputs(files, webcam_frames, run_dir)))
        client = self.make_client()
        try:
            config = SessionConfig(precision="float32", label="xstreamvggt-ui")  # resize, size: the server's
            job = StreamJob(source=source, client=client, config=config, out_dir=run_dir / "out",
                            export=ExportOptions(conf_percentile=percentile), server=self.server)
            summary = run_stream(job)
        finally:
            client.close()
        arrays = dict(np.load(run_dir / "out" / "results.npz"))
        return Run(run_dir / "out", arrays, summary)

    def render(self, run: Run, percentile: float, frame: int = 0) -> tuple[str, np.ndarray, np.ndarray, str]:
        """(GLB path of the cloud filtered at `percentile`, depth [H, W, 3] uint8, confidence [H, W, 3]
        uint8 of `frame`, memory/FPS markdown)."""
        percentile = float(np.clip(percentile, 0.0, MAX_PERCENTILE))
        cloud, _voxel = scene_cloud(run.arrays, ExportOptions(conf_percentile=percentile))
        glb = run.out_dir / f"scene_p{percentile:04.1f}.glb"  # a new name per value: the browser reloads it
        if not glb.exists():
            write_glb_points(glb, cloud.points, cloud.colors)
        frame = int(np.clip(frame, 0, len(run.arrays["images"]) - 1))
        depth = np.asarray(run.arrays["depth"], np.float32)[..., 0]
        conf_all = np.asarray(run.arrays["depth_conf"], np.float32)
        threshold = float(np.percentile(conf_all, percentile)) if percentile > 0 else 1.0
        valid = conf_all >= threshold
        near, far = depth_range(depth, valid)
        depth_rgb = colorize_depth(depth[frame], near, far, valid[frame])
        text = memory_text(run.summary) + f"\n- cloud: {len(cloud)} points (confidence >= {threshold:.3g})"
        return str(glb), depth_rgb, confidence_image(conf_all[frame], threshold), text


def build_app(backend: UIBackend) -> Any:
    """The Gradio Blocks page over `backend`."""
    import gradio as gr

    with gr.Blocks(title="XStreamVGGT") as app:
        gr.Markdown(f"## XStreamVGGT: streaming 3D reconstruction\nServer: `{backend.server}`. Upload photos "
                    "(streamed in name order) or one video, or take webcam shots, then **Reconstruct**.")
        run_state = gr.State(None)
        shots = gr.State([])
        with gr.Row():
            with gr.Column(scale=1):
                files = gr.File(file_count="multiple", file_types=["image", "video"], label="photos or a video",
                                height=150, elem_id="xsv-files")
                webcam = gr.Image(sources=["webcam"], type="numpy", label="webcam", height=180, elem_id="xsv-webcam")
                add_shot = gr.Button("add webcam shot", size="sm")
                shot_count = gr.Markdown("webcam shots: 0")
                percentile = gr.Slider(0, MAX_PERCENTILE, value=0, step=5, elem_id="xsv-conf",
                                       label="confidence threshold: drop the least confident P % of points")
                frame = gr.Slider(0, 1, value=0, step=1, label="frame shown (depth, confidence)", elem_id="xsv-frame")
                go = gr.Button("Reconstruct", variant="primary", elem_id="xsv-run")
            with gr.Column(scale=2):
                cloud = gr.Model3D(label="point cloud (glTF, y up)", display_mode="point_cloud", height=420,
                                   clear_color=(0.1, 0.1, 0.12, 1.0), elem_id="xsv-cloud")
                with gr.Row():
                    depth = gr.Image(label="depth (near bright, far dark)", type="numpy", elem_id="xsv-depth",
                                     interactive=False, height=220)
                    conf = gr.Image(label="confidence (grey: below threshold)", type="numpy", elem_id="xsv-confmap",
                                    interactive=False, height=220)
                stats = gr.Markdown("", elem_id="xsv-stats")

        def add(image: np.ndarray | None, taken: list) -> tuple[list, str]:
            taken = taken + ([image] if image is not None else [])
            return taken, f"webcam shots: {len(taken)}"

        def run(paths: list[str] | None, taken: list, p: float):
            try:
                result = backend.reconstruct(paths or [], taken, p)
            except Exception as e:  # shown on the page, one line (the CLI's errors are one line too)
                raise gr.Error(str(e).splitlines()[0] if str(e) else type(e).__name__) from None
            glb, d, c, text = backend.render(result, p, 0)
            n = len(result.arrays["images"])
            return result, glb, d, c, text, gr.Slider(0, max(n - 1, 1), value=0, step=1)  # Gradio needs max > min

        def rerender(result: Run | None, p: float, f: float):
            if result is None:
                return gr.skip(), gr.skip(), gr.skip(), gr.skip()
            return backend.render(result, p, int(f))

        add_shot.click(add, [webcam, shots], [shots, shot_count])
        go.click(run, [files, shots, percentile], [run_state, cloud, depth, conf, stats, frame])
        percentile.release(rerender, [run_state, percentile, frame], [cloud, depth, conf, stats])
        frame.release(rerender, [run_state, percentile, frame], [cloud, depth, conf, stats])
    return app


def launch(backend: UIBackend, host: str = "127.0.0.1", port: int = 7860, block: bool = True) -> Any:
    """Serve the page on host:port (loopback by default); `block=False` returns once it listens."""
    import gradio as gr

    app = build_app(backend)
    theme = gr.themes.Default(font=["ui-sans-serif", "system-ui", "sans-serif"],  # no web fonts: works offline
                              font_mono=["ui-monospace", "monospace"])
    app.queue(default_concurrency_limit=2).launch(
        server_name=host, server_port=port, share=False, inbrowser=False, prevent_thread_lock=not block,
        quiet=True, footer_links=[], allowed_paths=[str(backend.work_dir)], theme=theme, ssr_mode=False)
    return app
