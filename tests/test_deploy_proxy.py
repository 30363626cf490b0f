"""Scale-out behind a real L7 gRPC proxy (nginx `grpc_pass`, HAProxy h2), all on loopback.

Two replicas of the real server (tiny random model; A holds 1 session, B 3) behind the proxy
rendered from deploy/proxy/: sessions stream through the proxy; once A is full, new sessions
land on B (round robin plus the client retrying RESOURCE_EXHAUSTED); when both are full the
refusal, with its RetryInfo, reaches the client through the proxy; SIGTERM on A ends only A's
session (drain status) while B's sessions keep streaming; then new sessions still get in.
"""

from __future__ import annotations

import importlib.util
import queue
import re
import shutil
import signal
import subprocess
import sys
import time
from concurrent import futures
from pathlib import Path

import grpc
import numpy as np
import pytest

from xstreamvggt.v1 import reconstruction_pb2 as pb, reconstruction_pb2_grpc as pb_grpc

# the client library's reading of a call's status: behind HAProxy 2.6 the server's code of a
# stream it ended first survives only in the google.rpc.Status trailer and the in-band status
from xstreamvggt_client.errors import effective_status, retry_after_seconds
from xstreamvggt_client.wire import SessionEnd

pytestmark = pytest.mark.deploy  # deployment artifacts and tools (each test skips without its tool)

REPO = Path(__file__).resolve().parents[1]
PROXY = REPO / "deploy" / "proxy"
FRAME_HW = (28, 28)  # tiny model, two patches a side: fast on a shared CPU
SERVER_ARGS = ["--random-model", "tiny", "--idle-timeout", "120", "--drain-grace", "5", "--retry-after", "0.05",
               "--max-batch-size", "4", "--log-level", "INFO"]


def _load(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


render = _load(PROXY / "render.py", "xsv_proxy_render")
scaleout = _load(REPO / "deploy" / "local" / "scaleout.py", "xsv_scaleout")


# --- config rendering and syntax (no server needed) -----------------------------------------

def test_render_fills_every_placeholder_and_checks_addresses(tmp_path):
    for kind in ("nginx", "haproxy"):
        text = render.render(kind, "127.0.0.1:8080", ["127.0.0.1:5001", "127.0.0.1:5002"], 1800, str(tmp_path))
        assert "{{" not in text and "}}" not in text
        assert "127.0.0.1:5001" in text and "127.0.0.1:5002" in text and "1800s" in text
    with pytest.raises(ValueError, match="HOST:PORT"):
        render.render("nginx", "127.0.0.1", ["127.0.0.1:5001"])
    with pytest.raises(ValueError, match="at least one"):
        render.render("haproxy", "127.0.0.1:8080", [])
    with pytest.raises(ValueError, match="unknown proxy"):
        render.render("envoy", "127.0.0.1:8080", ["127.0.0.1:5001"])


def test_rendered_configs_suit_long_streams(tmp_path):
    nginx = render.render("nginx", "0.0.0.0:8080", ["10.0.0.1:50051"], runtime_dir=str(tmp_path))
    for directive in ("grpc_pass grpc://xstreamvggt;", "client_max_body_size 0;", "grpc_read_timeout 3600s;",
                      "grpc_send_timeout 3600s;", "client_body_timeout 3600s;", "listen 0.0.0.0:8080 http2;"):
        assert directive in nginx, directive
    haproxy = render.render("haproxy", "0.0.0.0:8080", ["10.0.0.1:50051"])
    for directive in ("bind 0.0.0.0:8080 proto h2", "timeout client 3600s", "timeout server 3600s",
                      "proto h2 check", "balance roundrobin", "server replica1 10.0.0.1:50051"):
        assert directive in haproxy, directive


@pytest.mark.parametrize("kind", ["nginx", "haproxy"])
def test_proxy_accepts_the_rendered_config(kind, tmp_path):
    if shutil.which(kind) is None:
        pytest.skip(f"{kind} not installed (Debian package {kind}, installed by .ci/run)")
    text = render.render(kind, "127.0.0.1:18080", ["127.0.0.1:15001", "127.0.0.1:15002"], runtime_dir=str(tmp_path))
    conf = tmp_path / ("nginx.conf" if kind == "nginx" else "haproxy.cfg")
    conf.write_text(text)
    cmd = (["nginx", "-t", "-c", str(conf), "-p", str(tmp_path), "-e", str(tmp_path / "error.log")]
           if kind == "nginx" else ["haproxy", "-c", "-f", str(conf)])
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def _render_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(PROXY / "render.py"), *args], capture_output=True, text=True, timeout=30)


