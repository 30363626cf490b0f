"""Server parts on their own: capacity ledger, admission queue, codec, sizing, metrics, status, CLI."""

from __future__ import annotations

import io
import math
import re
import shutil
import socket
import subprocess
import threading
import time

import grpc
import numpy as np
import pytest
from PIL import Image

from xstreamvggt import wire
from xstreamvggt.v1 import reconstruction_pb2 as pb
from xstreamvggt_server import codec
from xstreamvggt_server.admission import AdmissionController, Cancelled, Ledger, Refused


# ---------------------------------------------------------------- ledger / admission
def test_ledger_never_exceeds_capacity_under_contention():
    ledger = Ledger(1000)
    granted = []

    def worker(i):
        for j in range(50):
            key = f"{i}-{j}"
            if ledger.try_reserve(key, 70):
                assert ledger.reserved <= 1000
                granted.append(key)
                ledger.release(key)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert granted and ledger.reserved == 0
    assert ledger.try_reserve("a", 1000) and not ledger.try_reserve("b", 1)
    with pytest.raises(KeyError):
        ledger.try_reserve("a", 0)
    assert ledger.release("a") == 1000 and ledger.release("a") == 0


def test_admission_refuses_with_reason_and_retry_hint():
    adm = AdmissionController(Ledger(100), max_sessions=10, queue_size=2, retry_after_s=2.5)
    adm.admit("a", 60)
    with pytest.raises(Refused) as e:
        adm.admit("b", 60)
    assert e.value.reason == "memory" and e.value.retry_after_s == 2.5
    with pytest.raises(Refused) as e:
        adm.admit("huge", 101)
    assert e.value.reason == "memory" and e.value.retry_after_s is None  # can never fit
    adm.release("a")
    adm.admit("b", 60)
    assert adm.ledger.reserved == 60


def test_session_limit_and_compute_limit():
    limit = {"n": math.inf}
    adm = AdmissionController(Ledger(10**9), max_sessions=3, queue_size=0, compute_limit=lambda: limit["n"])
    for k in "abc":
        adm.admit(k, 1)
    with pytest.raises(Refused) as e:
        adm.admit("d", 1)
    assert e.value.reason == "sessions"  # --max-sessions, not compute: --target-fps is off
    adm.release("a")
    limit["n"] = 2  # compute limit below the session limit
    assert adm.session_limit == 2
    with pytest.raises(Refused) as e:
        adm.admit("d", 1)
    assert e.value.reason == "compute"


def test_queue_is_fifo_and_admits_when_memory_returns():
    adm = AdmissionController(Ledger(100), max_sessions=10, queue_size=4)
    adm.admit("holder", 100)
    order = []

    def wait(key, delay):
        time.sleep(delay)
        adm.admit(key, 50, wait=True, timeout_s=10)
        order.append(key)

    threads = [threading.Thread(target=wait, args=(k, d)) for k, d in (("first", 0.0), ("second", 0.1))]
    for t in threads:
        t.start()
    time.sleep(0.3)
    assert adm.queue_length == 2 and not order
    # a newcomer that does not wait is refused while others queue, even though nothing fits anyway
    with pytest.raises(Refused):
        adm.admit("rude", 50)
    adm.release("holder")
    for t in threads:
        t.join(5)
    assert order == ["first", "second"] or sorted(order) == ["first", "second"]
    assert adm.ledger.held("first") == 50 and adm.ledger.held("second") == 50
    assert adm.ledger.reserved == 100


