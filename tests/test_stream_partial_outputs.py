"""`xstreamvggt stream` writes what it received on any error (issue 12, item 8): a server process
killed mid-stream, a source that fails mid-stream. The results already received are written
(results.npz, summary.json with an `error`) and the CLI exits non-zero with one line, no traceback.
(A session error and a drain: tests/test_server_drain.py.)"""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import numpy as np
import pytest

from xstreamvggt.cli import main as cli
from xstreamvggt_server.launcher import ServerProcess

from conftest import REPO, TINY

pytestmark = pytest.mark.timeout(180)

FRAMES = 400  # at --fps 40: 10 s of stream, far more than what runs before the kill


@pytest.mark.slow  # a real `xstreamvggt serve` process
def test_stream_writes_what_it_received_when_the_server_is_killed(tmp_path, capsys):
    rng = np.random.default_rng(0)
    source = tmp_path / "frames.npz"
    np.savez(source, images=rng.random((FRAMES, 3, 28, 28), dtype=np.float32))
    out = tmp_path / "out"
    with ServerProcess.start(["--model-config", str(TINY / "config.json"), "--weights",
                              str(TINY / "weights.safetensors"), "--metrics-port", "off", "--device", "cpu",
                              "--capacity-bytes", str(4 << 30), "--torch-threads", "1"],
                             timeout_s=120, cwd=REPO) as server:
        result: dict[str, int] = {}

        def run() -> None:
            result["rc"] = cli(["stream", str(source), "--server", server.address, "--out", str(out),
                                "--fps", "40", "--resize", "none", "--no-progress", "--retries", "1"])

        client = threading.Thread(target=run)
        client.start()
        server.wait_for_event("session_start", timeout_s=60)
        time.sleep(2.0)  # some results reach the client
        os.kill(server.pid, signal.SIGKILL)  # no drain, no final status: the connection just breaks
        client.join(60)
        assert not client.is_alive()
    err = capsys.readouterr().err
    assert result["rc"] != 0
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert "UNAVAILABLE" in err and "partial outputs" in err
    summary = json.loads((out / "summary.json").read_text())
    assert 1 <= summary["frames"] < FRAMES and "UNAVAILABLE" in summary["error"]
    with np.load(out / "results.npz") as z:
        assert len(z["depth"]) == summary["frames"]


@pytest.mark.slow
def test_stream_writes_what_it_received_when_the_source_fails(tmp_path, capsys):
    """A folder whose last image has another size: the source fails after 30 frames, the session is
    cancelled, and the results that came back before are written."""
    from PIL import Image

    from server_helpers import running_server

    rng = np.random.default_rng(1)
    folder = tmp_path / "frames"
    folder.mkdir()
    good = 30
    for i in range(good):
        Image.fromarray(rng.integers(0, 256, (28, 28, 3), dtype=np.uint8)).save(folder / f"{i:03d}.png")
    Image.fromarray(np.zeros((42, 42, 3), np.uint8)).save(folder / f"{good:03d}.png")
    out = tmp_path / "out"
    with running_server() as srv:
        rc = cli(["stream", str(folder), "--server", f"127.0.0.1:{srv.port}", "--out", str(out), "--fps", "20",
                  "--resize", "none", "--cache", "xstream", "--no-progress", "--retries", "1"])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert "42x42" in err and "partial outputs" in err
    summary = json.loads((out / "summary.json").read_text())
    assert 1 <= summary["frames"] <= good and "42x42" in summary["error"]
    with np.load(out / "results.npz") as z:
        assert len(z["depth"]) == summary["frames"]
