"""Overload: silent streams never starve health, refusals beyond the stream slots are honest
(RESOURCE_EXHAUSTED + RetryInfo + a metric), and the server admits a real session afterwards."""

from __future__ import annotations

import threading
import time

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from xstreamvggt.v1 import reconstruction_pb2 as pb

from server_helpers import collect, open_msg, pixels_frame, running_server, stub_for, tiny_frames

pytestmark = pytest.mark.timeout(180)

SILENT = 200
HEALTH_SLA_S = 0.2  # the spec: a probe answers within 200 ms, whatever the streams do


class Silent:
    """A request iterator that never yields: the stream is opened and nothing is ever sent."""

    def __init__(self, stop: threading.Event) -> None:
        self.stop = stop

    def __iter__(self):
        return self

    def __next__(self):
        self.stop.wait()
        raise StopIteration


class HealthProbe:
    """Checks health on `port` back to back in a thread; keeps every call's latency."""

    def __init__(self, port: int) -> None:
        self.channel = grpc.insecure_channel(f"127.0.0.1:{port}")
        self.stub = health_pb2_grpc.HealthStub(self.channel)
        self.latencies: list[float] = []
        self.failures: list[str] = []
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            t0 = time.perf_counter()
            try:
                r = self.stub.Check(health_pb2.HealthCheckRequest(service=""), timeout=5)
                if r.status != health_pb2.HealthCheckResponse.SERVING:
                    self.failures.append(f"status {r.status}")
            except grpc.RpcError as e:
                self.failures.append(f"{e.code()}: {e.details()}")
            self.latencies.append(time.perf_counter() - t0)
            self._stop.wait(0.01)

    def start(self) -> HealthProbe:
        self.stub.Check(health_pb2.HealthCheckRequest(service=""), timeout=10)  # connected before timing
        self.thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(10)
        self.channel.close()


@pytest.mark.slow
def test_200_silent_streams_never_starve_health(model):
    from xstreamvggt_server.status import retry_after_seconds

    # Every silent stream that gets a slot may wait for its SessionOpen here (the unopened cap has its
    # own test), so the slots alone decide which of the 200 are refused.
    with running_server(model, health_port=0, retry_after_s=0.5, max_unopened_streams=SILENT) as srv:
        assert srv.health_port and srv.health_port != srv.port
        probe = HealthProbe(srv.health_port).start()
        stub, channel = stub_for(srv)
        stop = threading.Event()
        calls = [stub.Stream(Silent(stop)) for _ in range(SILENT)]
        slots = srv.cfg.stream_slots
        deadline = time.monotonic() + 60
        while sum(c.done() for c in calls) < SILENT - slots and time.monotonic() < deadline:
            time.sleep(0.05)
        refused = [c for c in calls if c.done()]
        # the main port still answers unary calls: streams never take the threads kept for them
        info = stub.GetServerInfo(pb.GetServerInfoRequest(), timeout=10)
        main_health = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=10)
        time.sleep(0.5)  # more probes while every slot is held
        probe_during = len(probe.latencies)

        assert len(refused) == SILENT - slots and srv.stream_slots.in_flight == slots
        for c in refused:
            assert c.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "stream slots" in c.details()
            assert retry_after_seconds(c) == pytest.approx(0.5)
        assert srv.metrics.admission_rejections.labels(reason="grpc_concurrency")._value.get() == SILENT - slots
        assert info.version and main_health.status == health_pb2.HealthCheckResponse.SERVING

        stop.set()
        for c in calls:
            c.cancel()
        deadline = time.monotonic() + 30
        while srv.stream_slots.in_flight and time.monotonic() < deadline:
            time.sleep(0.05)
        assert srv.stream_slots.in_flight == 0  # every slot came back

        # a real session is admitted and served after the flood
        frames = tiny_frames()[:2]
        msgs, code = collect(stub.Stream(iter([open_msg(max_frames=2)] +
                                              [pixels_frame(f, i) for i, f in enumerate(frames)])))
        probe.stop()
        assert code == grpc.StatusCode.OK and sum(m.WhichOneof("kind") == "result" for m in msgs) == 2
        assert not probe.failures, probe.failures[:3]
        assert probe_during > 10, "too few probes to say anything"
        assert max(probe.latencies) < HEALTH_SLA_S, sorted(probe.latencies)[-5:]
        channel.close()


