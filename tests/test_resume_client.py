"""The SDK reconnects by itself: a stream cut mid-way (a loopback TCP proxy the test resets) is
resumed with the token, unanswered frames are resent, duplicates skipped, and the outputs equal an
uninterrupted float32 run bit for bit."""

from __future__ import annotations

import asyncio
import re

import numpy as np
import pytest
from tcp_proxy import TcpProxy

from xstreamvggt_client import CacheRequest, ResumePolicy, RetryPolicy, SessionConfig, XStreamClient
from xstreamvggt_client.aio_client import AsyncXStreamClient

from server_helpers import running_server, tiny_frames

pytestmark = [pytest.mark.timeout(180), pytest.mark.slow]  # real servers on loopback

N = 18  # the six reference frames, three times
FAST = ResumePolicy(max_attempts=8, backoff=RetryPolicy(initial_backoff_s=0.05, max_backoff_s=0.5))


@pytest.fixture(scope="module")
def server(model):
    with running_server(model, resume_window_s=20.0) as s:
        yield s


def frames() -> list[np.ndarray]:
    f = tiny_frames()
    return [np.ascontiguousarray(f[i % len(f)].transpose(1, 2, 0)) for i in range(N)]  # [H, W, 3] float32


def config() -> SessionConfig:
    return SessionConfig(cache=CacheRequest(policy="full", kv_bits=16, max_frames=N), precision="float32",
                         resize="none")


def outputs(results) -> dict[str, np.ndarray]:
    return {name: np.stack([getattr(r, name) for r in results])
            for name in ("depth", "depth_conf", "world_points", "world_points_conf", "extrinsic", "intrinsic")}


@pytest.fixture(scope="module")
def uninterrupted(server):
    with XStreamClient(f"127.0.0.1:{server.port}") as client:
        results = list(client.stream(frames(), config()))
    assert [r.frame_index for r in results] == list(range(N))
    return outputs(results)


def assert_bit_identical(got, ref) -> None:
    for name, a in ref.items():
        assert np.array_equal(got[name], a), name


@pytest.mark.parametrize("cut_after", [(3,), (2, 9, 14)])
def test_sync_sdk_resumes_after_cuts_bit_identically(server, uninterrupted, cut_after, caplog):
    import logging

    proxy = TcpProxy(server.port)
    try:
        sessions: list = []
        results = []
        with caplog.at_level(logging.WARNING, logger="xstreamvggt_client"), \
                XStreamClient(proxy.target, resume=FAST) as client:
            for r in client.stream(frames(), config(), session_out=sessions):
                results.append(r)
                if len(results) in cut_after:
                    proxy.cut()
        s = sessions[0]
        assert s.stats.reconnects >= len(cut_after)  # every cut was resumed, none started over
        # each wait before a reconnect is a warning naming the session (a reconnecting session is not silent)
        waits = [r.getMessage() for r in caplog.records if "reconnecting in" in r.getMessage()]
        assert len(waits) >= len(cut_after), waits
        assert all(w.startswith(f"session {s.info.session_id}: ") and "(attempt 1 of" in waits[0] for w in waits)
        assert proxy.accepted >= 1 + len(cut_after)
        assert [r.frame_index for r in results] == list(range(N))
        assert [r.sequence_number for r in results] == list(range(N))
        assert s.end is not None and s.end.reason == "client_end" and s.end.frames_processed == N
        assert_bit_identical(outputs(results), uninterrupted)
    finally:
        proxy.close()


def test_no_resume_policy_fails_on_a_cut(server):
    from xstreamvggt_client import NO_RESUME, XStreamError

    proxy = TcpProxy(server.port)
    try:
        with XStreamClient(proxy.target, resume=NO_RESUME) as client:
            with pytest.raises(XStreamError):
                for i, _ in enumerate(client.stream(frames(), config())):
                    if i == 2:
                        proxy.cut()
    finally:
        proxy.close()


def test_asyncio_sdk_resumes_after_a_cut_bit_identically(server, uninterrupted, caplog):
    import logging

    proxy = TcpProxy(server.port)

    async def run():
        results, sessions = [], []
        async with AsyncXStreamClient(proxy.target, resume=FAST) as client:
            async for r in client.stream(frames(), config(), session_out=sessions):
                results.append(r)
                if len(results) in (3, 10):
                    proxy.cut()
        return results, sessions[0]

    try:
        with caplog.at_level(logging.WARNING, logger="xstreamvggt_client"):
            results, s = asyncio.run(run())
        assert s.stats.reconnects >= 2
        # the warnings name the status, as the blocking client's do (an AioRpcError is no grpc.Call)
        waits = [r.getMessage() for r in caplog.records if "reconnecting in" in r.getMessage()]
        assert waits and all("the stream broke" not in w and re.search(r": (UNAVAILABLE|INTERNAL|UNKNOWN): ", w)
                             for w in waits), waits
        assert [r.frame_index for r in results] == list(range(N))
        assert_bit_identical(outputs(results), uninterrupted)
    finally:
        proxy.close()


def test_stream_cli_resumes_after_a_cut_bit_identically(server, tmp_path):
    import json
    import threading
    import time

    from xstreamvggt.cli import main as cli

    from server_helpers import TINY

    args = ["stream", str(TINY / "inputs.npz"), "--out", "", "--cache", "full", "--kv-bits", "16",
            "--precision", "float32", "--no-progress"]

    def run(target: str, out) -> int:
        a = list(args)
        a[a.index("--out") + 1] = str(out)
        return cli([*a, "--server", target])

    assert run(f"127.0.0.1:{server.port}", tmp_path / "ref") == 0
    proxy = TcpProxy(server.port)
    stop = threading.Event()

    def cutter() -> None:  # once about two results went down the link
        while not stop.is_set() and proxy.bytes_down < 300_000:
            time.sleep(0.001)
        proxy.cut()

    t = threading.Thread(target=cutter, daemon=True)
    t.start()
    try:
        assert run(proxy.target, tmp_path / "cut") == 0
    finally:
        stop.set()
        t.join(5)
        proxy.close()
    summary = json.loads((tmp_path / "cut" / "summary.json").read_text())
    assert summary["reconnects"]["count"] >= 1
    ref, got = np.load(tmp_path / "ref" / "results.npz"), np.load(tmp_path / "cut" / "results.npz")
    for k in ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc", "cache_len_global"):
        assert np.array_equal(ref[k], got[k]), k