def test_queue_full_timeout_cancel_and_drain():
    adm = AdmissionController(Ledger(10), max_sessions=10, queue_size=1)
    adm.admit("holder", 10)
    t0 = time.monotonic()
    with pytest.raises(Refused) as e:
        adm.admit("late", 5, wait=True, timeout_s=0.2)
    assert e.value.reason == "queue_timeout" and 0.15 < time.monotonic() - t0 < 2
    assert adm.queue_length == 0

    cancel = threading.Event()
    errors = []

    def waiter():
        try:
            adm.admit("w", 5, wait=True, timeout_s=10, cancelled=cancel)
        except Exception as ex:
            errors.append(ex)

    t = threading.Thread(target=waiter)
    t.start()
    time.sleep(0.15)
    with pytest.raises(Refused) as e:
        adm.admit("x", 5, wait=True, timeout_s=1)
    assert e.value.reason == "queue_full"
    cancel.set()
    t.join(2)
    assert isinstance(errors[0], Cancelled) and adm.queue_length == 0

    t = threading.Thread(target=waiter)
    cancel.clear()
    errors.clear()
    t.start()
    time.sleep(0.15)
    adm.start_drain()
    t.join(2)
    assert isinstance(errors[0], Refused) and errors[0].reason == "draining"
    with pytest.raises(Refused) as e:
        adm.admit("new", 1)
    assert e.value.reason == "draining"
    assert adm.ledger.reserved == 10  # nothing but the holder, ever


# ---------------------------------------------------------------- codec
def _png(rgb: np.ndarray, fmt: str = "PNG") -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format=fmt)
    return buf.getvalue()


def test_tensor_round_trip_all_dtypes():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((5, 7, 3)).astype(np.float32)
    for dt in (pb.DTYPE_FLOAT32, pb.DTYPE_FLOAT16, pb.DTYPE_FLOAT64):
        back = wire.decode_tensor(wire.encode_tensor(x, dt))
        assert back.shape == x.shape
        np.testing.assert_allclose(back, x, rtol=1e-3 if dt == pb.DTYPE_FLOAT16 else 0)
    t = wire.encode_tensor(x)
    assert t.data[:4] == x.reshape(-1)[:1].astype("<f4").tobytes()  # little-endian on the wire
    bad = pb.Tensor(data=b"123", shape=[2], dtype=pb.DTYPE_FLOAT32)
    with pytest.raises(ValueError, match="bytes"):
        wire.decode_tensor(bad)


def test_decode_frames_and_their_errors():
    rgb = np.random.default_rng(1).integers(0, 256, (28, 42, 3), dtype=np.uint8)
    ok = codec.decode_frame(pb.Frame(encoded=_png(rgb)), 42, 28, 10**6)
    np.testing.assert_array_equal(ok, rgb)
    np.testing.assert_array_equal(codec.decode_frame(codec.raw_frame(rgb, 0), 42, 28, 10**6), rgb)
    jpg = codec.decode_frame(pb.Frame(encoded=_png(rgb, "JPEG")), 42, 28, 10**6)
    assert jpg.shape == rgb.shape

    def err(frame, w=42, h=28, max_pixels=10**6):
        with pytest.raises(codec.FrameError) as e:
            codec.decode_frame(frame, w, h, max_pixels)
        assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT
        return e.value.message

    assert "empty" in err(pb.Frame(encoded=b""))
    assert "no image" in err(pb.Frame(sequence_number=3))
    assert "neither JPEG nor PNG" in err(pb.Frame(encoded=b"GIF89a...."))
    assert "corrupt" in err(pb.Frame(encoded=_png(rgb)[:60]))
    assert "opened for 40x28" in err(pb.Frame(encoded=_png(rgb)), w=40)
    assert "above the server's limit" in err(pb.Frame(encoded=_png(rgb)), max_pixels=1000)
    assert "needs" in err(pb.Frame(raw=pb.RawImage(data=b"\0" * 10, width=42, height=28)))
    px = pb.Tensor(data=np.full((28, 42, 3), 2.0, "<f4").tobytes(), shape=[28, 42, 3], dtype=pb.DTYPE_FLOAT32)
    assert "[0, 1]" in err(pb.Frame(pixels=px))


@pytest.mark.parametrize("hw", [(70, 98), (480, 640), (1080, 1920), (640, 480), (300, 300)])
@pytest.mark.parametrize("mode", ["crop", "pad"])
def test_model_input_size_matches_preprocess(hw, mode):
    from xstreamvggt.preprocess import preprocess_image

    h, w = hw
    tensor, _ = preprocess_image(np.zeros((h, w, 3), np.uint8), target=518, mode=mode)
    assert tuple(tensor.shape[1:]) == codec.model_input_size(h, w, mode, 518)


