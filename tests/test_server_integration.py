"""A real server on loopback with the tiny reference model: parity, concurrency, admission,
cancellation, bad input, backpressure, idle timeout, auth, health, reflection and /metrics."""

from __future__ import annotations

import shutil
import subprocess
import threading
import time
import urllib.request

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from xstreamvggt.v1 import reconstruction_pb2 as pb

from conftest import make_test_certificates
from server_helpers import (
    FULL16,
    Requests,
    array,
    collect,
    kinds,
    open_msg,
    pixels_frame,
    running_server,
    seqs_of,
    server_fixed_bytes,
    stub_for,
    tiny_frames,
)

pytestmark = [pytest.mark.timeout(120), pytest.mark.slow]  # real servers on loopback


@pytest.fixture(scope="module")
def server(model):
    with running_server(model, max_frame_pixels=200 * 200, max_message_bytes=1 << 20) as s:
        yield s


@pytest.fixture(scope="module")
def stub(server):
    stub, channel = stub_for(server)
    yield stub
    channel.close()


def stream_all(stub, frames, **open_kw):
    msgs = [open_msg(max_frames=len(frames), **open_kw)] + [pixels_frame(f, i) for i, f in enumerate(frames)]
    return collect(stub.Stream(iter(msgs)))


def results(msgs):
    return [m.result for m in msgs if m.WhichOneof("kind") == "result"]


# ---------------------------------------------------------------- parity
def test_grpc_float32_outputs_bit_identical_to_in_process(stub, model):
    from xstreamvggt.session import StreamingSession

    frames = tiny_frames()
    msgs, code = stream_all(stub, frames)
    assert code == grpc.StatusCode.OK
    assert kinds(msgs)[0] == "accepted" and kinds(msgs)[-1] == "status"
    accepted = msgs[0].accepted
    assert (accepted.input_height, accepted.input_width) == (70, 98)
    assert accepted.granted_budget_bytes == accepted.cache_budget_bytes + accepted.workspace_bytes > 0
    status = msgs[-1].status
    assert status.reason == pb.END_REASON_CLIENT_END and status.frames_processed == len(frames)

    local = StreamingSession(model, cache_config=FULL16)
    got = results(msgs)
    assert [r.sequence_number for r in got] == list(range(len(frames)))
    for i, (r, frame) in enumerate(zip(got, frames)):
        ref = local.step(frame)
        for name in ("depth", "depth_conf", "world_points", "world_points_conf"):
            arr = array(getattr(r, name))
            assert arr.dtype == np.float32 and arr.shape == getattr(ref, name).shape
            np.testing.assert_array_equal(arr, getattr(ref, name), err_msg=f"{name} frame {i}")
        for name in ("pose_enc", "extrinsic", "intrinsic"):
            np.testing.assert_array_equal(array(getattr(r.camera, name)), getattr(ref, name))
        assert list(r.cache_len_global) == ref.cache_len_global
        assert list(r.cache_len_camera) == ref.cache_len_camera
        assert r.cache_bytes == ref.cache_bytes and r.frame_index == i
        assert r.client_timestamp_us == 1000 * i and r.compute_seconds > 0


def test_output_selection_and_float16(stub):
    frames = tiny_frames()[:2]
    msgs, code = stream_all(stub, frames, outputs=[pb.OUTPUT_DEPTH, pb.OUTPUT_CAMERA],
                            precision=pb.PRECISION_FLOAT16)
    assert code == grpc.StatusCode.OK
    for r in results(msgs):
        assert r.depth.dtype == pb.DTYPE_FLOAT16 and array(r.depth).shape == (70, 98)
        assert not r.HasField("world_points") and not r.HasField("depth_conf")
        assert r.camera.extrinsic.dtype == pb.DTYPE_FLOAT32


