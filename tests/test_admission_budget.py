"""Admission by the real per-session budget: the batch workspace is placed once, sessions reserve
cache + buffers, K sessions fit and the K+1st is refused, a full batch stays within what is
reserved (allocations tracked by the torch profiler), and the caps and refusal reasons."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import grpc
import pytest

from xstreamvggt.cache.config import CacheConfig
from xstreamvggt.v1 import reconstruction_pb2 as pb
from xstreamvggt_server.admission import AdmissionController, Ledger, Refused
from xstreamvggt_server.auth import client_identity

from server_helpers import FULL16, Requests, open_msg, running_server, server_fixed_bytes, stub_for

pytestmark = pytest.mark.timeout(180)


# ---------------------------------------------------------------- sizing
def test_reservation_is_cache_plus_buffers_not_a_forward_pass(model):
    from xstreamvggt_server.sizing import (
        estimate_batch_workspace,
        frame_workspace_bytes,
        session_buffer_bytes,
        session_reservation,
    )

    from server_helpers import server_config

    cfg = server_config(default_target_size=112, max_batch_size=4)
    ws = estimate_batch_workspace(model.cfg, cfg)
    cached = ws.cached_tokens
    assert ws.slot_hw == (112, 112) and ws.batch_size == 4
    assert ws.total_bytes == 4 * frame_workspace_bytes(model.cfg, 112, 112, cached, 4)
    res = session_reservation(model.cfg, FULL16, (70, 98), 4, 6, slot=ws)
    assert res.excess_workspace_bytes == 0  # smaller than a slot: no activation memory of its own
    assert res.buffer_bytes == session_buffer_bytes((70, 98), cfg.max_pending_frames) > 0
    assert res.total_bytes == res.cache_bytes + res.buffer_bytes
    on_gpu = session_reservation(model.cfg, FULL16, (70, 98), 4, 6, host_buffers=False, slot=ws)
    assert on_gpu.total_bytes == on_gpu.cache_bytes  # staging is host memory, not the device's
    # a session larger than a slot reserves exactly what its frame needs beyond it
    big = session_reservation(model.cfg, FULL16, (224, 224), 4, 6, slot=ws)
    need = frame_workspace_bytes(model.cfg, 224, 224, 6 * model.cfg.tokens_per_frame(224, 224), 4)
    assert big.excess_workspace_bytes == need - frame_workspace_bytes(model.cfg, 112, 112, cached, 4) > 0


def test_k_sessions_fit_and_the_next_is_refused(model):
    from xstreamvggt_server.sizing import session_reservation, sessions_fit
    from xstreamvggt_server.status import retry_after_seconds

    k = 3
    one = session_reservation(model.cfg, FULL16, (70, 98), 4, max_frames=6).total_bytes
    fixed = server_fixed_bytes(model)
    capacity = fixed + k * one + one // 2
    with running_server(model, capacity_bytes=capacity, max_session_bytes=one, max_sessions=16) as srv:
        assert srv.device_bytes == capacity and srv.capacity == capacity - fixed
        assert srv.metrics.device_bytes._value.get() == capacity  # the plan, for the over-plan alert
        assert srv.device_memory_reserved() == srv.device_memory_allocated() <= capacity  # CPU: the same figure
        assert srv.weights_bytes + srv.workspace.total_bytes + srv.decode_bytes == fixed and not srv.workspace.measured
        assert sessions_fit(capacity, srv.weights_bytes, srv.workspace.total_bytes + srv.decode_bytes, one) == k
        stub, channel = stub_for(srv)
        info = stub.GetServerInfo(pb.GetServerInfoRequest(session=open_msg().open))
        assert info.sessions_fit == k and info.budget.total_bytes == one
        assert info.device_bytes == capacity and info.weights_bytes == srv.weights_bytes
        assert info.batch_workspace_bytes == srv.workspace.total_bytes and info.capacity_bytes == srv.capacity
        assert info.limits.max_session_bytes == one
        holders = []
        for _ in range(k):
            req = Requests()
            req.put(open_msg())
            call = stub.Stream(req)
            assert next(call).accepted.granted_budget_bytes == one
            holders.append((req, call))
        with pytest.raises(grpc.RpcError) as e:
            next(stub.Stream(iter([open_msg()])))
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "memory" in e.value.details()
        assert retry_after_seconds(e.value) == pytest.approx(srv.cfg.retry_after_s)
        assert srv.metrics.admission_rejections.labels(reason="memory")._value.get() == 1
        for _req, call in holders:
            call.cancel()
        channel.close()


def test_capacity_below_weights_and_workspace_is_a_clear_error(model):
    with pytest.raises(ValueError, match="leaves nothing for sessions"):
        with running_server(model, capacity_bytes=server_fixed_bytes(model)):
            pass


def test_cuda_graph_pools_leave_the_capacity_before_the_first_session(model, monkeypatch):
    """--compile: what the CUDA graphs' private pools hold after the warm-up is device memory no session
    can use, so it leaves the capacity (and the per-session cap, a quarter of it) before any session is
    admitted: K + 1 sessions fit without it, K with it. The pools are measured from the allocator on
    CUDA; here the warm-up is skipped and the measurement given."""
    from xstreamvggt.compile import GraphPoolBytes
    from xstreamvggt_server import main
    from xstreamvggt_server.config import MAX_SESSION_FRACTION
    from xstreamvggt_server.sizing import session_reservation

    one = session_reservation(model.cfg, FULL16, (70, 98), 4, max_frames=6).total_bytes
    fixed = server_fixed_bytes(model)
    k = 5  # with k + 1.5 sessions' room a quarter of the capacity stays above one session
    pool = one + one // 4  # the pools take one session's room and a bit: k sessions fit, not k + 1
    capacity = fixed + (k + 1) * one + one // 2
    events = []
    monkeypatch.setattr(main.XsvServer, "warm_up_compiled", lambda self: None)
    monkeypatch.setattr(main, "graph_pool_bytes", lambda device: GraphPoolBytes(held=pool, allocated=pool // 3))
    monkeypatch.setattr(main, "event", lambda name, **fields: events.append((name, fields)))
    with running_server(model, capacity_bytes=capacity, max_sessions=16) as plain:
        assert plain.graph_pool_bytes == 0 and plain.admission.sessions_fit(one) == k + 1
    with running_server(model, capacity_bytes=capacity, max_sessions=16, compile=True) as srv:
        assert srv.graph_pool_bytes == pool and srv.fixed_bytes() == fixed - srv.weights_bytes + pool
        assert srv.capacity == capacity - fixed - pool == srv.admission.ledger.capacity
        assert srv.admission.sessions_fit(one) == k
        assert srv.admission.max_session_bytes == int(srv.capacity * MAX_SESSION_FRACTION) >= one
        assert srv.metrics.capacity_bytes._value.get() == srv.capacity
        assert srv.metrics.graph_pool_bytes._value.get() == pool
        start = [fields for name, fields in events if name == "server_start"][-1]
        assert start["graph_pool_bytes"] == pool and start["capacity_bytes"] == srv.capacity
        stub, channel = stub_for(srv)
        assert stub.GetServerInfo(pb.GetServerInfoRequest(session=open_msg().open)).sessions_fit == k
        channel.close()
    # pools that leave nothing: the start fails with the parts named, before it binds a port
    monkeypatch.setattr(main, "graph_pool_bytes", lambda device: GraphPoolBytes(held=capacity, allocated=0))
    with pytest.raises(ValueError, match="leaves nothing for sessions.*the CUDA graphs' memory pools"):
        with running_server(model, capacity_bytes=capacity, compile=True):
            pass


@pytest.mark.slow
def test_a_full_batch_stays_within_the_reservation(model):
    """Allocations tracked by torch.profiler(profile_memory=True): the CPU allocator reports every
    allocation and free as a `[memory]` event; their running sum is the live bytes, its maximum
    the peak. A full batch of default sessions, streamed until their caches hold their bound, needs
    at most the batch workspace + the sessions' reservations."""
    import torch
    from torch.profiler import ProfilerActivity, profile

    from xstreamvggt.session import StreamingSession, step_sessions
    from xstreamvggt_server.sizing import Sizer, estimate_batch_workspace, slot_size

    from server_helpers import server_config

    cache = CacheConfig(policy="xstream", max_tokens=256, kv_bits=4)
    cfg = server_config(default_cache=cache, default_target_size=112, max_batch_size=4)
    ws = estimate_batch_workspace(model.cfg, cfg)
    sizer = Sizer(model.cfg, 4, cfg.max_pending_frames, ws, host_buffers=True)
    res = sizer.reservation(cache, slot_size(cfg))
    n, (h, w) = ws.batch_size, slot_size(cfg)
    steps = 2 + math.ceil(2 * 256 / model.cfg.tokens_per_frame(h, w))  # past the cache's bound
    torch.manual_seed(0)
    with torch.no_grad(), profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        sessions = [StreamingSession(model, cache_config=cache) for _ in range(n)]
        for _ in range(steps):
            frames = [torch.rand(3, h, w) for _ in range(n)]
            step_sessions(model, sessions, frames)
        held = sum(s.cache_bytes() for s in sessions)
        for s in sessions:
            s.close()
        del frames
    events = sorted((e.start_ns(), e.nbytes()) for e in prof.profiler.kineto_results.events()
                    if e.name() == "[memory]")
    live = peak = 0
    for _t, nbytes in events:
        live += nbytes
        peak = max(peak, live)
    assert len(events) > 1000 and held > 0  # the profiler saw the pass and the caches filled
    assert peak > held  # the peak includes activations, not only caches
    assert peak <= ws.total_bytes + n * res.total_bytes, (peak, ws.total_bytes, res.total_bytes)