def _nginx_paths(text: str) -> dict[str, str]:
    """The pid file, log and temp paths a rendered nginx.conf names."""
    out = {}
    for directive in ("pid", "error_log", "access_log", "client_body_temp_path", "proxy_temp_path"):
        m = re.search(rf"^\s*{directive}\s+(\S+?);?(\s|$)", text, re.M)
        assert m, directive
        out[directive] = m.group(1)
    return out


def test_render_cli_defaults_to_debians_nginx_layout(tmp_path):
    """`render.py nginx -o /etc/nginx/nginx.conf`, as docs/deploy.md says, must suit Debian's nginx
    service: its unit waits for PIDFile=/run/nginx.pid, logs go to /var/log/nginx."""
    out = tmp_path / "nginx.conf"
    proc = _render_cli("nginx", "--listen", "0.0.0.0:8080", "--backend", "10.0.0.1:50051", "-o", str(out))
    assert proc.returncode == 0 and proc.stdout == "", proc.stderr
    paths = _nginx_paths(out.read_text())
    assert paths == {"pid": "/run/nginx.pid", "error_log": "/var/log/nginx/error.log",
                     "access_log": "/var/log/nginx/access.log", "client_body_temp_path": "/var/lib/nginx/client_body",
                     "proxy_temp_path": "/var/lib/nginx/proxy"}, paths
    unit = Path("/lib/systemd/system/nginx.service")
    if unit.exists():  # the installed package's unit agrees
        assert f"PIDFile={paths['pid']}" in unit.read_text().splitlines()
    if shutil.which("nginx"):  # and so do the installed nginx's compiled-in paths
        built = dict(re.findall(r"--([a-z-]+-path)=(\S+)", subprocess.run(
            ["nginx", "-V"], capture_output=True, text=True, timeout=30).stderr))
        if "pid-path" in built:
            assert built["pid-path"] == paths["pid"]
            assert str(Path(built["http-log-path"]).parent) == str(Path(paths["access_log"]).parent)
            assert str(Path(built["http-client-body-temp-path"]).parent) == \
                str(Path(paths["client_body_temp_path"]).parent)


@pytest.mark.deploy("nginx")
def test_render_cli_runtime_dir_and_pid_file_pass_nginx_t(tmp_path):
    """--runtime-dir puts pid file, logs and temp files under one folder (a private nginx, as
    scaleout.py runs it); --pid-file alone moves the pid file; nginx accepts both configs."""
    run = tmp_path / "run"
    run.mkdir()
    listen = ["nginx", "--listen", "127.0.0.1:18080", "--backend", "127.0.0.1:15001"]
    assert _render_cli(*listen, "--runtime-dir", str(run), "-o", str(run / "a.conf")).returncode == 0
    paths = _nginx_paths((run / "a.conf").read_text())
    assert paths["pid"] == f"{run}/nginx.pid" and paths["error_log"] == f"{run}/error.log", paths
    assert all(p.startswith(f"{run}/") for p in paths.values()), paths
    pid_file = tmp_path / "elsewhere" / "x.pid"
    pid_file.parent.mkdir()  # nginx -t opens the pid file's folder too
    assert _render_cli(*listen, "--runtime-dir", str(run), "--pid-file", str(pid_file),
                       "-o", str(run / "b.conf")).returncode == 0
    assert _nginx_paths((run / "b.conf").read_text())["pid"] == str(pid_file)
    for conf in ("a.conf", "b.conf"):
        proc = subprocess.run(["nginx", "-t", "-c", str(run / conf), "-p", str(run), "-e", str(run / "error.log")],
                              capture_output=True, text=True, timeout=30)
        assert proc.returncode == 0, proc.stdout + proc.stderr


@pytest.mark.parametrize("where", ["/nonexistent/dir/x.conf", "DIR"])
def test_render_cli_unwritable_output_is_one_line(where, tmp_path):
    target = str(tmp_path) if where == "DIR" else where
    proc = _render_cli("haproxy", "--listen", "0.0.0.0:8080", "--backend", "10.0.0.1:50051", "-o", target)
    assert proc.returncode == 2 and proc.stdout == "", proc
    assert len(proc.stderr.splitlines()) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.startswith(f"render.py: error: cannot write {target}: "), proc.stderr


