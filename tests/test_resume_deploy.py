"""A rolling restart behind the real nginx from deploy/proxy: two replicas (subprocesses of
`xstreamvggt serve`, tiny reference model) share a file snapshot store; SIGTERM on the replica
holding a stream saves the session, the SDK resumes it through nginx on the other replica, and
the outputs equal an uninterrupted float32 run bit for bit."""

from __future__ import annotations

import importlib.util
import shutil
import signal
import sys
from concurrent import futures
from pathlib import Path

import grpc
import numpy as np
import pytest

from xstreamvggt.v1 import reconstruction_pb2 as pb, reconstruction_pb2_grpc as pb_grpc
from xstreamvggt_client import CacheRequest, ResumePolicy, RetryPolicy, SessionConfig, XStreamClient

from server_helpers import TINY, tiny_frames

pytestmark = [pytest.mark.deploy, pytest.mark.slow, pytest.mark.timeout(240)]

REPO = Path(__file__).resolve().parents[1]
N = 24


def _load(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


scaleout = _load(REPO / "deploy" / "local" / "scaleout.py", "xsv_scaleout_resume")


def sessions_active(addr: str) -> int:
    with grpc.insecure_channel(addr) as ch:
        return pb_grpc.ReconstructionStub(ch).GetServerInfo(pb.GetServerInfoRequest(), timeout=10).sessions_active


def frames() -> list[np.ndarray]:
    f = tiny_frames()
    return [np.ascontiguousarray(f[i % len(f)].transpose(1, 2, 0)) for i in range(N)]


def config() -> SessionConfig:
    return SessionConfig(cache=CacheRequest(policy="xstream", max_tokens=64, kv_bits=4, group_size=16),
                         precision="float32", resize="none")


def outputs(results) -> dict[str, np.ndarray]:
    return {k: np.stack([getattr(r, k) for r in results]) for k in ("depth", "world_points", "extrinsic")}


def test_sigterm_during_a_stream_resumes_on_the_other_replica_through_nginx(tmp_path):
    if shutil.which("nginx") is None:
        pytest.skip("nginx not installed (Debian package nginx)")
    args = ["--model-config", str(TINY / "config.json"), "--weights", str(TINY / "weights.safetensors"),
            "--idle-timeout", "120", "--drain-grace", "20", "--retry-after", "0.05", "--resume-window", "60",
            "--snapshot-store", f"file://{tmp_path / 'store'}", "--log-level", "INFO"]
    with futures.ThreadPoolExecutor(2) as pool:
        fa, fb = (pool.submit(scaleout.start_replica, n, tmp_path, args) for n in ("A", "B"))
        replicas = [fa.result(), fb.result()]
    proxy = None
    try:
        with XStreamClient(replicas[1].addr) as client:
            ref = outputs(list(client.stream(frames(), config())))
        proxy, port = scaleout.start_proxy("nginx", tmp_path, [r.addr for r in replicas])
        policy = ResumePolicy(max_attempts=10, backoff=RetryPolicy(initial_backoff_s=0.1, max_backoff_s=1.0))
        results, sessions, stopped = [], [], None
        with XStreamClient(f"127.0.0.1:{port}", resume=policy) as client:
            for r in client.stream(frames(), config(), session_out=sessions):
                results.append(r)
                if len(results) == 6:  # roll out the replica that holds the stream
                    stopped = next(x for x in replicas if sessions_active(x.addr) == 1)
                    stopped.proc.send_signal(signal.SIGTERM)
        assert stopped is not None and stopped.proc.wait(30) == 0, stopped.log.read_text()[-3000:]
        s = sessions[0]
        assert s.stats.reconnects >= 1
        assert [r.frame_index for r in results] == list(range(N))
        assert s.end is not None and s.end.reason == "client_end" and s.end.frames_processed == N
        got = outputs(results)
        for k, v in ref.items():
            assert np.array_equal(got[k], v), k
        assert "session_saved" in stopped.log.read_text()
        other = next(x for x in replicas if x is not stopped)
        assert "session_restored" in other.log.read_text()
    finally:
        if proxy is not None:
            proxy.stop(signal.SIGTERM)
        for r in replicas:
            r.stop(signal.SIGKILL)