# ---------------------------------------------------------------- caps and reasons
def test_session_bytes_cap_refuses_without_retry():
    adm = AdmissionController(Ledger(1000), max_sessions=10, queue_size=2, max_session_bytes=250)
    adm.admit("a", 250)
    with pytest.raises(Refused) as e:
        adm.admit("b", 251, wait=True, timeout_s=5)  # waiting cannot help either
    assert e.value.reason == "session_bytes" and e.value.retry_after_s is None
    assert "--max-session-bytes" in e.value.message and adm.queue_length == 0
    assert adm.sessions_fit(250) == 4 and adm.sessions_fit(251) == 0


def test_client_quota_per_identity():
    adm = AdmissionController(Ledger(10**6), max_sessions=10, queue_size=4, retry_after_s=2.0, max_per_client=2)
    adm.admit("a1", 1, identity="alice")
    adm.admit("a2", 1, identity="alice")
    with pytest.raises(Refused) as e:
        adm.admit("a3", 1, identity="alice")
    assert e.value.reason == "client_quota" and e.value.retry_after_s == 2.0
    assert "--max-sessions-per-client" in e.value.message and "already holds 2 sessions" in e.value.message
    adm.admit("b1", 1, identity="bob")  # another client is not affected
    assert adm.sessions_of("alice") == 2 and adm.sessions_of("bob") == 1
    adm.release("a1")
    adm.admit("a3", 1, identity="alice")  # the quota came back with the release
    assert adm.sessions_of("alice") == 2
    for k in ("a2", "a3", "b1"):
        adm.release(k)
    assert adm.sessions_of("alice") == adm.sessions_of("bob") == 0 and adm.ledger.reserved == 0