def test_health_port_follows_the_drain(model):
    with running_server(model, health_port=0) as srv:
        ch = grpc.insecure_channel(f"127.0.0.1:{srv.health_port}")
        health = health_pb2_grpc.HealthStub(ch)
        assert health.Check(health_pb2.HealthCheckRequest(), timeout=10).status == \
            health_pb2.HealthCheckResponse.SERVING
        srv.health.enter_graceful_shutdown()  # what drain() does first
        assert health.Check(health_pb2.HealthCheckRequest(), timeout=10).status == \
            health_pb2.HealthCheckResponse.NOT_SERVING
        # the probe port serves health only
        with pytest.raises(grpc.RpcError) as e:
            pb_stub = __import__("xstreamvggt.v1.reconstruction_pb2_grpc", fromlist=["x"]).ReconstructionStub(ch)
            pb_stub.GetServerInfo(pb.GetServerInfoRequest(), timeout=10)
        assert e.value.code() == grpc.StatusCode.UNIMPLEMENTED
        ch.close()


def test_exposed_listen_warns_once(caplog):
    """The warning rule on its own (tests bind loopback only, so no server listens on 0.0.0.0)."""
    import logging
    from types import SimpleNamespace

    from xstreamvggt_server.config import TLSConfig
    from xstreamvggt_server.main import XsvServer, is_loopback

    from server_helpers import server_config

    def warnings(**cfg) -> list[dict]:
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="xstreamvggt.server"):
            XsvServer._warn_if_exposed(SimpleNamespace(cfg=server_config(**cfg), port=50051, metrics_port=9100))
        return [r.fields for r in caplog.records if getattr(r, "fields", {}).get("event") == "insecure_listen"]

    exposed = warnings(host="0.0.0.0", metrics_host="0.0.0.0")
    assert len(exposed) == 1 and "no TLS and no bearer token" in exposed[0]["warning"]
    assert exposed[0]["metrics"] == "0.0.0.0:9100"
    assert warnings(host="127.0.0.1") == []
    assert warnings(host="0.0.0.0", auth_token="t") == []
    tls = TLSConfig(cert="c.pem", key="k.pem")
    assert warnings(host="0.0.0.0", tls=tls) == []
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("10.1.2.3") and not is_loopback("example.org")


def test_a_plan_beyond_the_host_memory_warns_once(caplog, monkeypatch):
    """--max-frame-pixels 10^12 planned a 48 TB decode pool on a 23 GB host without a word."""
    import logging
    from types import SimpleNamespace

    import torch

    from xstreamvggt_server import main

    def warnings(device: str, device_bytes: int, decode_bytes: int, host: int | None) -> list[dict]:
        monkeypatch.setattr(main, "host_memory_bytes", lambda: host)
        caplog.clear()
        server = SimpleNamespace(device=torch.device(device), device_bytes=device_bytes,
                                 decode_pool=SimpleNamespace(reservation=SimpleNamespace(total_bytes=decode_bytes)))
        with caplog.at_level(logging.WARNING, logger="xstreamvggt.server"):
            main.XsvServer._warn_if_host_memory_short(server)
        return [r.fields for r in caplog.records if getattr(r, "fields", {}).get("event") == "host_memory_short"]

    short = warnings("cpu", 48 << 40, 40 << 40, host=23 << 30)
    assert len(short) == 1 and short[0]["planned_bytes"] == 48 << 40 and short[0]["host_bytes"] == 23 << 30
    assert "--max-frame-pixels" in short[0]["warning"]
    assert warnings("cpu", 20 << 30, 1 << 30, host=23 << 30) == []
    assert warnings("cpu", 48 << 40, 1 << 30, host=None) == []  # unknown: no claim
    # with CUDA only the decode pool is in host memory
    assert warnings("cuda", 80 << 30, 1 << 30, host=23 << 30) == []
    assert len(warnings("cuda", 80 << 30, 30 << 30, host=23 << 30)) == 1