# ---------------------------------------------------------------- concurrency
def test_concurrent_sessions_each_get_every_frame_once_in_order(stub, server):
    frames = tiny_frames()
    n_sessions, n_frames = 4, 12
    out = {}

    def client(k):
        # distinct content per session; seq numbers with gaps are allowed
        seqs = [10 * j + k for j in range(n_frames)]
        msgs = [open_msg(max_frames=n_frames, client_label=f"c{k}")]
        msgs += [pixels_frame(frames[j % 6][:, ::-1, :] if k % 2 else frames[j % 6], s) for j, s in enumerate(seqs)]
        out[k] = (seqs, *collect(stub.Stream(iter(msgs))))

    batches_before = server.worker.batches
    threads = [threading.Thread(target=client, args=(k,)) for k in range(n_sessions)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(90)
    for k, (seqs, msgs, code) in out.items():
        assert code == grpc.StatusCode.OK, k
        got = results(msgs)
        assert [r.sequence_number for r in got] == seqs
        assert [r.frame_index for r in got] == list(range(n_frames))
        assert msgs[-1].status.frames_processed == n_frames
    assert len(out) == n_sessions
    # cross-session batching happened at least once (frames of several sessions in one pass)
    sizes = [r.batch_size for _, msgs, _ in out.values() for r in results(msgs)]
    assert max(sizes) > 1 and server.worker.batches > batches_before


# ---------------------------------------------------------------- admission
def test_capacity_for_k_sessions_refuses_the_next_with_retry_info(model):
    from xstreamvggt_server.sizing import session_reservation
    from xstreamvggt_server.status import retry_after_seconds

    k = 2
    one = session_reservation(model.cfg, FULL16, (70, 98), 4, max_frames=6).total_bytes
    room = k * one + one // 2  # for sessions, after the weights and the batch workspace
    with running_server(model, capacity_bytes=server_fixed_bytes(model) + room, max_session_bytes=one,
                        retry_after_s=0.75) as srv:
        stub, channel = stub_for(srv)
        holders = []
        for i in range(k):
            req = Requests()
            req.put(open_msg())
            call = stub.Stream(req)
            assert next(call).WhichOneof("kind") == "accepted"
            holders.append((req, call))
        info = stub.GetServerInfo(pb.GetServerInfoRequest(session=open_msg().open))
        assert info.budget.total_bytes == one and info.sessions_free == 0 and info.reserved_bytes == k * one

        with pytest.raises(grpc.RpcError) as e:
            next(stub.Stream(iter([open_msg()])))
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "memory" in e.value.details() and retry_after_seconds(e.value) == pytest.approx(0.75)

        # a client that waits is admitted as soon as a holder closes
        waiter_req = Requests()
        waiter_req.put(open_msg(wait_for_admission=True, admission_timeout_ms=10000))
        waiter = stub.Stream(waiter_req)
        got = {}
        t = threading.Thread(target=lambda: got.setdefault("first", next(waiter)))
        t.start()
        time.sleep(0.3)
        assert "first" not in got  # still queued
        holders[0][0].close()  # half-close: client end
        assert kinds(collect(holders[0][1])[0]) == ["status"]
        t.join(5)
        assert got["first"].WhichOneof("kind") == "accepted" and got["first"].accepted.admission_wait_ms > 0
        for req, _call in [holders[1], (waiter_req, waiter)]:
            req.close()
        assert collect(holders[1][1])[1] == grpc.StatusCode.OK
        # a plain retry (no waiting) succeeds once a slot's memory is back
        retry_req = Requests()
        retry_req.put(open_msg())
        retry = stub.Stream(retry_req)
        assert next(retry).WhichOneof("kind") == "accepted"
        retry_req.close()
        assert collect(retry)[1] == grpc.StatusCode.OK
        text = urllib.request.urlopen(f"http://127.0.0.1:{srv.metrics_port}/metrics").read().decode()
        assert 'xstreamvggt_admission_rejections_total{reason="memory"} 1.0' in text
        channel.close()


def test_cancelled_stream_returns_its_memory_at_once(stub, server):
    frames = tiny_frames()
    before = stub.GetServerInfo(pb.GetServerInfoRequest()).reserved_bytes
    ended_before = server.metrics.sessions_ended.labels(reason="cancelled")._value.get()
    req = Requests()
    req.put(open_msg(max_frames=6))
    call = stub.Stream(req)
    assert next(call).WhichOneof("kind") == "accepted"
    req.put(pixels_frame(frames[0], 0))
    assert next(call).WhichOneof("kind") == "result"
    assert stub.GetServerInfo(pb.GetServerInfoRequest()).reserved_bytes > before
    call.cancel()
    deadline = time.monotonic() + 5
    while stub.GetServerInfo(pb.GetServerInfoRequest()).reserved_bytes != before:
        assert time.monotonic() < deadline, "reservation not released after cancel"
        time.sleep(0.02)
    assert server.metrics.sessions_ended.labels(reason="cancelled")._value.get() == ended_before + 1


# ---------------------------------------------------------------- bad input
def _png(rgb):
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="PNG")
    return buf.getvalue()


