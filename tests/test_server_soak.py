"""The overload/soak suite (issue 12, item 10): bounded, loopback only, stopping by itself.

- a 10,000-frame xstream session against a real `xstreamvggt serve` process, its RSS flat after warm-up;
- 64 sessions x 50 frames at once: every frame's result once and in order;
- 1,000 open/cancel calls: every gauge (sessions, reserved bytes, unopened streams, stream slots,
  decode slots) back to 0 afterwards.

Timings are never asserted (they go to bench/bench_overload.py); only counts, order and memory.
"""

from __future__ import annotations

import threading
import time

import grpc
import numpy as np
import pytest

from xstreamvggt.v1 import reconstruction_pb2 as pb

from conftest import REPO, TINY
from server_helpers import Requests, collect, open_msg, running_server, stub_for

SIDE = 28  # the smallest input: 2 x 2 patches of the tiny model


def raw_frames(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (SIDE, SIDE, 3), dtype=np.uint8) for _ in range(min(n, 16))]


def raw_message(rgb: np.ndarray, seq: int) -> pb.ClientMessage:
    return pb.ClientMessage(frame=pb.Frame(sequence_number=seq, raw=pb.RawImage(data=rgb.tobytes(), width=SIDE,
                                                                                height=SIDE)))


def vm_rss_bytes(pid: int) -> int:
    """The resident set of process `pid` (Linux /proc), in bytes."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


SOAK_FRAMES = 10_000
SOAK_SESSIONS = 8  # batched together (one batch of 8 per step), so 10,000 frames fit in CI's time
WARM_UP_FRAMES = 2_000  # caches at their bound (28 frames of 9 tokens), allocator pools and gRPC buffers settled
RSS_PERIOD_S = 0.25
RSS_TOLERANCE = 0.05
# The lower bound is checked on the peaks of windows of 8 samples (2 s): between two samples the resident set
# dips by what the allocator returns when the batches the worker forms are smaller. Sampled beside another test
# process: single samples down to 6 % below the median, 2 s peaks within 2.3 %.
DIP_WINDOW = 8
TEARDOWN_MARGIN = 50  # frames per session before its end at which the steady-state window closes (4 %)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_10000_frame_soak_keeps_server_memory_flat(tmp_path):
    """10,000 frames through a real `xstreamvggt serve` (8 xstream sessions of 1,250 frames at once,
    L_max 256): every result in order, and the server's RSS after warm-up, while all 8 still stream, at most
    5 % above its median and its 2 s peaks at most 5 % below theirs."""
    from xstreamvggt_client import CacheRequest, SessionConfig
    from xstreamvggt_client.sync_client import XStreamClient
    from xstreamvggt_server.launcher import ServerProcess

    frames = raw_frames(SOAK_FRAMES)
    per_session = SOAK_FRAMES // SOAK_SESSIONS
    with ServerProcess.start(["--model-config", str(TINY / "config.json"), "--weights",
                              str(TINY / "weights.safetensors"), "--metrics-port", "off", "--device", "cpu",
                              "--torch-threads", "1", "--cache", "xstream", "--cache-tokens", "256",
                              "--max-sessions", str(SOAK_SESSIONS), "--max-batch-size", str(SOAK_SESSIONS),
                              "--capacity-bytes", str(6 << 30), "--max-frame-pixels", str(SIDE * SIDE * 64)],
                             timeout_s=120, cwd=REPO) as server:
        config = SessionConfig(frame_size=(SIDE, SIDE), resize="none", outputs=("camera", "depth"),
                               cache=CacheRequest(policy="xstream", max_tokens=256))
        seqs: dict[int, list[int]] = {k: [] for k in range(SOAK_SESSIONS)}
        errors: list[BaseException] = []
        samples: list[tuple[int, int, int]] = []  # (frames done, frames done by the most advanced session, RSS bytes)
        done = threading.Event()

        def session(k: int, client: XStreamClient) -> None:
            try:
                gen = (frames[(k + i) % len(frames)] for i in range(per_session))
                for r in client.stream(gen, config, timeout=540):
                    seqs[k].append(r.sequence_number)
            except BaseException as e:  # reported below
                errors.append(e)

        def sample() -> None:
            while not done.wait(RSS_PERIOD_S):
                counts = [len(v) for v in seqs.values()]
                samples.append((sum(counts), max(counts), vm_rss_bytes(server.pid)))

        with XStreamClient(server.address) as client:
            threads = [threading.Thread(target=session, args=(k, client)) for k in range(SOAK_SESSIONS)]
            sampler = threading.Thread(target=sample)
            sampler.start()
            for t in threads:
                t.start()
            for t in threads:
                t.join(560)
            done.set()
            sampler.join(10)
        assert server.proc.poll() is None  # still serving
    assert not errors, errors[:2]
    assert all(v == list(range(per_session)) for v in seqs.values())
    # The steady state: past warm-up, and while every session still streams. Once the first session has its
    # last results it ends and the server frees its cache and buffers, so RSS then falls: the teardown, not
    # the soak. Results in flight reach the client after the server has sent them, hence the margin.
    steady = [(n, rss) for n, most, rss in samples if n > WARM_UP_FRAMES and most < per_session - TEARDOWN_MARGIN]
    after = np.array([rss for _, rss in steady], dtype=np.float64)
    assert len(after) >= 20
    mid = float(np.median(after))
    spread = [(n, round(rss / mid - 1, 4)) for n, rss in steady]
    assert after.max() <= mid * (1 + RSS_TOLERANCE), spread
    peaks = np.array([after[i:i + DIP_WINDOW].max() for i in range(0, len(after) - DIP_WINDOW + 1, DIP_WINDOW)])
    assert peaks.min() >= float(np.median(peaks)) * (1 - RSS_TOLERANCE), spread
    # and no slow leak hides inside the band: the last quarter is not above the first by the tolerance
    q = len(after) // 4
    assert after[-q:].mean() <= after[:q].mean() * (1 + RSS_TOLERANCE), spread


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_64_sessions_of_50_frames_every_frame_once_in_order(model):
    sessions, frames = 64, 50
    images = raw_frames(frames, seed=1)
    with running_server(model, max_sessions=sessions, admission_queue_size=0, max_batch_size=8,
                        max_frame_pixels=SIDE * SIDE * 64) as srv:
        stub, channel = stub_for(srv)
        results: dict[int, tuple[list, grpc.StatusCode]] = {}
        opened = pb.CacheSettings(policy=pb.CACHE_POLICY_XSTREAM, max_tokens=128)

        def one(i: int) -> None:
            msgs = [open_msg(width=SIDE, height=SIDE, cache=opened, outputs=[pb.OUTPUT_CAMERA])]
            msgs += [raw_message(images[s % len(images)], s) for s in range(frames)]
            msgs.append(pb.ClientMessage(close=pb.SessionClose()))
            results[i] = collect(stub.Stream(iter(msgs), timeout=240))

        threads = [threading.Thread(target=one, args=(i,)) for i in range(sessions)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(260)
        channel.close()
        assert len(results) == sessions
        for i, (msgs, code) in results.items():
            assert code == grpc.StatusCode.OK, (i, msgs[-1] if msgs else None)
            kinds = [m.WhichOneof("kind") for m in msgs]
            assert kinds == ["accepted"] + ["result"] * frames + ["status"], (i, kinds)
            assert [m.result.sequence_number for m in msgs[1:-1]] == list(range(frames))
            st = msgs[-1].status
            assert (st.reason, st.frames_received, st.frames_processed, st.frames_dropped) == \
                (pb.END_REASON_CLIENT_END, frames, frames, 0)
        assert srv.admission.ledger.reserved == 0


def wait_for(predicate, timeout_s: float = 30.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_1000_open_cancel_calls_leave_every_gauge_at_zero(model):
    """1,000 streams opened and cancelled by 4 clients at once, in three ways: cancelled right
    after SessionAccepted, after one frame, and before the open was even sent."""
    from xstreamvggt_server.status import retry_after_seconds

    calls, workers = 1000, 4
    image = raw_frames(1)[0]
    # Room for the churn: a cancel reaches the server a moment after the client moved on, so a few
    # more streams than the 4 clients hold may still be open there; a refusal then is honest (with
    # RetryInfo), but should stay rare.
    with running_server(model, max_sessions=16, admission_queue_size=4, open_timeout_s=5.0, grpc_threads=72,
                        max_unopened_streams=32, max_frame_pixels=SIDE * SIDE * 64) as srv:
        stub, channel = stub_for(srv)
        accepted = [0] * workers
        refused: list[str] = []

        def churn(w: int) -> None:
            for i in range(w, calls, workers):
                req = Requests()
                call = stub.Stream(req, timeout=30)
                way = i % 3
                if way == 2:  # cancelled before anything was sent: an unopened stream
                    time.sleep(0.002)
                    call.cancel()
                    req.close()
                    continue
                req.put(open_msg(width=SIDE, height=SIDE, max_frames=4))
                try:
                    first = next(call)
                except grpc.RpcError as e:
                    assert e.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and retry_after_seconds(e), e
                    refused.append(f"{e.code()}: {e.details()}")
                    req.close()
                    continue
                accepted[w] += first.WhichOneof("kind") == "accepted"
                if way == 1:
                    req.put(raw_message(image, 0))
                call.cancel()
                req.close()

        threads = [threading.Thread(target=churn, args=(w,)) for w in range(workers)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(280)
        opened = calls - len(range(2, calls, 3))
        assert sum(accepted) + len(refused) == opened and len(refused) <= opened // 20, refused[:3]

        def gauges() -> dict[str, int]:
            info = stub.GetServerInfo(pb.GetServerInfoRequest(), timeout=10)
            return {"sessions_active": info.sessions_active, "reserved_bytes": info.reserved_bytes,
                    "registry": len(srv.registry), "admission_queue": info.admission_queue_length,
                    "unopened_streams": srv.service._unopened, "stream_slots": srv.stream_slots.in_flight,
                    "decode_slots": srv.decode_pool.stats.in_use, "pending_frames": srv.registry.pending_frames()}

        wait_for(lambda: not any(gauges().values()))
        assert gauges() == dict.fromkeys(gauges(), 0)
        # and the server still serves a full session afterwards
        msgs, code = collect(stub.Stream(iter([open_msg(width=SIDE, height=SIDE, max_frames=2),
                                               raw_message(image, 0), pb.ClientMessage(close=pb.SessionClose())]),
                                         timeout=60))
        channel.close()
        assert code == grpc.StatusCode.OK and [m.WhichOneof("kind") for m in msgs] == ["accepted", "result", "status"]