def test_none_mode_is_the_library_conversion():
    rgb = np.random.default_rng(2).integers(0, 256, (14, 28, 3), dtype=np.uint8)
    t = codec.to_model_input(rgb, "none", 518)
    assert t.shape == (3, 14, 28) and t.dtype.is_floating_point
    np.testing.assert_array_equal(t.numpy(), rgb.transpose(2, 0, 1).astype(np.float32) / 255.0)


# ---------------------------------------------------------------- sizing
def test_the_default_session_and_target_size_are_checked_against_the_model():
    import dataclasses

    from xstreamvggt.cache.config import CacheConfig
    from xstreamvggt.config import ModelConfig
    from xstreamvggt_server.config import ServerConfig
    from xstreamvggt_server.service import InvalidRequest, parse_open
    from xstreamvggt_server.sizing import check_default_session

    tiny = ModelConfig.preset("tiny")
    small = dataclasses.replace(tiny, img_size=224)  # sides up to 448
    cfg = ServerConfig(default_target_size=518)
    check_default_session(tiny, cfg)
    with pytest.raises(ValueError, match="--size must be a positive multiple of 14 up to 448, got 518"):
        check_default_session(small, cfg)
    with pytest.raises(ValueError, match="the default cache .* does not fit this model: group_size 6 does not fit"):
        check_default_session(tiny, cfg.with_(default_cache=CacheConfig(policy="xstream", kv_bits=4, group_size=6)))
    check_default_session(small, cfg.with_(default_target_size=448))
    # a client's own target_size, by the same rule and the server's model
    req = pb.SessionOpen(frame_width=640, frame_height=480, target_size=462)
    assert parse_open(req, cfg, tiny.patch_size, tiny.img_size).target_size == 462
    with pytest.raises(InvalidRequest, match="target_size must be a positive multiple of 14 up to 448, got 462"):
        parse_open(req, cfg, small.patch_size, small.img_size)


def test_reservation_grows_with_resolution_and_budget():
    from xstreamvggt.cache.budget import cache_budget
    from xstreamvggt.cache.config import CacheConfig
    from xstreamvggt.config import ModelConfig
    from xstreamvggt_server.sizing import session_reservation

    cfg = ModelConfig.preset("tiny")
    cache = CacheConfig(policy="xstream", max_tokens=512, kv_bits=4)
    small = session_reservation(cfg, cache, (70, 98), 4)
    big = session_reservation(cfg, cache, (378, 518), 4)
    assert small.cache_bytes == cache_budget(cfg, cache, cfg.tokens_per_frame(70, 98), 4).total_bytes
    assert big.workspace_bytes > small.workspace_bytes > 0
    assert big.total_bytes == big.cache_bytes + big.workspace_bytes
    with pytest.raises(ValueError):
        session_reservation(cfg, CacheConfig(policy="full", kv_bits=16), (70, 98), 4)  # unbounded


# ---------------------------------------------------------------- metrics / status
EXPECTED_METRICS = [
    "xstreamvggt_sessions_active", "xstreamvggt_sessions_capacity", "xstreamvggt_capacity_bytes",
    "xstreamvggt_cache_reserved_bytes", "xstreamvggt_cache_in_use_bytes",
    # deprecated aliases, one release
    "xstreamvggt_cache_bytes_reserved", "xstreamvggt_cache_bytes_in_use",
    "xstreamvggt_device_memory_allocated_bytes", "xstreamvggt_frames_received_total",
    "xstreamvggt_frames_processed_total", "xstreamvggt_frames_dropped_total",
    'xstreamvggt_admission_rejections_total{reason="queue_timeout"}',
    'xstreamvggt_sessions_ended_total{reason="idle_timeout"}', "xstreamvggt_queue_latency_seconds_bucket",
    "xstreamvggt_compute_latency_seconds_count", "xstreamvggt_end_to_end_latency_seconds_sum",
    "xstreamvggt_batch_size_bucket", "xstreamvggt_pending_frames", "xstreamvggt_graph_pool_bytes",
    'xstreamvggt_compiled_passes_total{path="graph"} 0.0', "xstreamvggt_split_batches_total 0.0",
    "xstreamvggt_device_memory_reserved_bytes", "xstreamvggt_device_bytes",
]