def test_waiting_client_over_quota_is_admitted_when_its_own_session_ends():
    import threading

    adm = AdmissionController(Ledger(10**6), max_sessions=10, queue_size=4, max_per_client=1)
    adm.admit("a1", 1, identity="alice")
    with pytest.raises(Refused, match="already holds 1 session, its quota"):
        adm.admit("a2", 1, identity="alice")
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("w", adm.admit("a2", 1, wait=True, timeout_s=10,
                                                                       identity="alice")))
    t.start()
    while adm.queue_length == 0:
        pass
    adm.release("a1")
    t.join(5)
    assert "w" in out and adm.sessions_of("alice") == 1


def test_refusal_reasons_are_honest():
    limit = {"n": math.inf}
    adm = AdmissionController(Ledger(100), max_sessions=2, queue_size=0, compute_limit=lambda: limit["n"])
    adm.admit("a", 10)
    adm.admit("b", 10)
    with pytest.raises(Refused) as e:
        adm.admit("c", 10)
    assert e.value.reason == "sessions" and "--max-sessions" in e.value.message
    limit["n"] = 1
    with pytest.raises(Refused) as e:
        adm.admit("c", 10)
    assert e.value.reason == "compute" and "--target-fps" in e.value.message
    adm.start_drain()
    with pytest.raises(Refused) as e:
        adm.admit("c", 10)
    assert e.value.reason == "draining" and e.value.retry_after_s is None