# --- live: two replicas behind the proxy ------------------------------------------------------

class LiveSession:
    """One `Stream` call fed from a queue: the open, then frames one at a time on demand."""

    def __init__(self, channel: grpc.Channel, label: str, hw: tuple[int, int] = FRAME_HW,
                 outputs: tuple[int, ...] = (pb.OUTPUT_CAMERA,)) -> None:
        h, w = self.hw = hw
        self._requests: queue.Queue = queue.Queue()
        self._requests.put(pb.ClientMessage(open=pb.SessionOpen(
            frame_width=w, frame_height=h, resize_mode=pb.RESIZE_MODE_NONE, outputs=list(outputs),
            client_label=label)))
        self.call = pb_grpc.ReconstructionStub(channel).Stream(iter(self._requests.get, None), timeout=120)
        self._replies = iter(self.call)
        first = next(self._replies)  # a refusal raises grpc.RpcError here
        assert first.WhichOneof("kind") == "accepted", first
        self.session_id = first.accepted.session_id
        self.seq = 0

    def step(self) -> pb.ServerMessage:
        """Send one frame; return the next server message (a result, or the final status)."""
        self.seq += 1
        rgb = np.random.default_rng(self.seq).integers(0, 256, (*self.hw, 3), dtype=np.uint8)
        self._requests.put(pb.ClientMessage(frame=pb.Frame(
            sequence_number=self.seq, raw=pb.RawImage(data=rgb.tobytes(), width=self.hw[1], height=self.hw[0]))))
        return next(self._replies)

    def next_message(self) -> pb.ServerMessage:
        return next(self._replies)

    def close(self) -> pb.SessionStatus | None:
        """Send SessionClose and half-close; return the final in-band SessionStatus.

        Behind HAProxy 2.6 the call itself may then end CANCELLED even though the session ended
        cleanly (see docs/deploy.md); the client library's `effective_status` reads the server's
        real code from the in-band status, as the SDK does.
        """
        self._requests.put(pb.ClientMessage(close=pb.SessionClose()))
        self._requests.put(None)
        status = None
        try:
            for m in self._replies:
                if m.WhichOneof("kind") == "status":
                    status = m.status
        except grpc.RpcError as e:
            end = SessionEnd.from_proto(status) if status is not None else None
            if effective_status(e, end)[0] != grpc.StatusCode.OK:
                raise
        return status


def open_with_retry(channel, label: str, attempts: int = 6) -> tuple[LiveSession, int]:
    """The client side of scale-out: retry RESOURCE_EXHAUSTED / UNAVAILABLE (bounded), honouring
    the server's RetryInfo hint. Returns (session, refusals seen)."""
    refusals = 0
    for attempt in range(attempts):
        try:
            return LiveSession(channel, label), refusals
        except grpc.RpcError as e:
            if effective_status(e)[0] not in (grpc.StatusCode.RESOURCE_EXHAUSTED, grpc.StatusCode.UNAVAILABLE):
                raise
            refusals += 1
            if attempt + 1 == attempts:
                raise
            time.sleep(min(retry_after_seconds(e) or 0.1, 0.2))
    raise AssertionError("unreachable")


def sessions_active(addr: str) -> int:
    with grpc.insecure_channel(addr) as ch:
        return pb_grpc.ReconstructionStub(ch).GetServerInfo(pb.GetServerInfoRequest(), timeout=10).sessions_active


def rejections(replica) -> float:
    import urllib.request

    from prometheus_client.parser import text_string_to_metric_families

    text = urllib.request.urlopen(replica.metrics_url, timeout=10).read().decode()
    return sum(s.value for fam in text_string_to_metric_families(text) for s in fam.samples
               if s.name == "xstreamvggt_admission_rejections_total")


# The call status a client sees for a server status: nginx passes it unchanged; HAProxy 2.6
# turns it into CANCELLED when the server ends the stream first (the in-band SessionStatus and
# the google.rpc.Status trailer still carry it).
TRANSPORT_CODES = {
    "nginx": lambda code: (code,),
    "haproxy": lambda code: (code, grpc.StatusCode.CANCELLED),
}


