"""A dead link is detected within seconds: HTTP/2 keepalive on the client channel and the server port,
and the client's session settings taken from the server unless given."""

from __future__ import annotations

import json
import queue
import signal
import threading
import time

import grpc
import numpy as np
import pytest

from xstreamvggt.cli import main as cli
from xstreamvggt.v1 import reconstruction_pb2 as pb, reconstruction_pb2_grpc as pb_grpc
from xstreamvggt_client.channel import KEEPALIVE_TIME_S, ChannelSettings
from xstreamvggt_server.launcher import ServerProcess
from xstreamvggt_server.main import grpc_server_options

from conftest import EXAMPLE_BUILDING, REPO, TINY
from server_helpers import open_msg

HANG_BOUND_S = 60.0  # a hang is "never"; keepalive 1 s + ack timeout 1 s fails long before this


def test_client_and_server_set_keepalive_options():
    opts = dict(ChannelSettings("127.0.0.1:1").options())
    assert opts["grpc.keepalive_time_ms"] == KEEPALIVE_TIME_S * 1000
    assert 0 < opts["grpc.keepalive_timeout_ms"] <= opts["grpc.keepalive_time_ms"]
    assert opts["grpc.http2.ping_timeout_ms"] == opts["grpc.keepalive_timeout_ms"]  # gRPC's ping-ack timer
    assert opts["grpc.keepalive_permit_without_calls"] == 1
    assert opts["grpc.http2.max_pings_without_data"] == 0
    server = dict(grpc_server_options(1 << 20))
    assert server["grpc.keepalive_time_ms"] > 0 and server["grpc.keepalive_timeout_ms"] > 0
    assert server["grpc.keepalive_permit_without_calls"] == 1
    assert server["grpc.http2.ping_timeout_ms"] == server["grpc.keepalive_timeout_ms"]
    # the server must tolerate the client's pings, or it answers them with GOAWAY (too_many_pings)
    assert server["grpc.http2.min_ping_interval_without_data_ms"] <= opts["grpc.keepalive_time_ms"]
    assert server["grpc.max_receive_message_length"] == 1 << 20
    with pytest.raises(ValueError, match="keepalive"):
        ChannelSettings("127.0.0.1:1", keepalive_time_s=0).validate()


def _start(*extra: str) -> ServerProcess:
    return ServerProcess.start(["--model-config", str(TINY / "config.json"), "--weights", str(TINY / "weights.safetensors"),
                                "--metrics-port", "off", "--device", "cpu", "--capacity-bytes", str(4 << 30), *extra],
                               timeout_s=120.0, cwd=REPO)


@pytest.mark.slow
def test_a_stopped_server_fails_the_stream_instead_of_hanging():
    with _start("--idle-timeout", "600") as server:
        settings = ChannelSettings(server.address, keepalive_time_s=1.0, keepalive_timeout_s=1.0)
        channel = settings.open_channel(grpc)
        requests: queue.Queue = queue.Queue()
        requests.put(open_msg())

        def request_iter():
            while (m := requests.get()) is not None:
                yield m

        responses = pb_grpc.ReconstructionStub(channel).Stream(request_iter())
        first = next(responses)
        assert first.WhichOneof("kind") == "accepted", first
        outcome: dict = {}

        def wait_for_result():
            try:
                outcome["message"] = next(responses)
            except grpc.RpcError as e:
                outcome["code"] = e.code()
            outcome["after_s"] = time.monotonic() - stopped_at

        server.send_signal(signal.SIGSTOP)  # the process stays, its socket stays open, nothing answers
        stopped_at = time.monotonic()
        reader = threading.Thread(target=wait_for_result, daemon=True)
        reader.start()
        try:
            reader.join(HANG_BOUND_S)
            assert not reader.is_alive(), "the client still waits on a server that stopped answering"
            assert outcome.get("code") == grpc.StatusCode.UNAVAILABLE, outcome
        finally:
            server.send_signal(signal.SIGCONT)
            requests.put(None)
            channel.close()


