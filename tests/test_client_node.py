"""A client not written in Python: Node.js (@grpc/grpc-js + @grpc/proto-loader, loading only the
.proto file) streams frames to `xstreamvggt serve` and gets the same results as the Python SDK."""

from __future__ import annotations

import json
import shutil
import subprocess

import numpy as np
import pytest
from test_client_e2e import start_server

from conftest import REPO

pytestmark = pytest.mark.deploy("node", "npm")

NODE_DIR = REPO / "tests" / "node"
PROTO = REPO / "proto" / "xstreamvggt" / "v1" / "reconstruction.proto"
FRAMES, H, W = 3, 70, 98


@pytest.fixture(scope="module")
def node_client(tmp_path_factory):
    node, npm = shutil.which("node"), shutil.which("npm")
    if not node or not npm:
        pytest.skip("node/npm not installed (Debian packages nodejs, npm)")
    work = tmp_path_factory.mktemp("node")
    for name in ("package.json", "package-lock.json", "stream_client.js"):
        shutil.copy(NODE_DIR / name, work / name)
    proc = subprocess.run([npm, "ci", "--no-audit", "--no-fund", "--loglevel=error"], cwd=work,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"npm ci failed:\n{proc.stdout}\n{proc.stderr}"
    return node, work


@pytest.fixture(scope="module")
def server():
    with start_server() as server:
        yield server.address


def _frame(i: int) -> np.ndarray:
    y, x, c = np.meshgrid(np.arange(H), np.arange(W), np.arange(3), indexing="ij")
    return ((7 * x + 3 * y + 50 * c + 11 * i) % 256).astype(np.uint8)


def test_node_client_streams_frames_and_matches_python(node_client, server):
    from xstreamvggt_client import CacheRequest, SessionConfig, XStreamClient

    node, work = node_client
    proc = subprocess.run([node, str(work / "stream_client.js"), server, str(PROTO), str(FRAMES), str(H), str(W)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    report = json.loads(proc.stdout)
    assert report["error"] is None
    acc = report["accepted"]
    assert (acc["input_height"], acc["input_width"]) == (H, W) and acc["granted_budget_bytes"] > 0
    results = report["results"]
    assert [r["sequence_number"] for r in results] == list(range(FRAMES))
    assert [r["frame_index"] for r in results] == list(range(FRAMES))
    assert all(r["depth_shape"] == [H, W] and r["world_points_shape"] == [H, W, 3] for r in results)
    assert report["status"] == {"reason": "END_REASON_CLIENT_END", "code": 0, "frames_processed": FRAMES}

    # The same frames through the Python SDK give the same numbers (float32 on the wire, both sides).
    cfg = SessionConfig(frame_size=(H, W), resize="none", precision="float32",
                        cache=CacheRequest(policy="full", max_frames=FRAMES, kv_bits=16))
    with XStreamClient(server) as client:
        py = list(client.stream([_frame(i) for i in range(FRAMES)], cfg))
    for n, p in zip(results, py):
        np.testing.assert_array_equal(np.float32(n["depth_first"]), p.depth.reshape(-1)[:8])
        assert n["depth_sum"] == pytest.approx(float(p.depth.astype(np.float64).sum()), rel=1e-12)
        np.testing.assert_array_equal(np.float32(n["extrinsic"]).reshape(3, 4), p.extrinsic)
        np.testing.assert_array_equal(np.float32(n["intrinsic"]).reshape(3, 3), p.intrinsic)
        assert n["cache_len_global"] == p.cache_len_global