@pytest.fixture()
def replicas(tmp_path):
    """Replica A (room for 1 session) and B (room for 3), started in parallel."""
    with futures.ThreadPoolExecutor(2) as pool:
        fa = pool.submit(scaleout.start_replica, "A", tmp_path, [*SERVER_ARGS, "--max-sessions", "1"])
        fb = pool.submit(scaleout.start_replica, "B", tmp_path, [*SERVER_ARGS, "--max-sessions", "3"])
        started = []
        try:
            started = [fa.result(), fb.result()]
        finally:
            if len(started) < 2:
                for f in (fa, fb):
                    if f.exception() is None:
                        f.result().stop(signal.SIGKILL)
    yield started
    for r in started:
        r.stop(signal.SIGKILL)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", ["nginx", "haproxy"])
def test_sessions_scale_out_through_the_proxy(kind, replicas, tmp_path):
    if shutil.which(kind) is None:
        pytest.skip(f"{kind} not installed (Debian package {kind}, installed by .ci/run)")
    a, b = replicas
    proxy, port = scaleout.start_proxy(kind, tmp_path, [a.addr, b.addr])
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    sessions: list[LiveSession] = []
    try:
        # 1. Four sessions through the proxy: A takes one, then refuses; retries land on B.
        on_a, refusals = [], 0
        for i in range(4):
            before = sessions_active(a.addr)
            s, r = open_with_retry(channel, f"cam{i}")
            refusals += r
            sessions.append(s)
            on_a.append(sessions_active(a.addr) > before)
            reply = s.step()
            assert reply.WhichOneof("kind") == "result" and reply.result.sequence_number == 1, reply
        assert sessions_active(a.addr) == 1 and sessions_active(b.addr) == 3
        assert on_a.count(True) == 1
        assert refusals >= 1 and rejections(a) >= 1, "round robin tried full A; the retry found B"
        assert rejections(b) == 0

        # 2. Both full: the refusal and its RetryInfo detail come through the proxy intact.
        with pytest.raises(grpc.RpcError) as full:
            open_with_retry(channel, "one-too-many", attempts=3)
        code, message = effective_status(full.value)
        assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and message, full.value
        assert full.value.code() in TRANSPORT_CODES[kind](grpc.StatusCode.RESOURCE_EXHAUSTED)
        assert retry_after_seconds(full.value) == pytest.approx(0.05)

        # 3. Stop replica A: only its session ends, with the drain status; B's keep streaming.
        a_session = sessions[on_a.index(True)]
        b_sessions = [s for s, here in zip(sessions, on_a) if not here]
        a.proc.send_signal(signal.SIGTERM)
        status = a_session.next_message()
        assert status.WhichOneof("kind") == "status", status
        assert status.status.reason == pb.END_REASON_DRAIN
        assert status.status.code == grpc.StatusCode.UNAVAILABLE.value[0]
        assert "shutting down" in status.status.message, status.status.message
        with pytest.raises(grpc.RpcError) as ended:  # then the call ends with the same status
            a_session.next_message()
        assert ended.value.code() in TRANSPORT_CODES[kind](grpc.StatusCode.UNAVAILABLE)
        if ended.value.code() == grpc.StatusCode.UNAVAILABLE:
            assert ended.value.details() == status.status.message
        assert a.proc.wait(30) == 0, a.log.read_text()[-3000:]  # drained and exited cleanly within its grace
        for s in b_sessions:
            reply = s.step()
            assert reply.WhichOneof("kind") == "result", reply
            assert reply.result.sequence_number == 2 and reply.result.frame_index == 1
        assert sessions_active(b.addr) == 3

        # 4. With A gone, a new session still gets in, without a client retry: the proxy skips
        # the dead replica itself. And a long one passes: 518x392 raw frames, 1.8 MB of request body in all (nginx's default
        # body limit is 1 MB) and a 0.8 MB depth map back per frame.
        closed = b_sessions[0].close()
        assert closed.reason == pb.END_REASON_CLIENT_END and closed.frames_processed == 2, closed
        s, _ = LiveSession(channel, "after-drain", hw=(392, 518), outputs=(pb.OUTPUT_DEPTH,)), 0
        for seq in (1, 2, 3):
            reply = s.step()
            assert reply.WhichOneof("kind") == "result" and reply.result.sequence_number == seq, reply
            assert list(reply.result.depth.shape) == [392, 518]
        sessions = b_sessions[1:] + [s]
        assert sessions_active(b.addr) == 3
    finally:
        for s in sessions:
            try:
                s.call.cancel()
            except Exception:
                pass
        channel.close()
        proxy.stop()
        for p in (a, b, proxy):  # shown by pytest only when the test fails
            print(f"--- {p.name} log ---\n{p.log.read_text(errors='replace')[-4000:]}")


