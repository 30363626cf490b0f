"""Render a picture of a `xstreamvggt stream` output folder: an input frame, its depth map, and
the accumulated point cloud with the camera path.

`render_preview` draws a labelled figure with matplotlib (optional, extra `plot`); `compose_preview`
needs only numpy and Pillow (what `make demo` uses): input | depth_vis | the cloud splatted from
behind and above the first camera.

    python -m xstreamvggt_client.preview OUT_DIR [--out PNG] [--frame 0] [--max-points 40000] [--plain]

writes OUT_DIR/preview.png unless --out names another file.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from xstreamvggt_client.sinks.ply import read_ply_points


def render_preview(out_dir: str | Path, png: str | Path, frame: int = 0, max_points: int = 40000,
                   title: str | None = None, seed: int = 0) -> Path:
    """Write a 3-panel PNG (frame, depth, cloud) for the stream output in `out_dir`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    arrays = np.load(out_dir / "results.npz")
    points, colors = read_ply_points(out_dir / "scene.ply")
    if len(points) > max_points:
        idx = np.random.default_rng(seed).choice(len(points), max_points, replace=False)
        points, colors = points[idx], colors[idx]
    frame = int(np.clip(frame, 0, len(arrays["images"]) - 1))

    fig = plt.figure(figsize=(15, 4.8), dpi=110)
    ax0 = fig.add_subplot(1, 3, 1)
    ax0.imshow(np.moveaxis(arrays["images"][frame], 0, -1).clip(0, 1))
    ax0.set_title(f"model input, frame {frame}")
    ax0.axis("off")
    ax1 = fig.add_subplot(1, 3, 2)
    depth = arrays["depth"][frame, ..., 0].astype(np.float32)
    im = ax1.imshow(depth, cmap="turbo")
    fig.colorbar(im, ax=ax1, fraction=0.035, label="depth")
    ax1.set_title("predicted depth")
    ax1.axis("off")

    ax2 = fig.add_subplot(1, 3, 3, projection="3d")
    # OpenCV camera axes (x right, y down, z forward) shown as x right, z into the page, -y up.
    if len(points):
        ax2.scatter(points[:, 0], points[:, 2], -points[:, 1], c=colors / 255.0, s=0.4, linewidths=0, depthshade=False)
    if "extrinsic" in arrays:
        E = arrays["extrinsic"].astype(np.float64)
        c = -np.einsum("sji,sj->si", E[:, :, :3], E[:, :, 3])
        ax2.plot(c[:, 0], c[:, 2], -c[:, 1], "r.-", lw=1.5, ms=5, label="camera centres")
        ax2.legend(loc="upper left", fontsize=8)
    if len(points):  # frame the bulk of the cloud, not its outliers
        lo, hi = np.percentile(points, [2, 98], axis=0)
        ax2.set_xlim(lo[0], hi[0])
        ax2.set_ylim(lo[2], hi[2])
        ax2.set_zlim(-hi[1], -lo[1])
    ax2.view_init(elev=20, azim=-70)
    ax2.set_xlabel("x")
    ax2.set_ylabel("z (forward)")
    ax2.set_zlabel("-y (up)")
    ax2.set_title(f"scene.ply: {len(read_ply_points(out_dir / 'scene.ply')[0])} points")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    png = Path(png)
    fig.savefig(png)
    plt.close(fig)
    return png


PANEL_HEIGHT = 360  # pixels of each panel in compose_preview