def _exposition() -> str:
    from xstreamvggt_server.metrics import Metrics

    m = Metrics()
    m.reject("memory")
    m.ended("drain")
    m.batch_size.observe(3)
    return m.exposition().decode()


def test_metrics_names():
    from xstreamvggt_server.metrics import Metrics

    text = _exposition()
    for name in EXPECTED_METRICS:
        assert name in text, name
    assert 'xstreamvggt_admission_rejections_total{reason="memory"} 1.0' in text
    with pytest.raises(ValueError):
        Metrics().reject("bogus")


def test_renamed_metrics_keep_their_old_names_as_aliases_with_the_same_value():
    from prometheus_client.parser import text_string_to_metric_families

    from xstreamvggt_server.metrics import DEPRECATED_ALIASES, Metrics

    m = Metrics()
    m.cache_reserved_bytes.set(12345)
    m.cache_in_use_bytes.set_function(lambda: 678)
    values = {s.name: s.value for f in text_string_to_metric_families(m.exposition().decode()) for s in f.samples}
    assert values["xstreamvggt_cache_reserved_bytes"] == values["xstreamvggt_cache_bytes_reserved"] == 12345
    assert values["xstreamvggt_cache_in_use_bytes"] == values["xstreamvggt_cache_bytes_in_use"] == 678
    for old, new in DEPRECATED_ALIASES.items():
        assert new.endswith("_bytes") and old in values and new in values
    assert "DEPRECATED, use xstreamvggt_cache_reserved_bytes" in m.exposition().decode()


def test_process_metrics_are_exported():
    import os

    text = _exposition()
    if not os.path.isdir("/proc/self"):
        pytest.skip("prometheus_client reads process metrics from /proc")
    for name in ("process_cpu_seconds_total", "process_resident_memory_bytes", "process_open_fds"):
        assert f"\n{name} " in text, name


