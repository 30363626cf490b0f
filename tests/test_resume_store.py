"""Rolling restarts: a draining replica saves its resumable sessions to the snapshot store
(`--snapshot-store file:///...`) and the client resumes on another replica sharing it; outputs
equal an uninterrupted float32 run bit for bit."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from tcp_proxy import TcpProxy

from xstreamvggt_client import CacheRequest, ResumePolicy, RetryPolicy, SessionConfig, XStreamClient

from server_helpers import running_server, tiny_frames

pytestmark = [pytest.mark.timeout(180), pytest.mark.slow]  # real servers on loopback

N = 18
FAST = ResumePolicy(max_attempts=10, backoff=RetryPolicy(initial_backoff_s=0.05, max_backoff_s=0.5))


def frames() -> list[np.ndarray]:
    f = tiny_frames()
    return [np.ascontiguousarray(f[i % len(f)].transpose(1, 2, 0)) for i in range(N)]


def config() -> SessionConfig:
    return SessionConfig(cache=CacheRequest(policy="xstream", max_tokens=64, kv_bits=4, group_size=16),
                         precision="float32", resize="none")


def outputs(results) -> dict[str, np.ndarray]:
    return {name: np.stack([getattr(r, name) for r in results])
            for name in ("depth", "depth_conf", "world_points", "world_points_conf", "extrinsic")}


def test_drained_session_resumes_on_another_replica_bit_identically(model, tmp_path):
    store = f"file://{tmp_path / 'store'}"
    with running_server(model, resume_window_s=30.0, snapshot_store=store) as a, \
            running_server(model, resume_window_s=30.0, snapshot_store=store) as b:
        with XStreamClient(f"127.0.0.1:{b.port}") as client:
            ref = outputs(list(client.stream(frames(), config())))
        proxy = TcpProxy(a.port)
        drainer = None
        try:
            results, sessions = [], []
            with XStreamClient(proxy.target, resume=FAST) as client:
                for r in client.stream(frames(), config(), session_out=sessions):
                    results.append(r)
                    if len(results) == 5:  # roll out: new connections go to B, A drains (SIGTERM)
                        proxy.retarget(b.port)
                        drainer = threading.Thread(target=a.drain, args=(10.0,))
                        drainer.start()
            s = sessions[0]
            assert s.stats.reconnects >= 1
            assert [r.frame_index for r in results] == list(range(N))
            assert [r.sequence_number for r in results] == list(range(N))
            assert s.end is not None and s.end.reason == "client_end" and s.end.frames_processed == N
            got = outputs(results)
            for k, v in ref.items():
                assert np.array_equal(got[k], v), k
            assert a.metrics.snapshot_bytes._value.get() > 0
            assert b.metrics.session_resumes.labels(outcome="restored")._value.get() == 1
            assert not list((tmp_path / "store").glob("*.xsvsession"))  # taken by B
        finally:
            if drainer is not None:
                drainer.join(15)
            proxy.close()


def test_saved_drain_that_no_replica_takes_says_the_reconnects_ran_out(model, tmp_path):
    """A drained session saved to the store, with no replica left to resume it: the SDK's SessionDrained
    says its reconnects ran out (not only the server's "reconnect with its resume token", already tried)."""
    from xstreamvggt_client import SessionDrained

    store = f"file://{tmp_path / 'store'}"
    policy = ResumePolicy(max_attempts=2, backoff=RetryPolicy(initial_backoff_s=0.05, max_backoff_s=0.1))
    with running_server(model, resume_window_s=30.0, snapshot_store=store) as a:
        proxy = TcpProxy(a.port)
        drainer = None
        try:
            results = []
            with XStreamClient(proxy.target, resume=policy) as client:
                with pytest.raises(SessionDrained) as info:
                    for r in client.stream(frames(), config()):
                        results.append(r)
                        if len(results) == 3:
                            drainer = threading.Thread(target=a.drain, args=(10.0,))
                            drainer.start()
                            drainer.join(15)  # gone: every reconnect is refused at the proxy's far side
            msg = str(info.value)
            assert "saved to the snapshot store" in msg and "no server resumed it within 2 reconnect attempts" in msg
            assert [r.sequence_number for r in results] == list(range(len(results))) and len(results) >= 3
            assert list((tmp_path / "store").glob("*.xsvsession"))  # still there for a replica to take
        finally:
            if drainer is not None:
                drainer.join(15)
            proxy.close()


def test_file_store_entries_expire_and_are_taken_once(tmp_path):
    import time

    from xstreamvggt_server.store import open_store

    st = open_store(f"file://{tmp_path}")
    st.put("abc123", b"payload", ttl_s=30)
    assert st.take("abc123") == b"payload"
    assert st.take("abc123") is None  # one replica wins a resume
    st.put("old", b"x", ttl_s=0.01)
    time.sleep(0.05)
    assert st.take("old") is None
    with pytest.raises(ValueError, match="snapshot-store"):
        open_store("ftp://nowhere")


@pytest.fixture()
def redis_url(tmp_path):
    """A private redis-server on a free loopback port (stopped by its PID)."""
    import shutil
    import socket
    import subprocess
    import time

    if shutil.which("redis-server") is None:
        pytest.skip("redis-server not installed (Debian package redis-server)")
    pytest.importorskip("redis")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen(["redis-server", "--bind", "127.0.0.1", "--port", str(port), "--save", "",
                             "--appendonly", "no", "--dir", str(tmp_path)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 20
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                break
            except OSError:
                assert time.monotonic() < deadline and proc.poll() is None, "redis-server did not start"
                time.sleep(0.05)
        yield f"redis://127.0.0.1:{port}/0"
    finally:
        proc.terminate()
        proc.wait(10)


def test_redis_store_entries_expire_and_are_taken_once(redis_url):
    import time

    from xstreamvggt_server.store import open_store

    st = open_store(redis_url)
    st.put("abc123", b"payload" * 1000, ttl_s=30)
    assert st.take("abc123") == b"payload" * 1000
    assert st.take("abc123") is None
    st.put("old", b"x", ttl_s=0.05)
    time.sleep(0.2)
    assert st.take("old") is None
    down = open_store("redis://127.0.0.1:1/0")  # a URL that parses: the server starts, and says Redis is down
    with pytest.raises(Exception, match="(?i)connect"):
        down.ping()
    with pytest.raises(ValueError, match="snapshot-store"):
        open_store("redis://127.0.0.1:notaport/0")


def test_a_redis_that_does_not_answer_costs_resume_not_the_server(model, caplog):
    """Redis down when the server starts and when it drains: the server starts (one warning), serves, a resume
    that must look in the store gets UNAVAILABLE (retry) and a drain ends its session unsaved; each failure is
    an event and a count of xstreamvggt_snapshot_store_errors_total (alerts.yml alerts on it)."""
    import logging

    import grpc

    from xstreamvggt.v1 import reconstruction_pb2 as pb

    from server_helpers import Requests, collect, open_msg, pixels_frame, stub_for

    pytest.importorskip("redis")
    with caplog.at_level(logging.INFO, logger="xstreamvggt.server"):
        with running_server(model, resume_window_s=30.0, snapshot_store="redis://127.0.0.1:1/0") as srv:
            stub, channel = stub_for(srv)
            try:
                with pytest.raises(grpc.RpcError) as refused:
                    next(stub.Stream(iter([pb.ClientMessage(open=pb.SessionOpen(resume_token="0" * 48))])))
                assert refused.value.code() == grpc.StatusCode.UNAVAILABLE
                assert "snapshot store is unreachable" in refused.value.details()
                assert srv.metrics.snapshot_store_errors.labels(operation="restore")._value.get() == 1

                req = Requests()
                call = stub.Stream(req)
                req.put(open_msg(max_frames=6, resumable=True))
                assert next(call).WhichOneof("kind") == "accepted"
                req.put(pixels_frame(tiny_frames()[0], 0))
                assert next(call).WhichOneof("kind") == "result"
                srv.drain(10.0)
                msgs, code = collect(call)
                end = [m.status for m in msgs if m.WhichOneof("kind") == "status"]
                assert code == grpc.StatusCode.UNAVAILABLE and end and not end[-1].resumable
                assert "reconnect to continue" in end[-1].message
                assert srv.metrics.snapshot_store_errors.labels(operation="save")._value.get() == 1
            finally:
                channel.close()
    events = [r.fields for r in caplog.records if getattr(r, "fields", {}).get("event")]
    names = [e["event"] for e in events]
    assert names.count("snapshot_store_unreachable") == 1
    errors = [e for e in events if e["event"] == "snapshot_store_error"]
    assert [e["operation"] for e in errors] == ["restore", "save"] and all(e["store"] == "redis" for e in errors)
    assert names.index("drain_end") < names.index("server_stop")  # the drain ends, then the server stops


def test_drained_session_resumes_through_redis(model, redis_url):
    with running_server(model, resume_window_s=30.0, snapshot_store=redis_url) as a, \
            running_server(model, resume_window_s=30.0, snapshot_store=redis_url) as b:
        with XStreamClient(f"127.0.0.1:{b.port}") as client:
            ref = outputs(list(client.stream(frames(), config())))
        proxy = TcpProxy(a.port)
        drainer = None
        try:
            results = []
            with XStreamClient(proxy.target, resume=FAST) as client:
                for r in client.stream(frames(), config()):
                    results.append(r)
                    if len(results) == 4:
                        proxy.retarget(b.port)
                        drainer = threading.Thread(target=a.drain, args=(10.0,))
                        drainer.start()
            assert [r.frame_index for r in results] == list(range(N))
            got = outputs(results)
            for k, v in ref.items():
                assert np.array_equal(got[k], v), k
            assert b.metrics.session_resumes.labels(outcome="restored")._value.get() == 1
        finally:
            if drainer is not None:
                drainer.join(15)
            proxy.close()