def _frame(seq, **image):
    return pb.ClientMessage(frame=pb.Frame(sequence_number=seq, **image))


GOOD_RGB = np.zeros((70, 98, 3), np.uint8)
BAD_INPUTS = {
    "corrupt image": ([open_msg(), _frame(0, encoded=b"\x89PNG\r\n\x1a\n" + b"garbage" * 20)],
                      grpc.StatusCode.INVALID_ARGUMENT, "corrupt"),
    "empty image": ([open_msg(), _frame(0, encoded=b"")], grpc.StatusCode.INVALID_ARGUMENT, "empty"),
    "wrong frame size": ([open_msg(), _frame(0, encoded=_png(np.zeros((70, 84, 3), np.uint8)))],
                         grpc.StatusCode.INVALID_ARGUMENT, "opened for 98x70"),
    "too many pixels (open)": ([open_msg(width=518, height=518)], grpc.StatusCode.INVALID_ARGUMENT, "limit"),
    "too many pixels (frame)": ([open_msg(), _frame(0, encoded=_png(np.zeros((210, 210, 3), np.uint8)))],
                                grpc.StatusCode.INVALID_ARGUMENT, "limit"),
    "frame before open": ([_frame(0, encoded=_png(GOOD_RGB))], grpc.StatusCode.FAILED_PRECONDITION, "first"),
    "second open": ([open_msg(), open_msg()], grpc.StatusCode.FAILED_PRECONDITION, "second SessionOpen"),
    "unknown policy enum": ([open_msg(cache=pb.CacheSettings(policy=42))], grpc.StatusCode.INVALID_ARGUMENT,
                            "policy"),
    "unknown output enum": ([open_msg(outputs=[77])], grpc.StatusCode.INVALID_ARGUMENT, "output"),
    "full without max_frames": ([open_msg(cache=pb.CacheSettings(policy=pb.CACHE_POLICY_FULL))],
                                grpc.StatusCode.INVALID_ARGUMENT, "set cache.max_frames to size it "
                                                                  "(xstreamvggt stream: --cache-frames N)"),
    "message above size limit": ([open_msg(), _frame(0, raw=pb.RawImage(data=b"\0" * (2 << 20), width=98,
                                                                          height=70))],
                                 grpc.StatusCode.RESOURCE_EXHAUSTED, ""),
    "sequence out of order": ([open_msg(), _frame(5, encoded=_png(GOOD_RGB)), _frame(3, encoded=_png(GOOD_RGB))],
                              grpc.StatusCode.INVALID_ARGUMENT, "sequence number 3"),
    "more frames than max_frames": ([open_msg(max_frames=1), _frame(0, encoded=_png(GOOD_RGB)),
                                     _frame(1, encoded=_png(GOOD_RGB))], grpc.StatusCode.OUT_OF_RANGE, "max_frames"),
}