def test_host_memory_is_the_smaller_of_the_machine_and_its_cgroup(monkeypatch, tmp_path):
    from xstreamvggt_server import main

    assert main.host_memory_bytes() > 0  # this machine's
    limit = tmp_path / "memory.max"
    real_path = main.Path
    monkeypatch.setattr(main, "Path", lambda p: limit if p == "/sys/fs/cgroup/memory.max" else real_path(p))
    limit.write_text("max\n")  # no limit: the physical memory
    physical = main.host_memory_bytes()
    limit.write_text(f"{1 << 30}\n")
    assert main.host_memory_bytes() == min(physical, 1 << 30) == 1 << 30


def test_unauthenticated_streams_take_no_slot(model):
    with running_server(model, auth_token="s3cret", grpc_threads=10) as srv:  # 2 stream slots
        stub, channel = stub_for(srv)
        for _ in range(5):  # more than the slots: a leak would refuse the authorised session below
            with pytest.raises(grpc.RpcError) as e:
                next(stub.Stream(iter([open_msg()])))
            assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
        assert srv.stream_slots.in_flight == 0
        auth = [("authorization", "Bearer s3cret")]
        msgs, code = collect(stub.Stream(iter([open_msg(max_frames=1), pixels_frame(tiny_frames()[0], 0)]),
                                         metadata=auth))
        assert code == grpc.StatusCode.OK and msgs[0].WhichOneof("kind") == "accepted"
        deadline = time.monotonic() + 10
        while srv.stream_slots.in_flight and time.monotonic() < deadline:
            time.sleep(0.02)
        assert srv.stream_slots.in_flight == 0  # given back when the call ended
        channel.close()


def test_watchers_take_slots_and_the_probe_port_has_no_watch(model):
    """Health's Watch is a stream too: watchers on the main port count against the stream slots (so
    the threads kept for unary calls stay free), and the probe port answers Check only."""
    with running_server(model, health_port=0, grpc_threads=10) as srv:  # 2 stream slots
        stub, channel = stub_for(srv)
        main = health_pb2_grpc.HealthStub(channel)
        watchers = [main.Watch(health_pb2.HealthCheckRequest()) for _ in range(2)]
        for w in watchers:
            assert next(w).status == health_pb2.HealthCheckResponse.SERVING
        assert srv.stream_slots.in_flight == 2
        with pytest.raises(grpc.RpcError) as e:
            next(main.Watch(health_pb2.HealthCheckRequest()))
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert main.Check(health_pb2.HealthCheckRequest(), timeout=10).status == health_pb2.HealthCheckResponse.SERVING
        probe_channel = grpc.insecure_channel(f"127.0.0.1:{srv.health_port}")
        probe = health_pb2_grpc.HealthStub(probe_channel)
        with pytest.raises(grpc.RpcError) as e:
            next(probe.Watch(health_pb2.HealthCheckRequest(), timeout=10))
        assert e.value.code() == grpc.StatusCode.UNIMPLEMENTED
        assert probe.Check(health_pb2.HealthCheckRequest(), timeout=10).status == \
            health_pb2.HealthCheckResponse.SERVING
        for w in watchers:
            w.cancel()
        deadline = time.monotonic() + 10
        while srv.stream_slots.in_flight and time.monotonic() < deadline:
            time.sleep(0.02)
        assert srv.stream_slots.in_flight == 0
        probe_channel.close()
        channel.close()