@pytest.mark.slow
def test_stream_takes_size_and_resize_from_the_server(tmp_path):
    with _start("--size", "140", "--resize", "pad") as server:
        out = tmp_path / "run"
        assert cli(["stream", str(EXAMPLE_BUILDING), "--server", server.address, "--out", str(out),
                    "--max-frames", "2", "--no-progress"]) == 0
        summary = json.loads((out / "summary.json").read_text())
        assert summary["input_size"] == [140, 140]  # pad: the long side to 140, padded to a square
        images = np.load(out / "results.npz")["images"]
        assert images.shape[2:] == (140, 140)
        # pad mode leaves bars above and below the 4:3 photo in the colours computed here
        np.testing.assert_array_equal(images[0, :, 0, :], 1.0)  # white padding


def test_progress_lines_every_interval_and_at_the_end(monkeypatch):
    import io

    from xstreamvggt_client import runner

    clock = iter([0.0, 0.0, 1.0, 2.5, 3.0, 6.0, 7.0])
    monkeypatch.setattr(runner.time, "monotonic", lambda: next(clock))
    buf = io.StringIO()
    lines = runner.ProgressLines(total=5, every_s=2.0, file=buf)  # t0 = 0
    lines.update(0.1, 2**20, force=True)  # first result: always a line
    lines.update(0.2, 2**20)  # t = 1.0: within the interval, quiet
    lines.update(0.3, 2**21)  # t = 2.5: a line
    lines.update(0.3, 2**21)  # t = 3.0: quiet
    lines.update(0.25, 2**21)  # t = 6.0: a line
    lines.close()  # t = 7.0
    out = buf.getvalue().splitlines()
    assert out == ["stream: 1/5 frames, - FPS, latency 100 ms, cache 1.00 MiB",
                   "stream: 3/5 frames, 1.20 FPS, latency 300 ms, cache 2.00 MiB",
                   "stream: 5/5 frames, 0.83 FPS, latency 250 ms, cache 2.00 MiB",
                   "stream: done, 5/5 frames in 7.0 s"]


@pytest.mark.slow
def test_stream_prints_progress_lines_when_stderr_is_not_a_terminal(tmp_path, capfd):
    with _start() as server:
        assert cli(["stream", str(EXAMPLE_BUILDING), "--server", server.address, "--out", str(tmp_path / "o"),
                    "--size", "112", "--max-frames", "3", "--progress-every", "0.001"]) == 0
    err = capfd.readouterr().err
    progress = [line for line in err.splitlines() if line.startswith("stream: ")]
    assert progress[0].startswith("stream: 1/3 frames") and progress[-1].startswith("stream: done, 3/3 frames")
    assert len(progress) == 4


def test_server_defaults_are_asked_with_the_clients_retry_policy():
    from types import SimpleNamespace

    from xstreamvggt_client import RetryPolicy
    from xstreamvggt_client.errors import ServerUnavailable
    from xstreamvggt_client.runner import with_server_defaults
    from xstreamvggt_client.wire import SessionConfig

    class Flaky:
        retry = RetryPolicy(max_attempts=3, initial_backoff_s=0.0)
        calls = 0

        def server_info(self, timeout):
            self.calls += 1
            if self.calls < 3:
                raise ServerUnavailable("restarting")
            return SimpleNamespace(limits=pb.Limits(default_target_size=280, default_resize_mode=pb.RESIZE_MODE_PAD))

    client = Flaky()
    cfg = with_server_defaults(client, SessionConfig())
    assert (cfg.resize, cfg.target_size, client.calls) == ("pad", 280, 3)
    # given flags win and cost no call; a server too old to say falls back to crop at 518
    assert with_server_defaults(None, SessionConfig(resize="crop", target_size=112)).target_size == 112
    old = SimpleNamespace(retry=None, server_info=lambda timeout: SimpleNamespace(limits=pb.Limits()))
    assert (with_server_defaults(old, SessionConfig(resize="pad")).target_size,
            with_server_defaults(old, SessionConfig(target_size=70)).resize) == (518, "crop")
    client.calls = -10
    with pytest.raises(ServerUnavailable):  # still down after the allowed attempts: the error, not a guess
        with_server_defaults(client, SessionConfig())