def test_every_refusal_reason_is_a_metric_label():
    from xstreamvggt_server.admission import ADMISSION_REASONS
    from xstreamvggt_server.metrics import REJECTION_REASONS, Metrics

    assert set(ADMISSION_REASONS) | {"invalid", "unopened", "grpc_concurrency"} == set(REJECTION_REASONS)
    text = Metrics().exposition().decode()
    for reason in REJECTION_REASONS:
        assert f'xstreamvggt_admission_rejections_total{{reason="{reason}"}} 0.0' in text


def test_client_identity_is_the_token_else_the_peer_host():
    assert client_identity([], "ipv4:10.0.0.7:5555") == client_identity([], "ipv4:10.0.0.7:6666") == "ipv4:10.0.0.7"
    assert client_identity([], "ipv6:[::1]:5555") == "ipv6:[::1]"
    token = client_identity([("authorization", "Bearer s3cret")], "ipv4:10.0.0.7:1")
    assert token.startswith("token:") and "s3cret" not in token
    assert token == client_identity([("authorization", "Bearer s3cret")], "ipv4:10.9.9.9:2")
    assert token != client_identity([("authorization", "Bearer other")], "ipv4:10.0.0.7:1")


def test_server_quota_per_peer_refuses_with_retry_info(model):
    from xstreamvggt_server.status import retry_after_seconds

    with running_server(model, max_sessions_per_client=1, retry_after_s=0.5) as srv:
        stub, channel = stub_for(srv)
        req = Requests()
        req.put(open_msg())
        held = stub.Stream(req)
        assert next(held).WhichOneof("kind") == "accepted"
        with pytest.raises(grpc.RpcError) as e:
            next(stub.Stream(iter([open_msg()])))
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "--max-sessions-per-client" in e.value.details()
        assert retry_after_seconds(e.value) == pytest.approx(0.5)
        assert srv.metrics.admission_rejections.labels(reason="client_quota")._value.get() == 1
        info = stub.GetServerInfo(pb.GetServerInfoRequest())
        assert info.limits.max_sessions_per_client == 1
        held.cancel()
        channel.close()


def test_server_session_bytes_cap_defaults_to_a_quarter(model):
    from xstreamvggt_server.config import MAX_SESSION_FRACTION

    with running_server(model) as srv:
        assert srv.admission.max_session_bytes == int(srv.capacity * MAX_SESSION_FRACTION)
        stub, channel = stub_for(srv)
        # a full-policy session of many frames at a large input: above a quarter of the capacity, within it
        big = open_msg(width=518, height=518, max_frames=128, resize_mode=pb.RESIZE_MODE_PAD, target_size=518)
        info = stub.GetServerInfo(pb.GetServerInfoRequest(session=big.open))
        assert srv.admission.max_session_bytes < info.budget.total_bytes <= srv.capacity
        assert info.sessions_fit == 0
        with pytest.raises(grpc.RpcError) as e:
            next(stub.Stream(iter([big])))
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "--max-session-bytes" in e.value.details()
        assert srv.metrics.admission_rejections.labels(reason="session_bytes")._value.get() == 1
        channel.close()


