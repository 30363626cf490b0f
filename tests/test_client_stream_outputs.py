"""`xstreamvggt stream` against an in-process tiny server whose default cache is `full`: the frame
count goes with a plain run, a source that fails mid-way keeps what was computed, a reused --out
folder holds only this run's outputs, summary.json records the cache in effect, and the preview
helper fails with one line."""

from __future__ import annotations

import json
import shutil
import sys

import numpy as np
import pytest

from xstreamvggt.cli import main as cli
from xstreamvggt_client import extras, preview

from conftest import EXAMPLE_BUILDING
from server_helpers import running_server

FLAGS = ["--size", "70", "--no-progress"]  # 70 x 56 model input keeps each run around a second


@pytest.fixture(scope="module")
def server(model):
    with running_server(model=model) as s:  # default cache: full, kv_bits 16 (server_helpers.FULL16)
        yield f"127.0.0.1:{s.port}"


@pytest.fixture(scope="module")
def building(server, tmp_path_factory):
    """A run of the nine photos (the frame count given, so that these tests need no other fix)."""
    out = tmp_path_factory.mktemp("building") / "run"
    assert cli(["stream", str(EXAMPLE_BUILDING), "--server", server, "--out", str(out), "--cache-frames", "9",
                *FLAGS]) == 0
    return out


def _summary(out) -> dict:
    return json.loads((out / "summary.json").read_text())


def _photos_with_a_bad_one(tmp_path, bad: str):
    folder = tmp_path / "photos"
    shutil.copytree(EXAMPLE_BUILDING, folder)
    (folder / bad).write_bytes(b"not a jpeg")
    return folder


def test_a_plain_run_sends_the_frame_count_and_records_the_cache_in_effect(server, tmp_path):
    out = tmp_path / "plain"  # no --cache, no --cache-frames: the server's default `full` needs the count
    assert cli(["stream", str(EXAMPLE_BUILDING), "--server", server, "--out", str(out), *FLAGS]) == 0
    cache = _summary(out)["cache"]
    assert cache["policy"] == "full" and cache["max_frames"] == 9 and cache["kv_bits"] == 16
    assert cache["reported_by"] == "server" and cache["max_tokens"] > 0 and cache["group_size"] > 0


def test_a_bounded_policy_gets_no_frame_limit(server, tmp_path):
    out = tmp_path / "o"
    assert cli(["stream", str(EXAMPLE_BUILDING), "--server", server, "--out", str(out), "--cache", "sliding",
                "--cache-tokens", "64", *FLAGS]) == 0
    s = _summary(out)
    assert s["frames"] == 9 and s["cache"]["policy"] == "sliding" and s["cache"]["max_tokens"] == 64
    assert s["cache"]["max_frames"] is None and s["cache"]["kv_bits"] == 4


def test_bench_client_sends_its_frame_count_to_a_full_default(server, tmp_path):
    report = tmp_path / "bench.json"
    assert cli(["bench-client", "--server", server, "--sessions", "1", "--frames", "2", "--frame-size", "70x98",
                "--resize", "none", "--json", str(report)]) == 0
    assert json.loads(report.read_text())["all_frames_once_in_order"]


# 9.jpg: a tenth and last file; 6.jpg: the seventh of nine, read while frames 0-5 are in flight
@pytest.mark.parametrize("bad, good", [("9.jpg", 9), ("6.jpg", 6)])
def test_an_unreadable_image_keeps_every_result_before_it(server, tmp_path, capsys, bad, good):
    folder = _photos_with_a_bad_one(tmp_path, bad)
    out = tmp_path / "o"
    rc = cli(["stream", str(folder), "--server", server, "--out", str(out), "--size", "70", "--progress-every", "60",
              "--cache-frames", "10"])  # the count given: this test needs no other fix
    err = capsys.readouterr().err
    assert rc == 2
    (line,) = [e for e in err.splitlines() if "error:" in e]
    assert f"cannot read image {folder / bad}: " in line and line.count("cannot read image") == 1
    assert "BytesIO" not in line and f"partial outputs in {out}" in line
    assert "done" not in err and f"stream: stopped after {good}/" in err
    s = _summary(out)
    assert s["frames"] == s["frames_sent"] == good and "cannot read image" in s["error"]
    assert len(np.load(out / "results.npz")["images"]) == good
    assert len(list((out / "depth").glob("*.npy"))) == good