def test_each_bad_input_gets_its_status_while_a_parallel_session_carries_on(stub, server):
    frames = tiny_frames()
    good_req = Requests()
    good_req.put(open_msg(max_frames=len(BAD_INPUTS) + 1, client_label="good"))
    good_call = stub.Stream(good_req)
    assert next(good_call).WhichOneof("kind") == "accepted"
    good_results = []
    for i, (name, (msgs, code, text)) in enumerate(BAD_INPUTS.items()):
        good_req.put(pixels_frame(frames[i % 6], i))
        good_results.append(next(good_call))
        got_msgs, got_code = collect(stub.Stream(iter(msgs)))
        assert got_code == code, f"{name}: {got_code}"
        if got_msgs and got_msgs[-1].WhichOneof("kind") == "status":
            st = got_msgs[-1].status
            assert st.code == code.value[0] and text in st.message, f"{name}: {st.message}"
            assert st.reason == pb.END_REASON_ERROR
    good_req.close()
    rest, code = collect(good_call)
    assert code == grpc.StatusCode.OK
    assert [m.result.sequence_number for m in good_results] == list(range(len(BAD_INPUTS)))
    assert rest[-1].status.frames_processed == len(BAD_INPUTS)
    health = health_pb2_grpc.HealthStub(grpc.insecure_channel(f"127.0.0.1:{server.port}"))
    assert health.Check(health_pb2.HealthCheckRequest()).status == health_pb2.HealthCheckResponse.SERVING
    assert server.worker.alive


def test_bad_input_details_reach_the_client(stub):
    with pytest.raises(grpc.RpcError) as e:
        next(stub.Stream(iter([open_msg(cache=pb.CacheSettings(policy=42))])))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "unknown cache policy value 42" in e.value.details()


# ---------------------------------------------------------------- backpressure / idle
def test_drop_oldest_reports_every_dropped_frame(model):
    frames = tiny_frames()
    with running_server(model, max_pending_frames=1) as srv:
        stub, channel = stub_for(srv)
        n = 12
        msgs = [open_msg(max_frames=n, backpressure=pb.BACKPRESSURE_POLICY_DROP_OLDEST)]
        msgs += [pixels_frame(frames[i % 6], i) for i in range(n)]
        out, code = collect(stub.Stream(iter(msgs)))
        channel.close()
    assert code == grpc.StatusCode.OK
    done = [m.result.sequence_number for m in out if m.WhichOneof("kind") == "result"]
    dropped = [seq for m in out if m.WhichOneof("kind") == "dropped" for seq in seqs_of(m)]
    assert sorted(done + dropped) == list(range(n))  # every frame accounted for exactly once
    arrival = [seq for m in out if m.WhichOneof("kind") in ("result", "dropped") for seq in seqs_of(m)]
    assert arrival == list(range(n))  # a drop notice comes in its frame's place
    assert done == sorted(done) and dropped, "expected drops with a 1-frame queue"
    assert all(m.dropped.reason == pb.DROP_REASON_QUEUE_FULL for m in out if m.WhichOneof("kind") == "dropped")
    assert out[-1].status.frames_dropped == len(dropped)


def test_idle_timeout_ends_the_session_and_frees_it(model):
    with running_server(model, idle_timeout_s=0.3) as srv:
        stub, channel = stub_for(srv)
        req = Requests()
        req.put(open_msg())
        msgs, code = collect(stub.Stream(req))
        assert code == grpc.StatusCode.DEADLINE_EXCEEDED
        assert msgs[-1].status.reason == pb.END_REASON_IDLE_TIMEOUT
        assert srv.admission.ledger.reserved == 0
        assert srv.metrics.sessions_ended.labels(reason="idle_timeout")._value.get() == 1
        req.close()
        channel.close()