@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", ["nginx", "haproxy"])
def test_client_sdk_retries_onto_the_replica_with_room(kind, replicas, tmp_path):
    """The project's client (xstreamvggt_client, bounded retry on RESOURCE_EXHAUSTED with the
    RetryInfo hint) behind the proxy: with A full, its sessions land on B and stream every frame.
    Behind HAProxy 2.6 the refusals and the clean ends reach the client as CANCELLED; the SDK
    reads the server's code from the status trailer and the in-band status."""
    if shutil.which(kind) is None:
        pytest.skip(f"{kind} not installed (Debian package {kind}, installed by .ci/run)")
    client_sdk = pytest.importorskip("xstreamvggt_client", reason="the client SDK is not installed")
    a, b = replicas
    proxy, port = scaleout.start_proxy(kind, tmp_path, [a.addr, b.addr])
    direct = grpc.insecure_channel(a.addr)
    try:
        holder = LiveSession(direct, "fills-A")  # A (max 1 session) is now full
        policy = client_sdk.RetryPolicy(max_attempts=6, initial_backoff_s=0.05, max_backoff_s=0.2)
        frames = [np.full((*FRAME_HW, 3), 40 * i, np.uint8) for i in range(3)]
        config = client_sdk.SessionConfig(resize="none", outputs=("camera",), label="sdk")
        refusals = 0
        with client_sdk.XStreamClient(f"127.0.0.1:{port}", retry=policy) as client:
            for _ in range(2):  # round robin sends at least one of these opens to A first
                out: list = []
                results = list(client.stream(frames, config, session_out=out))
                assert [r.sequence_number for r in results] == [0, 1, 2]
                assert out[0].end.reason == "client_end"
                refusals += out[0].stats.open.refusals
        assert refusals >= 1 and rejections(a) >= 1
        assert sessions_active(a.addr) == 1, "only the session that filled A is on A"
        assert holder.step().WhichOneof("kind") == "result"
    finally:
        direct.close()
        proxy.stop()


@pytest.fixture(scope="module")
def lone_replica(tmp_path_factory):
    replica = scaleout.start_replica("R", tmp_path_factory.mktemp("lone"), [*SERVER_ARGS, "--max-sessions", "2"])
    yield replica
    replica.stop(signal.SIGKILL)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", ["nginx", "haproxy"])
def test_stream_timeout_is_idle_time_not_session_length(kind, lone_replica, tmp_path):
    """With a 2 s stream timeout, a session sending a frame every 0.3 s lives well past 2 s (the
    proxy's limits count silence, not duration: long sessions are fine); after 3.5 s of silence
    the proxy closes the stream."""
    if shutil.which(kind) is None:
        pytest.skip(f"{kind} not installed (Debian package {kind}, installed by .ci/run)")
    proxy, port = scaleout.start_proxy(kind, tmp_path, [lone_replica.addr], stream_timeout_s=2)
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    try:
        s = LiveSession(channel, "steady")
        start = time.monotonic()
        while time.monotonic() - start < 3.0:
            assert s.step().WhichOneof("kind") == "result"
            time.sleep(0.3)
        time.sleep(3.5)
        with pytest.raises(grpc.RpcError) as cut:
            s.step()
        assert cut.value.code() != grpc.StatusCode.OK
        s.call.cancel()
    finally:
        channel.close()
        proxy.stop()


def test_scaleout_reports_a_replica_that_cannot_start_in_one_line(tmp_path, capsys):
    if not scaleout.proxy_available("nginx"):
        pytest.skip("nginx not installed")
    rc = scaleout.main(["--replicas", "1", "--workdir", str(tmp_path), "--", "--no-such-flag"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("scaleout: error: `xstreamvggt serve` did not start"), err
    assert "Traceback" not in err.split("did not start", 1)[0]
    with pytest.raises(SystemExit) as exit_info:
        scaleout.main(["--replicas", "0", "--workdir", str(tmp_path)])
    assert exit_info.value.code == 2 and "--replicas must be at least 1" in capsys.readouterr().err