def test_a_reused_folder_holds_only_this_runs_outputs(building, server, tmp_path):
    out = tmp_path / "reused"
    shutil.copytree(building, out)
    (out / "notes.txt").write_text("mine")
    (out / "depth" / "README.txt").write_text("mine too")
    (out / "colmap" / "project.ini").write_text("a COLMAP GUI project")
    (out / "preview.png").write_bytes(b"a picture of the nine-frame run")
    (out / "recording.rrd").write_bytes(b"an earlier run's --rerun fallback")
    assert cli(["stream", str(EXAMPLE_BUILDING), "--server", server, "--out", str(out), "--max-frames", "3",
                *FLAGS]) == 0
    assert sorted(p.name for p in (out / "depth").iterdir()) == ["0.npy", "0.png", "1.npy", "1.png", "2.npy", "2.png",
                                                                 "README.txt"]
    assert len(list((out / "depth_vis").iterdir())) == 3 and len(list((out / "colmap" / "images").iterdir())) == 3
    assert (out / "notes.txt").read_text() == "mine" and (out / "colmap" / "project.ini").exists()
    assert not (out / "preview.png").exists() and not (out / "recording.rrd").exists()
    assert _summary(out)["frames"] == 3 and len(np.load(out / "results.npz")["images"]) == 3


def test_a_folder_that_holds_no_earlier_run_is_never_cleared(server, tmp_path):
    """A data set's own depth/ (TUM RGB-D keeps its ground truth there) survives a run into its folder."""
    out = tmp_path / "dataset"
    (out / "depth").mkdir(parents=True)
    (out / "depth" / "1305031102.160407.png").write_bytes(b"ground truth")
    (out / "summary.json").write_text('{"sequence": "fr1/desk"}')  # somebody else's summary
    assert cli(["stream", str(EXAMPLE_BUILDING), "--server", server, "--out", str(out), "--max-frames", "2",
                *FLAGS]) == 0
    assert (out / "depth" / "1305031102.160407.png").read_bytes() == b"ground truth"
    assert sorted(p.name for p in (out / "depth").iterdir()) == ["0.npy", "0.png", "1.npy", "1.png",
                                                                 "1305031102.160407.png"]


def test_a_run_refused_at_open_leaves_the_folder_and_claims_no_partial_outputs(building, server, tmp_path, capsys):
    out = tmp_path / "kept"
    shutil.copytree(building, out)
    # --cache-frames 0 = no limit, which the server's default `full` policy refuses
    rc = cli(["stream", str(EXAMPLE_BUILDING), "--server", server, "--out", str(out), "--cache-frames", "0",
              "--retries", "1", *FLAGS])
    err = capsys.readouterr().err
    assert rc == 2 and "max_frames" in err and "partial outputs" not in err
    assert _summary(out)["frames"] == 9 and len(list((out / "depth").glob("*.png"))) == 9


def test_the_cache_summary_falls_back_to_the_request_when_the_server_does_not_report_it():
    from xstreamvggt_client.runner import cache_summary
    from xstreamvggt_client.v1 import reconstruction_pb2 as pb
    from xstreamvggt_client.wire import CacheRequest, SessionInfo

    assert SessionInfo.from_proto(pb.SessionAccepted(session_id="s")).cache is None
    s = cache_summary(None, CacheRequest(max_frames=9))
    assert s["policy"] == "server default" and s["max_frames"] == 9 and s["reported_by"] == "client"


def test_preview_writes_into_the_folder_by_default(building, tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    shutil.copytree(building, out)
    monkeypatch.chdir(tmp_path)
    assert preview.main([str(out), "--plain"]) == 0
    assert (out / "preview.png").is_file() and not (tmp_path / "preview.png").exists()
    assert capsys.readouterr().out.strip() == str(out / "preview.png")


def test_preview_errors_are_one_line(building, tmp_path, monkeypatch, capsys):
    assert preview.main([str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert "no such folder" in err and len(err.strip().splitlines()) == 1
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # not installed
    assert preview.main([str(building), "--out", str(tmp_path / "p.png")]) == 2
    err = capsys.readouterr().err
    assert f"needs matplotlib: {extras.install_hint('plot')}" in err and "--plain" in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "p.png").exists()