# ---------------------------------------------------------------- auth, health, reflection, metrics
def test_bearer_token(model):
    with running_server(model, auth_token="s3cret") as srv:
        channel = grpc.insecure_channel(f"127.0.0.1:{srv.port}")
        from xstreamvggt.v1 import reconstruction_pb2_grpc as pb_grpc

        stub = pb_grpc.ReconstructionStub(channel)
        with pytest.raises(grpc.RpcError) as e:
            stub.GetServerInfo(pb.GetServerInfoRequest())
        assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
        with pytest.raises(grpc.RpcError) as e:
            next(stub.Stream(iter([open_msg()]), metadata=[("authorization", "Bearer wrong")]))
        assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
        info = stub.GetServerInfo(pb.GetServerInfoRequest(), metadata=[("authorization", "Bearer s3cret")])
        assert info.model.num_parameters == 4625272
        health = health_pb2_grpc.HealthStub(channel)  # probes need no token
        assert health.Check(health_pb2.HealthCheckRequest()).status == health_pb2.HealthCheckResponse.SERVING
        channel.close()


def test_reflection_lists_the_services(server):
    from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

    channel = grpc.insecure_channel(f"127.0.0.1:{server.port}")
    refl = reflection_pb2_grpc.ServerReflectionStub(channel)
    resp = next(refl.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")])))
    names = {s.name for s in resp.list_services_response.service}
    assert {"xstreamvggt.v1.Reconstruction", "grpc.health.v1.Health"} <= names
    channel.close()


def test_metrics_endpoint_passes_promtool(stub, server, tmp_path):
    stream_all(stub, tiny_frames()[:2])
    text = urllib.request.urlopen(f"http://127.0.0.1:{server.metrics_port}/metrics").read().decode()
    assert "xstreamvggt_frames_processed_total" in text and "xstreamvggt_capacity_bytes" in text
    processed = float(next(line.split()[1] for line in text.splitlines()
                           if line.startswith("xstreamvggt_frames_processed_total")))
    assert processed >= 2
    assert "session_id" not in text and "label=" not in text  # no per-session labels
    promtool = shutil.which("promtool")
    if promtool is None:
        pytest.skip("promtool not installed (Debian package prometheus; CI installs it)")
    out = subprocess.run([promtool, "check", "metrics"], input=text, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def test_server_info_budget_for_a_config(stub):
    q = pb.GetServerInfoRequest(session=pb.SessionOpen(frame_width=160, frame_height=120, cache=pb.CacheSettings(
        policy=pb.CACHE_POLICY_FULL, kv_bits=16, max_frames=10)))
    info = stub.GetServerInfo(q)
    assert (info.budget.input_width, info.budget.input_height) == (518, 392)  # crop to width 518
    assert info.budget.total_bytes == info.budget.cache_bytes + info.budget.workspace_bytes
    assert info.budget.tokens_per_frame == 5 + 37 * 28
    with pytest.raises(grpc.RpcError) as e:
        stub.GetServerInfo(pb.GetServerInfoRequest(session=pb.SessionOpen(frame_width=0, frame_height=1)))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT


# ---------------------------------------------------------------- cache policies, sizes, compute limit
def test_bounded_xstream_session_keeps_its_budget(stub):
    frames = tiny_frames()
    cache = pb.CacheSettings(policy=pb.CACHE_POLICY_XSTREAM, max_tokens=100, kv_bits=4)
    msgs = [pb.ClientMessage(open=pb.SessionOpen(frame_width=98, frame_height=70, cache=cache,
                                                 resize_mode=pb.RESIZE_MODE_NONE))]
    msgs += [pixels_frame(f, i) for i, f in enumerate(frames)]
    out, code = collect(stub.Stream(iter(msgs)))
    assert code == grpc.StatusCode.OK
    accepted = out[0].accepted
    assert accepted.cache.policy == pb.CACHE_POLICY_XSTREAM and accepted.cache.kv_bits == 4
    got = results(out)
    # the reference pruning schedule (40 tokens/frame, L_max 100): 40, 80, then held at 100
    assert [r.cache_len_global[0] for r in got] == [40, 80, 100, 100, 100, 100]
    assert max(r.cache_bytes for r in got) <= accepted.cache_budget_bytes


def test_sessions_of_different_sizes_run_side_by_side(stub):
    frames = tiny_frames()
    small = frames[:, :, :56, :84]  # 56x84: another multiple of 14
    out = {}

    def client(name, fr):
        h, w = fr.shape[2:]
        msgs = [open_msg(width=w, height=h, max_frames=len(fr))] + [pixels_frame(f, i) for i, f in enumerate(fr)]
        out[name] = collect(stub.Stream(iter(msgs)))

    threads = [threading.Thread(target=client, args=a) for a in (("big", frames), ("small", small))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    for name, shape in (("big", (70, 98)), ("small", (56, 84))):
        msgs, code = out[name]
        assert code == grpc.StatusCode.OK
        got = results(msgs)
        assert [r.sequence_number for r in got] == list(range(6))
        assert all(array(r.depth).shape == shape for r in got)


def test_crop_resize_of_encoded_frames(stub):
    import io

    from PIL import Image

    rgb = (np.random.default_rng(3).random((60, 80, 3)) * 255).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG")
    msgs = [pb.ClientMessage(open=pb.SessionOpen(frame_width=80, frame_height=60, target_size=112,
                                                 resize_mode=pb.RESIZE_MODE_CROP, cache=pb.CacheSettings(
                                                     policy=pb.CACHE_POLICY_SLIDING, max_tokens=64, kv_bits=8))),
            pb.ClientMessage(frame=pb.Frame(sequence_number=1, encoded=buf.getvalue()))]
    out, code = collect(stub.Stream(iter(msgs)))
    assert code == grpc.StatusCode.OK
    assert (out[0].accepted.input_height, out[0].accepted.input_width) == (84, 112)
    assert array(results(out)[0].world_points).shape == (84, 112, 3)


def test_compute_limit_from_measured_throughput(model):
    with running_server(model, target_fps=1e9, calibrate_frames=1, default_target_size=70,
                        default_resize_mode="none") as srv:
        assert srv.measured_fps > 0
        assert srv.admission.session_limit == 1  # floor(measured / target) clamps to one session
        stub, channel = stub_for(srv)
        req = Requests()
        req.put(open_msg())
        call = stub.Stream(req)
        assert next(call).WhichOneof("kind") == "accepted"
        with pytest.raises(grpc.RpcError) as e:
            next(stub.Stream(iter([open_msg()])))
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "session limit" in e.value.details()
        info = stub.GetServerInfo(pb.GetServerInfoRequest())
        assert info.sessions_capacity == 1 and info.measured_fps == pytest.approx(srv.measured_fps)
        req.close()
        collect(call)
        channel.close()


def _make_certs(tmp_path):
    """PEM bytes of a test CA, server and client certificate."""
    folder = make_test_certificates(tmp_path)
    return {p: (folder / p).read_bytes() for p in ("ca.pem", "server.pem", "server.key", "client.pem", "client.key")}


def test_mutual_tls(model, tmp_path):
    from xstreamvggt.v1 import reconstruction_pb2_grpc as pb_grpc
    from xstreamvggt_server.config import TLSConfig

    certs = _make_certs(tmp_path)
    tls = TLSConfig(cert=tmp_path / "server.pem", key=tmp_path / "server.key", client_ca=tmp_path / "ca.pem")
    with running_server(model, tls=tls) as srv:
        target = f"localhost:{srv.port}"
        good = grpc.ssl_channel_credentials(certs["ca.pem"], certs["client.key"], certs["client.pem"])
        channel = grpc.secure_channel(target, good)
        info = pb_grpc.ReconstructionStub(channel).GetServerInfo(pb.GetServerInfoRequest(), timeout=10)
        assert info.model.global_layers == 4
        channel.close()
        no_client_cert = grpc.secure_channel(target, grpc.ssl_channel_credentials(certs["ca.pem"]))
        with pytest.raises(grpc.RpcError) as e:
            pb_grpc.ReconstructionStub(no_client_cert).GetServerInfo(pb.GetServerInfoRequest(), timeout=5)
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE
        no_client_cert.close()
        plaintext = grpc.insecure_channel(target)
        with pytest.raises(grpc.RpcError):
            pb_grpc.ReconstructionStub(plaintext).GetServerInfo(pb.GetServerInfoRequest(), timeout=5)
        plaintext.close()