@pytest.mark.slow
# ---------------------------------------------------------------- CLI
def test_budget_cli_sessions_fit_on_80_gib():
    out = subprocess.run([sys.executable, "-m", "xstreamvggt", "budget", "--capacity", "80GiB", "--json"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    k = (d["capacity_bytes"] - d["weights_bytes"] - d["batch_workspace_bytes"]) // d["session_bytes"]
    assert d["capacity_bytes"] == 80 << 30 and d["sessions_fit"] == k
    assert d["session_bytes"] == d["total_bytes"]  # on a GPU a default session reserves its cache budget
    assert 400 < k < 600  # the 1B model at 518x392, xstream INT4 L_max 2048, bf16 (not ~68 as before)


@pytest.mark.slow
def test_budget_cli_counts_the_weights_as_a_server_loads_them():
    def fit(dtype_bytes: int) -> dict:
        out = subprocess.run([sys.executable, "-m", "xstreamvggt", "budget", "--capacity", "80GiB", "--json",
                              "--dtype-bytes", str(dtype_bytes)], capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        return json.loads(out.stdout)

    from xstreamvggt.config import ModelConfig
    from xstreamvggt.model.streamvggt import build_model
    from xstreamvggt.precision import cast_model, weight_bytes

    half, full = fit(2), fit(4)
    model = build_model(ModelConfig.preset("streamvggt-1b").with_(track_head=None), meta=True)
    buffers = sum(b.numel() * b.element_size() for b in model.buffers())  # normalisation constants
    assert full["weights_bytes"] == sum(weight_bytes(model).values()) + buffers  # float32: 4 bytes a parameter
    # bfloat16: the aggregator's matmul weights in 16 bits, the rest float32 (xstreamvggt.precision)
    half_bytes = sum(weight_bytes(cast_model(model, "bfloat16")).values()) + buffers
    assert half["weights_bytes"] == half_bytes < full["weights_bytes"]


@pytest.mark.slow
def test_budget_cli_bad_capacity_is_one_line():
    out = subprocess.run([sys.executable, "-m", "xstreamvggt", "budget", "--capacity", "lots"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode != 0 and "--capacity" in out.stderr and "Traceback" not in out.stderr


def test_serve_cli_caps_and_health_port(monkeypatch, tiny_dir):
    import argparse

    from xstreamvggt.cli import CLIError, serve

    def parse(argv):
        parser = argparse.ArgumentParser()
        serve.register(parser.add_subparsers())
        return serve.config_from_args(parser.parse_args(["serve", *argv]))

    model = ["--model-config", str(tiny_dir / "config.json"), "--weights", str(tiny_dir / "weights.safetensors")]
    cfg = parse(model)
    assert cfg.health_port is None and cfg.max_session_bytes is None and cfg.max_sessions_per_client == 0
    cfg = parse([*model, "--health-port", "50052", "--max-session-bytes", "1GiB", "--max-sessions-per-client", "2"])
    assert cfg.health_port == 50052 and cfg.max_session_bytes == 1 << 30 and cfg.max_sessions_per_client == 2
    monkeypatch.setenv("XSV_HEALTH_PORT", "50099")
    assert parse(model).health_port == 50099
    assert parse([*model, "--health-port", "off"]).health_port is None
    for bad, match in [(["--health-port", "50051"], "--health-port"), (["--max-sessions-per-client", "-1"],
                                                                       "--max-sessions-per-client"),
                       (["--max-session-bytes", "0"], "--max-session-bytes"), (["--grpc-threads", "8"],
                                                                               "--grpc-threads")]:
        with pytest.raises(CLIError, match=match):
            parse([*model, *bad])
