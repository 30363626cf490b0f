"""The same bytes give the same model input on every path: `reconstruct` (`xstreamvggt.io`), the
client (`xstreamvggt_client.sources` / `runner`, what `stream` sends) and the server (`codec`)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from xstreamvggt.cli import main as cli
from xstreamvggt.io import open_sequence
from xstreamvggt_client.runner import model_input_image
from xstreamvggt_client.sources import FolderSource, NpzSource
from xstreamvggt_client.wire import frame_message
from xstreamvggt_server import codec

from conftest import EXAMPLE_BUILDING, SHARED

OFFICIAL = SHARED / "reference" / "preprocess"
MAX_PIXELS = 1 << 24


def _server_input(frame, mode: str, target: int) -> torch.Tensor:
    """What the server makes of the frame the client sends."""
    msg = frame_message(frame, 0).frame
    h, w = frame.size
    return codec.to_model_input(codec.decode_frame(msg, w, h, MAX_PIXELS), mode, target)


def _single(tmp_path: Path, src: Path) -> Path:
    folder = tmp_path / src.stem
    folder.mkdir()
    shutil.copy(src, folder / src.name)
    return folder


def _inputs() -> list[Path]:
    cases = json.loads((OFFICIAL / "index.json").read_text())
    return sorted({SHARED / c["input"] for c in cases})


@pytest.mark.parametrize("mode", ["crop", "pad"])
def test_every_path_gives_the_official_model_input(tmp_path, mode):
    with np.load(OFFICIAL / "official_loader.npz") as data:
        official = {k: data[k] for k in data.files}
    for src in _inputs():
        folder = _single(tmp_path, src)
        (ours,) = list(open_sequence(folder, target=518, mode=mode))
        (frame,) = list(FolderSource(folder))
        assert frame.encoded is not None, src.name  # JPEG/PNG travel as the file's own bytes
        served = _server_input(frame, mode, 518)
        shown = model_input_image(frame, mode, 518)  # what the client colours its outputs with
        want = official[f"{src.stem}__{mode}"]
        assert np.abs(ours.image.numpy() - want).max() == 0.0, src.name
        assert torch.equal(served, ours.image), src.name
        assert np.array_equal(shown.transpose(2, 0, 1), want), src.name
        # the same pixels as a raw RGB8 frame (a camera, a video)
        raw = frame_message(frame.rgb, 0).frame
        assert raw.WhichOneof("image") == "raw"
        h, w = frame.size
        assert torch.equal(codec.to_model_input(codec.decode_frame(raw, w, h, MAX_PIXELS), mode, 518), ours.image)


def test_exif_rotated_photo_is_sent_upright_as_pixels(tmp_path):
    photo = Image.open(EXAMPLE_BUILDING / "0.jpg")
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees clockwise to view
    photo.save(tmp_path / "0.jpg", exif=exif, quality=95)
    (ours,) = list(open_sequence(tmp_path, target=140))
    (frame,) = list(FolderSource(tmp_path))
    assert frame.size == (512, 384) and frame.encoded is None  # the bytes would decode sideways
    assert tuple(ours.image.shape) == (3, 140, 140)  # portrait 384 x 512 -> 140 x 182, centre 140 rows
    assert torch.equal(_server_input(frame, "crop", 140), ours.image)


def test_uint8_and_float_npz_agree_on_every_path(tmp_path):
    rng = np.random.default_rng(0)
    u8 = rng.integers(0, 256, size=(2, 3, 28, 42), dtype=np.uint8)
    for name, images in (("u8", u8), ("float", u8.astype(np.float32) / 255)):
        np.savez(tmp_path / f"{name}.npz", images=images)
        for mode, target in (("crop", 56), ("pad", 56)):
            ours = list(open_sequence(tmp_path / f"{name}.npz", target=target, mode=mode))
            # sides are multiples of the patch: reconstruct takes the frames as they are (stream's `none`)
            assert torch.equal(ours[1].image, torch.from_numpy(u8[1].astype(np.float32) / 255))
            frames = list(NpzSource(tmp_path / f"{name}.npz"))
            assert torch.equal(_server_input(frames[1], "none", target), ours[1].image)
            shown = model_input_image(frames[1], "none", target)
            assert np.array_equal(shown.transpose(2, 0, 1), ours[1].image.numpy())
        # resized on the server: the uint8 and the exact-level float frames give the same tensor
        first = next(iter(NpzSource(tmp_path / f"{name}.npz")))
        first_u8 = next(iter(NpzSource(tmp_path / "u8.npz")))
        assert torch.equal(_server_input(first, "pad", 56), _server_input(first_u8, "pad", 56))


def test_video_frames_agree_on_every_path(tmp_path):
    """GIFs (palette, transparency) and an mp4: `reconstruct`'s frames equal what the server makes of
    the client's (without OpenCV both read through imageio)."""
    iio = pytest.importorskip("imageio.v2")
    pytest.importorskip("imageio_ffmpeg")
    from xstreamvggt_client.sources import VideoSource, _cv2

    if _cv2() is not None:
        pytest.skip("OpenCV decodes videos on the client here")
    rng = np.random.default_rng(1)
    grey = [Image.fromarray(rng.integers(0, 256, (28, 42), dtype=np.uint8)).convert("P") for _ in range(3)]
    grey[0].save(tmp_path / "palette.gif", save_all=True, append_images=grey[1:])
    rgba = [np.dstack([rng.integers(0, 256, (28, 42, 3)), np.where(rng.random((28, 42)) > 0.5, 255, 0)])
            for _ in range(3)]
    alpha = [Image.fromarray(a.astype(np.uint8), "RGBA") for a in rgba]
    alpha[0].save(tmp_path / "alpha.gif", save_all=True, append_images=alpha[1:])
    with iio.get_writer(tmp_path / "clip.mp4", fps=10, macro_block_size=1) as w:
        for _ in range(3):
            w.append_data(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
    for name in ("palette.gif", "alpha.gif", "clip.mp4"):
        ours = [f.image for f in open_sequence(tmp_path / name, target=42, mode="pad")]
        served = [_server_input(f, "pad", 42) for f in VideoSource(tmp_path / name)]
        assert len(ours) == len(served) == 3, name
        assert all(torch.equal(a, b) for a, b in zip(ours, served, strict=True)), name


# ---------------------------------------------------------------- the photos, streamed vs reconstructed

SIZE = 126
OUTPUTS = ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc", "extrinsic", "intrinsic", "images")


@pytest.mark.slow
def test_streamed_photos_give_exactly_what_reconstruct_gives(tmp_path, tiny_dir):
    from test_client_e2e import start_server

    model = ["--model-config", str(tiny_dir / "config.json"), "--weights", str(tiny_dir / "weights.safetensors")]
    assert cli(["reconstruct", str(EXAMPLE_BUILDING), *model, "--size", str(SIZE),
                "--out", str(tmp_path / "r.npz")]) == 0
    # the server on as many threads as `reconstruct` had here: another count sums in another order
    with start_server("--dtype", "float32", "--torch-threads", str(torch.get_num_threads())) as proc:
        assert cli(["stream", str(EXAMPLE_BUILDING), "--server", proc.address, "--out", str(tmp_path / "s"),
                    "--size", str(SIZE), "--cache", "full", "--kv-bits", "16", "--precision", "float32",
                    "--no-progress"]) == 0
    rec, got = np.load(tmp_path / "r.npz"), np.load(tmp_path / "s" / "results.npz")
    assert rec["depth"].shape == (9, 98, SIZE, 1)
    for key in OUTPUTS:
        assert got[key].dtype == rec[key].dtype == np.float32, key
        assert np.array_equal(got[key], rec[key]), f"{key}: max diff {np.abs(got[key] - rec[key]).max():.3g}"


# ---------------------------------------------------------------- the server's calibration size

@pytest.mark.parametrize("mode,want", [("crop", (3, 392, 518)), ("pad", (3, 518, 518))])
def test_calibration_measures_the_default_session_size(tiny_dir, monkeypatch, mode, want):
    from xstreamvggt import session
    from xstreamvggt.weights import load_model
    from xstreamvggt_server.main import XsvServer

    from server_helpers import server_config

    model = load_model(model_config=tiny_dir / "config.json", weights=tiny_dir / "weights.safetensors").eval()
    seen: list[tuple[int, ...]] = []
    real = session.step_sessions

    def step(model, sessions, frames):
        seen.extend(tuple(f.shape) for f in frames)
        return real(model, sessions, frames)

    monkeypatch.setattr(session, "step_sessions", step)
    srv = XsvServer(server_config(calibrate_frames=1, default_resize_mode=mode, default_target_size=518,
                                  max_sessions=1), model=model)
    assert srv.calibrate() > 0
    # the documented default session: a 4:3 camera at --size 518 is 518 x 392 in crop mode
    assert seen and set(seen) == {want}