def _view_rotation(yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """[3, 3] rotation of OpenCV camera axes: turn by `yaw` about y, then look down by `pitch` about x."""
    y, p = np.radians(yaw_deg), np.radians(pitch_deg)
    ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    return rx @ ry


def splat_points(points: np.ndarray, colors: np.ndarray, size: tuple[int, int], yaw_deg: float = 25.0,
                 pitch_deg: float = -20.0, background: int = 24) -> np.ndarray:
    """Draw `points` [N, 3] (OpenCV world) with `colors` [N, 3] uint8 into an [H, W, 3] uint8 image: an
    orthographic view from a camera turned by yaw/pitch, nearer points drawn over farther ones."""
    h, w = size
    img = np.full((h, w, 3), background, np.uint8)
    if len(points) == 0:
        return img
    cam = (np.asarray(points, np.float64) - np.median(points, axis=0)) @ _view_rotation(yaw_deg, pitch_deg).T
    lo, hi = np.percentile(cam[:, :2], [2, 98], axis=0)
    scale = 0.9 * min(w / max(hi[0] - lo[0], 1e-9), h / max(hi[1] - lo[1], 1e-9))
    centre = (lo + hi) / 2
    col = np.rint((cam[:, 0] - centre[0]) * scale + w / 2).astype(np.int64)
    row = np.rint((cam[:, 1] - centre[1]) * scale + h / 2).astype(np.int64)
    order = np.argsort(-cam[:, 2], kind="stable")  # far first: later (nearer) writes win
    for dr in (0, 1):
        for dc in (0, 1):  # 2 x 2 splats so that a sparse cloud still reads as surfaces
            r, c = row[order] + dr, col[order] + dc
            ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
            img[r[ok], c[ok]] = np.asarray(colors, np.uint8)[order][ok]
    return img


def compose_preview(out_dir: str | Path, png: str | Path, frame: int = 0, max_points: int = 200000,
                    seed: int = 0) -> Path:
    """Write input | depth_vis | cloud side by side for the output folder `out_dir` (numpy + Pillow only)."""
    from PIL import Image

    out_dir = Path(out_dir)
    arrays = np.load(out_dir / "results.npz")
    frame = int(np.clip(frame, 0, len(arrays["images"]) - 1))
    rgb = np.rint(np.moveaxis(arrays["images"][frame].astype(np.float32), 0, -1).clip(0, 1) * 255).astype(np.uint8)
    H, W = rgb.shape[:2]
    width = max(1, round(W * PANEL_HEIGHT / H))

    def panel(a: np.ndarray, resample: Image.Resampling) -> Image.Image:
        return Image.fromarray(a).resize((width, PANEL_HEIGHT), resample)

    vis_files = sorted((out_dir / "depth_vis").glob("*.png"))
    if vis_files:
        depth_img = np.asarray(Image.open(vis_files[frame]).convert("RGB"))
    else:
        from xstreamvggt_client.sinks.depth import colorize_depth, depth_range

        d = arrays["depth"][frame, ..., 0].astype(np.float32)
        depth_img = colorize_depth(d, *depth_range(d))
    points, colors = read_ply_points(out_dir / "scene.ply")
    if len(points) > max_points:
        idx = np.random.default_rng(seed).choice(len(points), max_points, replace=False)
        points, colors = points[idx], colors[idx]
    panels = [panel(rgb, Image.Resampling.BILINEAR), panel(depth_img, Image.Resampling.NEAREST),
              Image.fromarray(splat_points(points, colors, (PANEL_HEIGHT, width)))]
    canvas = Image.new("RGB", (3 * width + 2 * 4, PANEL_HEIGHT), (255, 255, 255))
    for i, p in enumerate(panels):
        canvas.paste(p, (i * (width + 4), 0))
    png = Path(png)
    canvas.save(png)
    return png


PROG = "python -m xstreamvggt_client.preview"
NEEDED = ("results.npz", "scene.ply")  # what both pictures read


def _check(args: argparse.Namespace) -> Path:
    """The PNG to write, after checking the folder, the flags and (without --plain) matplotlib."""
    from xstreamvggt_client.cli_options import CLIError, output_file
    from xstreamvggt_client.extras import install_hint

    folder = Path(args.out_dir)
    if not folder.is_dir():
        raise CLIError(f"{folder}: no such folder (pass a `xstreamvggt stream --out` folder)")
    missing = [n for n in NEEDED if not (folder / n).is_file()]
    if missing:
        raise CLIError(f"{folder} is not a `xstreamvggt stream --out` folder with points: no {', '.join(missing)}")
    if args.max_points < 1:
        raise CLIError(f"--max-points must be >= 1, got {args.max_points}")
    if not args.plain:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise CLIError(f"the labelled figure needs matplotlib: {install_hint('plot')} "
                           "(or pass --plain: numpy and Pillow only)") from None
    return output_file(folder / "preview.png" if args.out is None else Path(args.out), "--out")


def main(argv: list[str] | None = None) -> int:
    """The command line: one line naming the PNG written, or an error line and exit status 2."""
    from xstreamvggt_client.cli_options import CLIError

    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("out_dir", metavar="DIR", help="a `xstreamvggt stream --out` folder")
    p.add_argument("--out", default=None, metavar="PNG", help="PNG to write (default: DIR/preview.png)")
    p.add_argument("--frame", type=int, default=0, help="frame shown in the image and depth panels")
    p.add_argument("--max-points", type=int, default=40000, help="points drawn (random subset)")
    p.add_argument("--title", default=None, help="figure title")
    p.add_argument("--plain", action="store_true", help="numpy + Pillow only: three panels, no matplotlib")
    args = p.parse_args(argv)
    try:
        png = _check(args)
        if args.plain:
            print(compose_preview(args.out_dir, png, args.frame, args.max_points))
        else:
            print(render_preview(args.out_dir, png, args.frame, args.max_points, args.title))
    except CLIError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    except (OSError, ValueError, KeyError) as e:  # a damaged results.npz / scene.ply
        print(f"{PROG}: error: cannot read {args.out_dir}: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
