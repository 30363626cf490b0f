"""Frame sources, pacing and the frame -> wire conversion of the client."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from xstreamvggt.v1 import reconstruction_pb2 as pb
from xstreamvggt_client.sources import (
    FolderSource,
    NpzSource,
    SourceError,
    VideoSource,
    open_source,
    paced,
)
from xstreamvggt_client.wire import frame_message, frame_size_of


def _img(h=20, w=30, v=0):
    a = np.zeros((h, w, 3), np.uint8)
    a[..., 0] = v
    a[:, :, 1] = np.arange(w, dtype=np.uint8)[None]
    return a


def test_folder_is_natural_sorted_and_sends_file_bytes(tmp_path):
    for i in (10, 2, 1):
        Image.fromarray(_img(v=i)).save(tmp_path / f"{i}.png")
    Image.fromarray(_img(v=99)).save(tmp_path / "3.jpg", quality=95)
    (tmp_path / "notes.txt").write_text("not an image")
    src = open_source(str(tmp_path), fps=10)
    assert isinstance(src, FolderSource) and src.num_frames == 4 and src.frame_size == (20, 30)
    frames = list(src)
    assert [f.name for f in frames] == ["1.png", "2.png", "3.jpg", "10.png"]
    assert [f.timestamp for f in frames] == pytest.approx([0, 0.1, 0.2, 0.3])
    assert frames[0].encoded == (tmp_path / "1.png").read_bytes()  # sent as the file itself
    np.testing.assert_array_equal(frames[3].rgb, _img(v=10))
    msg = frame_message(frames[2], 7)
    assert msg.frame.WhichOneof("image") == "encoded" and msg.frame.sequence_number == 7
    assert msg.frame.client_timestamp_us == 200000
    assert len(list(open_source(str(tmp_path), max_frames=2))) == 2


def test_folder_with_mixed_sizes_is_refused_clearly(tmp_path):
    Image.fromarray(_img()).save(tmp_path / "0.png")
    Image.fromarray(_img(h=22)).save(tmp_path / "1.png")
    with pytest.raises(SourceError, match="1.png is 30x22, but the first frame is 30x20"):
        list(open_source(str(tmp_path)))


def test_npz_float_frames_become_lossless_pixels(tmp_path):
    rng = np.random.default_rng(0)
    images = rng.random((3, 3, 14, 28), dtype=np.float32)
    np.savez(tmp_path / "seq.npz", images=images)
    src = open_source(str(tmp_path / "seq.npz"))
    assert isinstance(src, NpzSource) and src.num_frames == 3 and src.frame_size == (14, 28)
    frames = list(src)
    msg = frame_message(frames[1], 1).frame
    assert msg.WhichOneof("image") == "pixels" and msg.pixels.dtype == pb.DTYPE_FLOAT32
    assert list(msg.pixels.shape) == [14, 28, 3]
    np.testing.assert_array_equal(np.frombuffer(msg.pixels.data, "<f4").reshape(14, 28, 3),
                                  images[1].transpose(1, 2, 0))
    np.savez(tmp_path / "bad.npz", images=images * 2)
    with pytest.raises(SourceError, match=r"lie in \[0, 1\]"):
        list(open_source(str(tmp_path / "bad.npz")))
    np.savez(tmp_path / "other.npz", frames=images)
    with pytest.raises(SourceError, match="no 'images' array"):
        open_source(str(tmp_path / "other.npz"))


def test_video_file_frames_and_timestamps(tmp_path):
    iio = pytest.importorskip("imageio.v2")
    pytest.importorskip("imageio_ffmpeg")
    path = tmp_path / "clip.mp4"
    with iio.get_writer(path, fps=10, macro_block_size=1) as w:
        for i in range(5):
            w.append_data(np.full((48, 64, 3), 40 * i, np.uint8))
    src = open_source(str(path), max_frames=4)
    assert isinstance(src, VideoSource)
    frames = list(src)
    assert len(frames) == 4 and frames[0].size == (48, 64)
    assert [f.timestamp for f in frames] == pytest.approx([0, 0.1, 0.2, 0.3], abs=1e-3)
    assert [round(float(f.rgb.mean()) / 40) for f in frames] == [0, 1, 2, 3]  # grey levels survive H.264
    msg = frame_message(frames[2], 2).frame
    assert msg.WhichOneof("image") == "raw" and (msg.raw.width, msg.raw.height) == (64, 48)


def test_open_source_errors_name_the_problem(tmp_path):
    with pytest.raises(SourceError, match="no such file or folder"):
        open_source(str(tmp_path / "missing"))
    Image.fromarray(_img()).save(tmp_path / "one.png")
    with pytest.raises(SourceError, match="single image"):
        open_source(str(tmp_path / "one.png"))
    (tmp_path / "x.csv").write_text("1,2")
    with pytest.raises(SourceError, match="unknown source type"):
        open_source(str(tmp_path / "x.csv"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceError, match="no images"):
        open_source(str(tmp_path / "empty"))
    try:
        import cv2  # noqa: F401
    except ImportError:
        with pytest.raises(SourceError, match="needs OpenCV"):
            open_source("0")


def test_paced_releases_frames_like_a_camera():
    now = [0.0]
    sleeps = []

    def clock():
        return now[0]

    def sleep(s):
        sleeps.append(s)
        now[0] += s

    times = []
    for _ in paced(range(5), 10.0, clock=clock, sleep=sleep):
        times.append(now[0])
        now[0] += 0.01  # work per frame
    assert times == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4])
    # A stall longer than a period re-anchors: no burst of catch-up frames afterwards.
    now[0], times = 0.0, []
    for i in paced(range(4), 10.0, clock=clock, sleep=sleep):
        times.append(now[0])
        now[0] += 0.5 if i == 1 else 0.0
    assert times == pytest.approx([0.0, 0.1, 0.6, 0.7])
    assert list(paced(range(3), None)) == [0, 1, 2]


def test_frame_message_kinds_and_sizes():
    rgb = _img()
    assert frame_message(rgb, 0).frame.WhichOneof("image") == "raw"
    assert frame_message(rgb.astype(np.float32) / 255, 0).frame.WhichOneof("image") == "pixels"
    png = frame_message(Image.fromarray(rgb), 0).frame
    assert png.WhichOneof("image") == "encoded" and png.encoded.startswith(b"\x89PNG")
    assert frame_size_of(png.encoded) == (20, 30) and frame_size_of(rgb) == (20, 30)
    with pytest.raises(ValueError, match=r"\[H, W, 3\]"):
        frame_message(np.zeros((4, 4)), 0)
    with pytest.raises(ValueError, match="uint8 or float"):
        frame_message(np.zeros((4, 4, 3), np.int32), 0)