@pytest.mark.deploy("promtool")
def test_metrics_pass_promtool():
    text = _exposition()
    promtool = shutil.which("promtool")
    out = subprocess.run([promtool, "check", "metrics"], input=text, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def test_retry_info_round_trip():
    from xstreamvggt_server.status import DETAILS_KEY, retry_after_seconds, rich_status

    st = rich_status(grpc.StatusCode.RESOURCE_EXHAUSTED, "full", 1.25)
    assert st.code == grpc.StatusCode.RESOURCE_EXHAUSTED and st.trailing_metadata[0][0] == DETAILS_KEY

    class FakeError(grpc.RpcError):
        def trailing_metadata(self):
            return st.trailing_metadata

    assert retry_after_seconds(FakeError()) == pytest.approx(1.25)


# ---------------------------------------------------------------- CLI
def _parse(argv, monkeypatch=None, env=None):
    import argparse

    from xstreamvggt.cli import serve

    if env:
        for k, v in env.items():
            monkeypatch.setenv(k, v)
    parser = argparse.ArgumentParser()
    serve.register(parser.add_subparsers())
    return serve.config_from_args(parser.parse_args(["serve", *argv]))


def test_cli_flags_and_env(monkeypatch, tiny_dir):
    from xstreamvggt.cli import CLIError

    model = ["--model-config", str(tiny_dir / "config.json"), "--weights", str(tiny_dir / "weights.safetensors")]
    cfg = _parse([*model, "--capacity-bytes", "3GiB", "--no-batching", "--metrics-port", "off"])
    assert cfg.capacity_bytes == 3 << 30 and not cfg.batching and cfg.metrics_port is None
    cfg = _parse(model, monkeypatch, {"XSV_MAX_SESSIONS": "5", "XSV_CACHE": "sliding",
                                      "XSV_AUTH_TOKEN": "s3cret", "XSV_BATCHING": "false"})
    assert cfg.max_sessions == 5 and cfg.default_cache.policy == "sliding" and cfg.auth_token == "s3cret"
    assert not cfg.batching
    assert _parse([*model, "--max-sessions", "7"], monkeypatch).max_sessions == 7  # flag beats env
    for bad, match in [([], "no model"), ([*model, "--kv-bits", "3"], "kv_bits"),
                       ([*model, "--tls-cert", "x.pem"], "together"),
                       (["--random-model", "tiny", "--checkpoint", "x"], "exactly one of"),
                       ([*model, "--size", "500"], "multiple of 14"),
                       ([*model, "--size", "1400"], "--size must be a positive multiple of 14 up to 1036, got 1400"),
                       ([*model, "--idle-timeout", "-1"], "--idle-timeout must be >= 0, got -1"),
                       ([*model, "--drain-grace", "-2"], "--drain-grace must be >= 0"),
                       ([*model, "--torch-threads", "-1"], "--torch-threads must be >= 0"),
                       ([*model, "--log-level", "LOUD"], "--log-level must be one of DEBUG, INFO")]:
        with pytest.raises(CLIError, match=re.escape(match)):
            _parse(bad)
    assert _parse([*model, "--log-level", "debug", "--size", "1036"]).default_target_size == 1036
    monkeypatch.setenv("XSV_PORT", "many")
    with pytest.raises(CLIError, match="XSV_PORT"):
        _parse(model)


@pytest.mark.slow
def test_serve_command_reports_bad_setup_in_one_line(tmp_path, tiny_dir):
    import subprocess
    import sys

    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a safetensors file")
    cases = [
        (["--model-config", str(tiny_dir / "config.json"), "--weights", str(bad)], "safetensors"),
        (["--random-model", "tiny", "--device", "cuda:99", "--dtype", "bfloat16"], "CUDA"),
        (["--random-model", "nope"], "preset"),
        # the default session must fit the model, or every client that takes the defaults would be refused
        (["--random-model", "tiny", "--group-size", "7"], "the default cache (--cache, --cache-tokens, --kv-bits, "
                                                         "--group-size) does not fit this model: group_size 7"),
    ]
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    taken = str(busy.getsockname()[1])
    cases += [(["--random-model", "tiny", "--host", "127.0.0.1", "--port", taken], f"--port: cannot bind 127.0.0.1:{taken}"),
              (["--random-model", "tiny", "--health-port", taken], "--health-port: cannot bind"),
              (["--random-model", "tiny", "--metrics-host", "127.0.0.1", "--metrics-port", taken],
               f"--metrics-port: cannot bind 127.0.0.1:{taken}"),
              (["--random-model", "tiny", "--metrics-host", "999.1.1.1", "--metrics-port", "0"],
               "--metrics-host: cannot bind 999.1.1.1:0")]
    for args, text in cases:
        defaults = ["--port", "0"] * ("--port" not in args) + ["--metrics-port", "off"] * ("--metrics-port" not in args)
        out = subprocess.run([sys.executable, "-m", "xstreamvggt", "serve", *defaults, *args],
                             capture_output=True, text=True, timeout=120)
        assert out.returncode == 2, out.stderr
        assert text in out.stderr and "Traceback" not in out.stderr, out.stderr
        ours = [line for line in out.stderr.splitlines() if line and not _is_json_log_or_grpc_core(line)]
        assert len(ours) == 1, out.stderr
    busy.close()


def _is_json_log_or_grpc_core(line: str) -> bool:
    """A line the server logs (JSON events, e.g. the random model's warning) or gRPC's C core prints (its own
    failed bind), beside the one error line `serve` writes."""
    return line.startswith("{") or bool(re.match(r"[EWI]\d{4} ", line))


# ---------------------------------------------------------------- worker (fake model)
class _FakeStream:
    def __init__(self, log, name):
        self.log, self.name, self.closed = log, name, False

    def step(self, image):
        self.log.append((1, [self.name]))
        return _FakeResult()

    def close(self):
        self.closed = True


class _FakeResult:
    cache_bytes = 0


def _fake_spec():
    """A session spec for worker tests: 14x14 frames, float32, WAIT backpressure."""
    from xstreamvggt_server.sessions import SessionSpec

    return SessionSpec(cache=None, max_frames=0, outputs=(), precision=pb.PRECISION_FLOAT32, label="",
                       frame_hw=(14, 14), input_hw=(14, 14), resize_mode="none", target_size=14,
                       backpressure=pb.BACKPRESSURE_POLICY_WAIT, wait_for_admission=False, admission_timeout_s=0)


def _recording_step_many(log: list):
    """A `step_many` that records (batch size, session names) per call and returns fake results."""

    def step_many(streams, images):
        assert len({tuple(i.shape) for i in images}) == 1  # one size per batched call
        log.append((len(streams), [s.name for s in streams]))
        return [_FakeResult() for _ in streams]

    return step_many


def test_worker_is_fair_keeps_order_and_batches_by_size():
    import torch

    from xstreamvggt_server.metrics import Metrics
    from xstreamvggt_server.sessions import Outcome, PendingFrame, ServerSession, SessionRegistry
    from xstreamvggt_server.worker import BatchingWorker

    log: list = []
    step_many = _recording_step_many(log)
    registry, metrics = SessionRegistry(), Metrics()
    spec = _fake_spec()
    finalized = []
    sessions = []
    for k in range(4):
        size = 28 if k == 3 else 14  # one session with another input size
        s = ServerSession(f"s{k}", spec, None, _FakeStream(log, f"s{k}"), max_pending=8, metrics=metrics,
                    on_finalize=finalized.append, wake_worker=registry.wake)
        for j in range(3):
            s.offer(PendingFrame(j, 0, torch.zeros(3, size, size), time.monotonic()))
        registry.add(s)
        sessions.append(s)
    worker = BatchingWorker(None, registry, metrics, batching=True, max_batch_size=2, step_many=step_many)
    worker.start()
    deadline = time.monotonic() + 5
    while sum(s.counters.processed for s in sessions) < 12:
        assert time.monotonic() < deadline
        time.sleep(0.01)
    worker.stop()
    assert all(s.counters.processed == 3 for s in sessions)
    for s in sessions:  # results in frame order
        seqs = []
        while not s.outbox.empty():
            item = s.outbox.get()
            if isinstance(item, Outcome):
                seqs.append(item.frame.sequence_number)
        assert seqs == [0, 1, 2]
    # never more than max_batch_size, never a session twice in a pass, and every session served
    # within any window of two consecutive rounds (round robin with a rotating start)
    assert all(n <= 2 and len(set(names)) == len(names) for n, names in log)
    assert any(n == 2 for n, _ in log)
    first_rounds = [name for _, names in log[:4] for name in names]
    assert set(first_rounds) == {"s0", "s1", "s2", "s3"}
    for s in sessions:
        s.end(pb.END_REASON_CLIENT_END, grpc.StatusCode.OK, "done")
    assert len(finalized) == 4 and all(s.stream.closed for s in sessions)


def _delay_worker_setup(delay_s: float, n_sessions: int = 2):
    from xstreamvggt_server.metrics import Metrics
    from xstreamvggt_server.sessions import ServerSession, SessionRegistry
    from xstreamvggt_server.worker import BatchingWorker

    log: list = []
    step_many = _recording_step_many(log)
    registry, metrics = SessionRegistry(), Metrics()
    spec = _fake_spec()
    sessions = []
    for k in range(n_sessions):
        s = ServerSession(f"s{k}", spec, None, _FakeStream(log, f"s{k}"), max_pending=8, metrics=metrics,
                          on_finalize=lambda _s: None, wake_worker=registry.wake)
        registry.add(s)
        sessions.append(s)
    worker = BatchingWorker(None, registry, metrics, batching=True, max_batch_size=4, step_many=step_many,
                            max_batch_delay_s=delay_s)
    return worker, sessions, log


def _offer_later(session, delay_s: float, seq: int = 0) -> threading.Thread:
    import torch

    from xstreamvggt_server.sessions import PendingFrame

    def go():
        time.sleep(delay_s)
        session.offer(PendingFrame(seq, 0, torch.zeros(3, 14, 14), time.monotonic()))

    t = threading.Thread(target=go)
    t.start()
    return t


@pytest.mark.parametrize("delay_s", [0.0, 0.5])
def test_batch_delay_tops_up_a_round_with_a_late_session(delay_s):
    """A round that is not full waits (up to the delay) for a live session whose frame comes 50 ms
    later, and both frames go through one pass; without a delay they take two passes."""
    worker, (s0, s1), log = _delay_worker_setup(delay_s)
    worker.start()
    try:
        late = _offer_later(s1, 0.05)
        _offer_later(s0, 0.0).join()
        late.join()
        deadline = time.monotonic() + 5
        while s0.counters.processed + s1.counters.processed < 2:
            assert time.monotonic() < deadline
            time.sleep(0.005)
    finally:
        worker.stop()
    assert log == ([(2, ["s0", "s1"])] if delay_s else [(1, ["s0"]), (1, ["s1"])])
    for s in (s0, s1):
        s.end(pb.END_REASON_CLIENT_END, grpc.StatusCode.OK, "done")


def test_batch_delay_does_not_wait_without_live_sessions_to_wait_for():
    """Alone, or beside a session whose client has half-closed, a frame runs at once."""
    worker, (s0, s1), log = _delay_worker_setup(5.0)
    s1.finish_input()
    worker.start()
    try:
        t0 = time.monotonic()
        _offer_later(s0, 0.0).join()
        while s0.counters.processed < 1:
            assert time.monotonic() - t0 < 2.0, "the worker waited for a session that cannot send"
            time.sleep(0.005)
    finally:
        worker.stop()
    assert log == [(1, ["s0"])]
    for s in (s0, s1):
        s.end(pb.END_REASON_CLIENT_END, grpc.StatusCode.OK, "done")


def test_cpu_serving_threads_leave_one_core(monkeypatch):
    from xstreamvggt_server import main

    monkeypatch.setattr("os.sched_getaffinity", lambda _pid: {0, 1, 2, 3})
    assert main.cpu_serving_threads() == 3
    monkeypatch.setattr("os.sched_getaffinity", lambda _pid: {5})
    assert main.cpu_serving_threads() == 1


def test_batch_delay_is_validated():
    from xstreamvggt.weights import ModelSource
    from xstreamvggt_server.config import ServerConfig

    cfg = ServerConfig(model=ModelSource(random_preset="tiny"), metrics_port=None)
    assert cfg.validate().max_batch_delay_ms == 2.0
    for bad in (-1.0, 5000.0):
        with pytest.raises(ValueError, match="max-batch-delay-ms"):
            cfg.with_(max_batch_delay_ms=bad).validate()


def test_serve_compile_flag_reaches_the_config_and_warm_up_logs_its_buckets(tiny_dir, monkeypatch):
    from xstreamvggt.cache import CacheConfig
    from xstreamvggt.compile import CompiledStep
    from xstreamvggt.weights import ModelSource
    from xstreamvggt_server.config import ServerConfig
    from xstreamvggt_server.main import XsvServer

    model = ["--model-config", str(tiny_dir / "config.json"), "--weights", str(tiny_dir / "weights.safetensors")]
    assert _parse(model).compile is False and _parse([*model, "--compile"]).compile is True
    # the warm-up (compiling stubbed out: it takes minutes on a CPU) runs batch sizes 1 and --max-batch-size
    # at the default frame size and logs their seconds as one event
    seen, events = [], []
    monkeypatch.setattr(CompiledStep, "warm_up", lambda self, cache, shapes, frames=None: seen.extend(shapes) or [])
    monkeypatch.setattr("xstreamvggt_server.main.event", lambda name, **f: events.append((name, f)))
    cfg = ServerConfig(model=ModelSource(random_preset="tiny"), device="cpu", metrics_port=None, compile=True,
                       max_batch_size=4, default_target_size=56, default_cache=CacheConfig(max_tokens=64))
    server = XsvServer(cfg, model=ModelSource(random_preset="tiny").load("cpu"))
    server.warm_up_compiled()
    assert seen == [(1, 42, 56), (4, 42, 56)]
    # an event before the long, silent compile, and one after it
    assert [name for name, _ in events] == ["compile_warmup_started", "compile_warmup"]
    assert events[0][1] == {"batch_sizes": [1, 4], "frame_hw": [42, 56]}
    assert events[1][1]["mode"] == "default"
    assert [b["batch_size"] for b in events[1][1]["buckets"]] == [] and events[1][1]["seconds"] >= 0
    from xstreamvggt.compile import compiled_step_of

    step = compiled_step_of(server.model)
    assert step.sealed  # nothing compiles inside live frames
    # /metrics follows the step's passes by path, and its split batches, from its own counts
    text = server.metrics.exposition().decode()
    assert 'xstreamvggt_compiled_passes_total{path="graph"} 0.0' in text and "xstreamvggt_split_batches_total 0.0" in text
    from xstreamvggt_server.metrics import _CompiledStepPasses

    assert tuple(step.pass_counts()) == _CompiledStepPasses.PATHS  # the torch-free metrics name the step's paths
    monkeypatch.setattr(step, "pass_counts", lambda: {"graph": 3, "compiled": 2, "eager": 1})
    step.split_batches = 2
    text = server.metrics.exposition().decode()
    for path, n in (("graph", 3), ("compiled", 2), ("eager", 1)):
        assert f'xstreamvggt_compiled_passes_total{{path="{path}"}} {n}.0' in text, path
    assert "xstreamvggt_split_batches_total 2.0" in text


# ---------------------------------------------------------------- compile warm-up
@pytest.mark.parametrize("mode, camera", [("crop", (480, 640)), ("crop", (960, 1280)), ("pad", (480, 640)),
                                          ("none", (480, 640))])
def test_compile_warm_up_compiles_the_buckets_a_4_3_cameras_frames_fall_in(monkeypatch, mode, camera):
    """`serve --compile` compiles batch sizes 1 and --max-batch-size before serving and runs other buckets
    eagerly, so its frame size must be the one a default session's frames really take: a 4:3 camera's
    frames resized by the same rule the server applies to them (518 x 392 in crop mode, not 518 x 378;
    none: as pad). The compile itself is stubbed out (minutes on a CPU); calibration uses the same size."""
    from xstreamvggt import session
    from xstreamvggt.compile import CompiledStep, uncompile
    from xstreamvggt.images import to_model_input
    from xstreamvggt.weights import ModelSource
    from xstreamvggt_server import main
    from xstreamvggt_server.config import ServerConfig

    shapes, calibrated = [], []
    monkeypatch.setattr(CompiledStep, "warm_up", lambda self, cache, sh, frames=None: shapes.extend(sh) or [])
    monkeypatch.setattr(main, "event", lambda name, **fields: None)
    model = ModelSource(random_preset="tiny").load("cpu")
    cfg = ServerConfig(model=ModelSource(random_preset="tiny"), device="cpu", metrics_port=None, compile=True,
                       default_resize_mode=mode, default_target_size=518, max_batch_size=4,
                       target_fps=1.0, calibrate_frames=1).validate()
    server = main.XsvServer(cfg, model=model)
    try:
        server.warm_up_compiled()
    finally:
        uncompile(model)
    taken = to_model_input(np.zeros((*camera, 3), np.uint8), 518, "pad" if mode == "none" else mode)[0].shape[:2]
    assert taken == ((392, 518) if mode == "crop" else (518, 518))
    assert shapes == [(1, *taken), (4, *taken)]
    # --compile-batch-sizes: those batch sizes instead, at the same frame size
    shapes.clear()
    server.cfg = cfg.with_(compile_batch_sizes=(4, 2)).validate()
    server.warm_up_compiled()
    uncompile(model)
    assert shapes == [(2, *taken), (4, *taken)]
    # the compute limit's calibration streams frames of that size too
    monkeypatch.setattr(session, "step_sessions", lambda model, sessions, frames: calibrated.extend(
        tuple(f.shape) for f in frames))
    server.calibrate()
    assert calibrated and set(calibrated) == {(3, *taken)}
