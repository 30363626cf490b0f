"""`xstreamvggt stream` / `bench-client` refuse bad arguments with one clear line (exit 2), no traceback."""

from __future__ import annotations

import numpy as np
import pytest

from xstreamvggt.cli import main as cli

from conftest import EXAMPLE_BUILDING, TINY


@pytest.mark.parametrize(
    "args, message",
    [
        (["stream", "/no/such/dir", "--out", "{out}"], "no such file or folder"),
        (["stream", str(EXAMPLE_BUILDING), "--out", "{out}", "--size", "100"], "multiple of 14"),
        (["stream", str(EXAMPLE_BUILDING), "--out", "{out}", "--fps", "0"], "--fps must be > 0"),
        (["stream", str(EXAMPLE_BUILDING), "--out", "{out}", "--voxel-size", "-1"], "--voxel-size"),
        (["stream", str(EXAMPLE_BUILDING), "--out", "{out}", "--tls-ca", "/no/ca.pem"], "no such file"),
        (["stream", str(EXAMPLE_BUILDING), "--out", "{out}", "--server", "127.0.0.1:1", "--retries", "1"],
         "UNAVAILABLE"),
        (["stream", str(EXAMPLE_BUILDING), "--out", "{out}", "--timeout", "-5"], "--timeout must be > 0"),
        (["stream", str(EXAMPLE_BUILDING), "--out", "{out}", "--admission-timeout", "-1"],
         "--admission-timeout must be >= 0"),
        (["bench-client", "--server", "127.0.0.1:1", "--timeout", "0"], "--timeout must be > 0"),
        (["bench-client", "--frame-size", "big", "--server", "127.0.0.1:1"], "--frame-size"),
        (["bench-client", "--sessions", "0", "--server", "127.0.0.1:1"], "--sessions"),
    ],
)
def test_bad_arguments_give_one_line(args, message, tmp_path, capsys):
    args = [a.replace("{out}", str(tmp_path / "out")) for a in args]
    assert cli(args) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_full_cache_needs_a_frame_count(tmp_path, capsys):
    iio = pytest.importorskip("imageio.v2")
    pytest.importorskip("imageio_ffmpeg")
    video = tmp_path / "v.mp4"
    with iio.get_writer(video, fps=5, macro_block_size=1) as w:
        for _ in range(2):
            w.append_data(np.zeros((28, 28, 3), np.uint8))
    assert cli(["stream", str(video), "--out", str(tmp_path / "o"), "--cache", "full", "--server", "127.0.0.1:1"]) == 2
    assert "--cache full needs the number of frames" in capsys.readouterr().err


def test_existing_rosbag_folder_is_refused(tmp_path, capsys):
    (tmp_path / "bag").mkdir()
    assert cli(["stream", str(TINY / "inputs.npz"), "--out", str(tmp_path / "o"), "--rosbag", str(tmp_path / "bag")]) == 2
    assert "exists" in capsys.readouterr().err
