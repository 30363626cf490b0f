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
        # unwritable output paths: refused before connecting (the server address leads nowhere)
        (["stream", str(EXAMPLE_BUILDING), "--out", __file__, "--server", "127.0.0.1:1", "--retries", "1"],
         f"--out {__file__} exists and is not a folder"),
        (["stream", str(EXAMPLE_BUILDING), "--out", "/proc/nope", "--server", "127.0.0.1:1", "--retries", "1"],
         "--out /proc/nope: cannot create the folder"),
        (["stream", str(EXAMPLE_BUILDING), "--out", "/dev/null/x", "--server", "127.0.0.1:1", "--retries", "1"],
         "--out /dev/null/x: cannot create the folder: Not a directory"),
        (["bench-client", "--server", "127.0.0.1:1", "--retries", "1", "--json", "/nonexistent/x.json"],
         "--json /nonexistent/x.json: no such folder"),
        (["bench-client", "--server", "127.0.0.1:1", "--retries", "1", "--json", "/"], "--json / is a folder"),
        # nonsense values name their flag
        (["stream", str(EXAMPLE_BUILDING), "--out", "{out}", "--progress-every", "0"], "--progress-every must be > 0"),
        (["stream", str(EXAMPLE_BUILDING), "--out", "{out}", "--progress-every", "-1"], "--progress-every must be > 0"),
        (["stream", str(EXAMPLE_BUILDING), "--out", "{out}", "--conf-threshold", "-1"], "--conf-threshold must be >= 0"),
        (["stream", str(EXAMPLE_BUILDING), "--out", "{out}", "--conf-threshold", "nan"], "--conf-threshold must be >= 0"),
        (["stream", str(EXAMPLE_BUILDING), "--out", "{out}", "--cache-frames", "-1"], "--cache-frames must be >= 0"),
        (["stream", str(EXAMPLE_BUILDING), "--out", "{out}", "--max-frames", "0"], "--max-frames must be >= 1"),
        (["stream", str(EXAMPLE_BUILDING), "--out", "{out}", "--cache", "full", "--cache-frames", "0"],
         "--cache-frames 0 means no limit"),
        (["bench-client", "--server", "127.0.0.1:1", "--stagger", "-1"], "--stagger must be >= 0"),
        (["bench-client", "--server", "127.0.0.1:1", "--frame-size", "0x5"], "--frame-size needs positive sides"),
        # a numpy MemoryError traceback before any server was asked
        (["bench-client", "--server", "127.0.0.1:1", "--frame-size", "100000x100000"],
         "--frame-size 100000x100000: 10,000,000,000 pixels, more than a server takes by default"),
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


def test_info_refuses_a_frame_size_without_positive_sides(capsys):
    from xstreamvggt_client.cli import main as client_cli

    assert client_cli(["info", "--server", "127.0.0.1:1", "--frame-size", "0x5"]) == 2
    err = capsys.readouterr().err
    assert "--frame-size needs positive sides" in err and len(err.strip().splitlines()) == 1


def test_out_is_checked_before_anything_is_written_or_sent(tmp_path, capsys):
    """A read-only --out fails at once with one line naming it (not after streaming every frame)."""
    import os

    if os.geteuid() == 0:
        pytest.skip("root writes into read-only folders")
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        assert cli(["stream", str(EXAMPLE_BUILDING), "--out", str(locked), "--server", "127.0.0.1:1"]) == 2
    finally:
        locked.chmod(0o700)
    assert "--out" in capsys.readouterr().err


def test_cache_frames_defaults_to_the_source_count_where_a_full_cache_needs_it():
    """--cache full takes the source's count; with no --cache the runner adds it only for a server whose
    default is full (GetServerInfo); --cache-frames is sent as given, 0 = no limit."""
    from types import SimpleNamespace

    from xstreamvggt_client.cli import build_parser, session_config
    from xstreamvggt_client.runner import with_frame_count, with_server_defaults
    from xstreamvggt_client.v1 import reconstruction_pb2 as pb

    def config(*flags: str, count: int | None = 9):
        args = build_parser().parse_args(["stream", "src", "--out", "o", *flags])
        return session_config(args, "folder", count, (70, 98))

    assert config("--cache", "full").cache.max_frames == 9 and config().cache.max_frames == 0
    assert config("--cache-frames", "4").cache.max_frames == 4 and config("--cache-frames", "0").cache.max_frames == 0

    def server(policy):
        limits = pb.Limits(default_cache=pb.CacheSettings(policy=policy), default_target_size=70)
        return SimpleNamespace(server_info=lambda timeout: pb.ServerInfo(limits=limits))

    full, bounded = server(pb.CACHE_POLICY_FULL), server(pb.CACHE_POLICY_XSTREAM)
    assert with_frame_count(full, config(), 9).cache.max_frames == 9
    assert with_server_defaults(full, config(), frame_count=9).cache.max_frames == 9
    assert with_frame_count(bounded, config(), 9).cache.max_frames == 0  # nothing sent that nothing needs
    assert with_frame_count(full, config("--cache", "sliding"), 9).cache.max_frames == 0
    assert with_frame_count(full, config(), None).cache.max_frames == 0  # a video: unknown
    assert with_frame_count(None, config("--cache-frames", "4"), 9).cache.max_frames == 4  # no GetServerInfo


def test_bench_frames_repeat_a_bounded_set_of_arrays():
    """30 frames of 4000x4000 were 30 distinct arrays (1.4 GB); a long run now repeats a few, in order."""
    from xstreamvggt_client.bench import SYNTHETIC_DISTINCT_FRAMES, synthetic_frames

    frames = synthetic_frames(SYNTHETIC_DISTINCT_FRAMES + 5, 14, 28)
    assert len(frames) == SYNTHETIC_DISTINCT_FRAMES + 5 and frames[0].shape == (14, 28, 3)
    assert len({id(f) for f in frames}) == SYNTHETIC_DISTINCT_FRAMES
    assert frames[SYNTHETIC_DISTINCT_FRAMES] is frames[0] and not np.array_equal(frames[0], frames[1])


def test_bench_failure_line_says_sessions_failed_when_they_did(capsys):
    """It always said "some frames did not come back exactly once and in order", even for opens refused."""
    args = ["bench-client", "--server", "127.0.0.1:1", "--retries", "1", "--sessions", "2", "--frames", "2",
            "--cache-frames", "5", "--frame-size", "28x28"]
    assert cli(args) == 1
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith("bench-client: 2 of 2 session(s) failed (first: ServerUnavailable: UNAVAILABLE"), last


def test_info_prints_64_bit_integers_as_json_numbers():
    """proto3's JSON mapping writes int64 fields as strings ("capacity_bytes": "2147483648")."""
    import json

    from google.protobuf.json_format import MessageToDict

    from xstreamvggt_client.cli import _numbers_as_numbers
    from xstreamvggt_client.v1 import reconstruction_pb2 as pb

    info = pb.ServerInfo(version="x", capacity_bytes=2147483648, sessions_active=3,
                         budget=pb.Budget(total_bytes=123456789012), model=pb.ModelInfo(num_parameters=1_200_000_000))
    doc = json.loads(json.dumps(_numbers_as_numbers(info, MessageToDict(info, preserving_proto_field_name=True))))
    assert doc["capacity_bytes"] == 2147483648 and doc["sessions_active"] == 3 and doc["version"] == "x"
    assert doc["budget"]["total_bytes"] == 123456789012 and doc["model"]["num_parameters"] == 1_200_000_000
