"""End to end: `xstreamvggt serve` (tiny reference model) on loopback, driven by `xstreamvggt stream`
and `xstreamvggt bench-client`; every output format is read back and checked."""

from __future__ import annotations

import json
import signal
import threading
import time

import numpy as np
import pytest
from PIL import Image

from xstreamvggt.cli import main as cli
from xstreamvggt_server.launcher import ServerProcess

from conftest import EXAMPLE_BUILDING, REPO, TINY, make_test_certificates

pytestmark = pytest.mark.slow  # a real `xstreamvggt serve` process

SIZE = 126  # model input width for the photos: 126 x 98 keeps the CPU run short


def start_server(*extra: str, timeout: float = 120.0) -> ServerProcess:
    """`xstreamvggt serve` with the tiny reference model on a free loopback port, once it is ready."""
    return ServerProcess.start(["--model-config", str(TINY / "config.json"), "--weights", str(TINY / "weights.safetensors"),
                                "--metrics-port", "off", "--device", "cpu", "--capacity-bytes", str(4 << 30), *extra],
                               timeout_s=timeout, cwd=REPO)


@pytest.fixture(scope="module")
def server():
    with start_server() as proc:
        yield proc.address


@pytest.fixture(scope="module")
def building_run(server, tmp_path_factory):
    out = tmp_path_factory.mktemp("building")
    rc = cli(["stream", str(EXAMPLE_BUILDING), "--server", server, "--out", str(out / "run"), "--size", str(SIZE),
              "--conf-percentile", "20", "--voxel-size", "0.05", "--rerun", str(out / "run.rrd"),
              "--rosbag", str(out / "bag"), "--no-progress"])
    assert rc == 0
    return out


def _expected_cloud_size(arrays, percentile: float, voxel: float) -> int:
    conf, pts = arrays["world_points_conf"].astype(np.float64), arrays["world_points"].astype(np.float64)
    keep = conf >= np.percentile(conf, percentile)
    keep &= np.isfinite(pts).all(-1)
    return len({tuple(c) for c in np.floor(pts[keep] / voxel).astype(np.int64)})


def test_building_point_clouds_load_with_trimesh(building_run):
    trimesh = pytest.importorskip("trimesh")
    run = building_run / "run"
    arrays = np.load(run / "results.npz")
    expected = _expected_cloud_size(arrays, 20, 0.05)
    assert expected > 100
    ply = trimesh.load(run / "scene.ply")
    assert isinstance(ply, trimesh.PointCloud) and len(ply.vertices) == expected
    glb = trimesh.load(run / "scene.glb")
    (geom,) = glb.geometry.values()
    assert isinstance(geom, trimesh.PointCloud) and len(geom.vertices) == expected
    np.testing.assert_allclose(np.sort(geom.vertices[:, 0]), np.sort(ply.vertices[:, 0]))
    # scene.glb is in glTF axes (y up, z towards the viewer), scene.ply in the model's OpenCV axes
    np.testing.assert_allclose(np.sort(geom.vertices[:, 1]), np.sort(-np.asarray(ply.vertices[:, 1])), rtol=1e-6)
    np.testing.assert_allclose(np.sort(geom.vertices[:, 2]), np.sort(-np.asarray(ply.vertices[:, 2])), rtol=1e-6)
    assert np.asarray(ply.colors).shape == (expected, 4)


def test_building_results_npz_matches_reconstruct_layout(building_run):
    arrays = np.load(building_run / "run" / "results.npz")
    S, H, W = 9, 98, SIZE
    shapes = {"depth": (S, H, W, 1), "depth_conf": (S, H, W), "world_points": (S, H, W, 3),
              "world_points_conf": (S, H, W), "pose_enc": (S, 9), "extrinsic": (S, 3, 4), "intrinsic": (S, 3, 3),
              "images": (S, 3, H, W), "cache_bytes": (S,)}
    for k, shape in shapes.items():
        assert arrays[k].shape == shape, k
    assert arrays["depth"].dtype == np.float32
    assert arrays["cache_len_global"].shape[0] == S and arrays["cache_len_camera"].shape[0] == S
    # Colours come from the same resize as the server's: the photos at 126 x 98.
    from xstreamvggt.preprocess import preprocess_image

    img, _ = preprocess_image(Image.open(EXAMPLE_BUILDING / "4.jpg").convert("RGB"), target=SIZE, mode="crop")
    np.testing.assert_allclose(arrays["images"][4], img.numpy(), atol=1e-6)


def test_building_trajectory_and_colmap(building_run):
    from xstreamvggt_client.sinks.colmap import read_colmap_text

    run = building_run / "run"
    arrays = np.load(run / "results.npz")
    lines = (run / "trajectory.txt").read_text().splitlines()
    assert len(lines) == 9
    rows = np.array([[float(v) for v in ln.split()] for ln in lines])
    assert rows.shape == (9, 8)
    np.testing.assert_allclose(np.linalg.norm(rows[:, 4:], axis=1), 1.0, atol=1e-6)
    assert (np.diff(rows[:, 0]) > 0).all()
    E = arrays["extrinsic"].astype(np.float64)
    centres = -np.einsum("sji,sj->si", E[:, :, :3], E[:, :, 3])
    np.testing.assert_allclose(rows[:, 1:4], centres, rtol=1e-4, atol=1e-4)

    model = read_colmap_text(run / "colmap")
    assert len(model["cameras"]) == 9 and len(model["images"]) == 9
    assert all(c[:3] == ("PINHOLE", SIZE, 98) for c in model["cameras"].values())
    assert len(model["points"]) == _expected_cloud_size(arrays, 20, 0.05)
    names = [im[3] for im in model["images"].values()]
    assert names == [f"{i}.png" for i in range(9)]
    assert all((run / "colmap" / "images" / n).is_file() for n in names)
    for img_id, (q, t, cam, name, xys, ids) in model["images"].items():
        np.testing.assert_allclose(t, E[img_id - 1, :, 3], rtol=1e-5, atol=1e-5)


def test_building_depth_pngs(building_run):
    run = building_run / "run"
    arrays = np.load(run / "results.npz")
    pngs = sorted((run / "depth").glob("*.png"))
    assert [p.name for p in pngs] == [f"{i}.png" for i in range(9)]
    conf = arrays["depth_conf"].astype(np.float64)  # the sinks compare in float64 (confidence_mask)
    valid = conf >= np.percentile(conf, 20)
    for i in range(9):
        im = Image.open(run / "depth" / f"{i}.png")
        assert im.size == (SIZE, 98)
        mm = np.asarray(im).astype(np.int64)
        d = arrays["depth"][i, ..., 0].astype(np.float64)
        ok = valid[i] & (np.rint(d * 1000) <= 65535) & (np.rint(d * 1000) > 0)
        np.testing.assert_array_equal(mm[ok], np.rint(d[ok] * 1000))
        assert (mm[~ok] == 0).all()
        np.testing.assert_array_equal(np.load(run / "depth" / f"{i}.npy"), arrays["depth"][i, ..., 0])


def test_building_summary(building_run):
    s = json.loads((building_run / "run" / "summary.json").read_text())
    assert s["frames"] == 9 and s["frames_sent"] == 9 and s["frames_dropped"] == 0
    assert s["fps"] > 0 and s["refusals"] == 0 and s["retries"] == 0
    assert s["latency_ms"]["p50"] <= s["latency_ms"]["p95"] <= s["latency_ms"]["p99"]
    assert s["granted_budget_bytes"] >= s["cache_budget_bytes"] > 0
    assert 0 < s["peak_cache_bytes"] <= s["cache_budget_bytes"]
    assert s["input_size"] == [98, SIZE] and s["end"]["reason"] == "client_end"


def test_building_rerun_and_rosbag(building_run):
    rr = pytest.importorskip("rerun")
    pytest.importorskip("rosbags")
    from rosbags.rosbag2 import Reader

    rows: dict[str, int] = {}
    for chunk in rr.chunk.RrdReader(building_run / "run.rrd").stream().to_chunks():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    assert rows["/world/camera"] == rows["/world/points"] == rows["/world/camera/image/depth"] == 9
    with Reader(building_run / "bag") as reader:
        counts = {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
    assert counts["/xstreamvggt/points"] == ("sensor_msgs/msg/PointCloud2", 9)
    assert counts["/xstreamvggt/depth"] == ("sensor_msgs/msg/Image", 9)
    assert counts["/xstreamvggt/camera_info"] == ("sensor_msgs/msg/CameraInfo", 9)
    assert counts["/tf"] == ("tf2_msgs/msg/TFMessage", 9)


def test_tiny_reference_inputs_reproduce_outputs_full(server, tmp_path):
    rc = cli(["stream", str(TINY / "inputs.npz"), "--server", server, "--out", str(tmp_path), "--cache", "full",
              "--kv-bits", "16", "--precision", "float32", "--no-progress"])
    assert rc == 0
    got = np.load(tmp_path / "results.npz")
    ref = np.load(TINY / "outputs_full.npz")
    for k in ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc"):
        assert got[k].dtype == np.float32 and got[k].shape == ref[k].shape, k
        err = np.abs(got[k].astype(np.float64) - ref[k]).max()
        assert err <= 1e-5 * np.abs(ref[k]).max(), (k, err)
    for k in ("cache_len_global", "cache_len_camera"):
        np.testing.assert_array_equal(got[k], ref[k])
    np.testing.assert_array_equal(got["images"], np.load(TINY / "inputs.npz")["images"])


def test_float16_precision_halves_the_arrays(server, tmp_path):
    rc = cli(["stream", str(TINY / "inputs.npz"), "--server", server, "--out", str(tmp_path), "--cache", "full",
              "--kv-bits", "16", "--precision", "float16", "--max-frames", "3", "--no-progress"])
    assert rc == 0
    got = np.load(tmp_path / "results.npz")
    ref = np.load(TINY / "outputs_full.npz")
    assert got["depth"].dtype == np.float16 and got["world_points"].dtype == np.float16
    assert got["extrinsic"].dtype == np.float32
    np.testing.assert_allclose(got["depth"].astype(np.float32), ref["depth"][:3], rtol=2e-3, atol=1e-3)
    assert json.loads((tmp_path / "summary.json").read_text())["precision"] == "float16"


def test_bench_client_every_frame_once_in_order(server, tmp_path, capsys):
    report = tmp_path / "bench.json"
    rc = cli(["bench-client", "--server", server, "--sessions", "3", "--frames", "4", "--frame-size", "70x98",
              "--resize", "none", "--fps", "20", "--json", str(report)])
    assert rc == 0
    rep = json.loads(report.read_text())
    assert rep["all_frames_once_in_order"] and rep["sessions_complete"] == 3
    assert [s["received"] for s in rep["per_session"]] == [4, 4, 4]
    assert rep["frames_received"] == 12 and rep["aggregate_fps"] > 0
    assert "every frame once, in order | yes" in capsys.readouterr().out


def test_refused_session_is_admitted_after_retry_hint(tmp_path):
    """With room for one session, a second is refused with RetryInfo and gets in once the first closes."""
    from xstreamvggt_client import RetryPolicy, SessionConfig, XStreamClient
    from xstreamvggt_client.errors import AdmissionRefused

    proc = start_server("--max-sessions", "1", "--retry-after", "0.3")
    address = proc.address
    try:
        frame = np.zeros((70, 98, 3), np.uint8)
        cfg = SessionConfig(frame_size=(70, 98), resize="none")
        with XStreamClient(address, retry=RetryPolicy(max_attempts=1)) as c1, \
                XStreamClient(address, retry=RetryPolicy(max_attempts=20, max_backoff_s=1.0, jitter=0.0)) as c2:
            first = c1.open_session(cfg)
            first.send(frame)
            with pytest.raises(AdmissionRefused) as info:
                c1.open_session(cfg)
            assert info.value.retry_after == pytest.approx(0.3)
            box: dict = {}

            def second():
                with c2.open_session(cfg) as s:
                    box["results"] = list(s.stream([frame, frame]))
                    box["stats"] = s.stats

            t = threading.Thread(target=second)
            t.start()
            time.sleep(1.0)  # the second client is being refused and retrying meanwhile
            first.close()
            assert [r.sequence_number for r in first.results()] == [0]
            t.join(60)
            assert [r.sequence_number for r in box["results"]] == [0, 1]
            assert box["stats"].open.refusals >= 2 and box["stats"].open.retries == box["stats"].open.refusals
            assert all(h == pytest.approx(0.3) for h in box["stats"].open.retry_hints_s)
    finally:
        proc.stop()


def test_stream_over_mutual_tls_with_bearer_token(tmp_path, capsys):
    certs = make_test_certificates(tmp_path)
    (certs / "token").write_text("tok-123\n")
    proc = start_server("--tls-cert", str(certs / "server.pem"), "--tls-key", str(certs / "server.key"),
                                 "--tls-client-ca", str(certs / "ca.pem"), "--auth-token", "tok-123")
    target = f"localhost:{proc.port}"
    tls = ["--tls-ca", str(certs / "ca.pem"), "--tls-cert", str(certs / "client.pem"), "--tls-key",
           str(certs / "client.key")]
    base = ["stream", str(TINY / "inputs.npz"), "--server", target, "--max-frames", "2", "--no-progress",
            "--retries", "1"]
    try:
        assert cli([*base, "--out", str(tmp_path / "ok"), *tls, "--token-file", str(certs / "token")]) == 0
        assert json.loads((tmp_path / "ok" / "summary.json").read_text())["frames"] == 2
        capsys.readouterr()
        assert cli([*base, "--out", str(tmp_path / "no_token"), *tls]) == 2
        assert "UNAUTHENTICATED" in capsys.readouterr().err
        assert cli([*base, "--out", str(tmp_path / "no_tls"), "--token", "tok-123"]) == 2
        assert "UNAVAILABLE" in capsys.readouterr().err
    finally:
        proc.stop()


def test_sigterm_drain_ends_the_stream_with_complete_results():
    from xstreamvggt_client import SessionConfig, SessionDrained, XStreamClient
    from xstreamvggt_client.sources import paced

    proc = start_server("--drain-grace", "2")
    address = proc.address
    frames = [np.full((70, 98, 3), i, np.uint8) for i in range(100)]
    got, sessions = [], []
    try:
        with XStreamClient(address) as client:
            with pytest.raises(SessionDrained):
                for r in client.stream(paced(frames, 10), SessionConfig(resize="none"), session_out=sessions):
                    got.append(r.sequence_number)
                    if len(got) == 3:
                        proc.send_signal(signal.SIGTERM)
        end = sessions[0].end
        assert end.reason == "drain" and end.frames_processed == len(got)
        assert got == list(range(len(got))) and 3 <= len(got) < 100  # in order, none missing, cut short
        proc.wait(30)  # it exits after the drain (its exit status is the server tests' concern)
    finally:
        proc.stop(signal.SIGKILL)


def test_preview_renders_a_png(building_run, tmp_path):
    from xstreamvggt_client.preview import render_preview

    png = render_preview(building_run / "run", tmp_path / "preview.png", frame=4, max_points=5000)
    im = Image.open(png)
    assert im.format == "PNG" and im.size[0] > 1000 and im.size[1] > 300
    assert np.asarray(im.convert("L")).std() > 10  # not a blank canvas


@pytest.mark.timeout(120)
def test_errors_on_the_client_side_free_the_server_session_at_once(model):
    """A bad first frame, a loop left early, an exception in a `with` block, a failing frame source: none
    leaves a resumable session detached on the server for its resume window (17 bad calls locked a
    16-session server out for 30 s). They end it there at once (SessionClose.abandon)."""
    import time

    from xstreamvggt_client import CacheRequest, SessionConfig, XStreamClient

    from server_helpers import running_server, tiny_frames

    frames = [np.ascontiguousarray(f.transpose(1, 2, 0)) for f in tiny_frames()]
    cfg = SessionConfig(cache=CacheRequest(policy="xstream", max_tokens=64, kv_bits=4, group_size=16),
                        precision="float32", resize="none", frame_size=frames[0].shape[:2])
    with running_server(model, max_sessions=2, resume_window_s=30.0) as srv:

        def settled() -> int:  # sessions the server still holds once the client's calls are over
            deadline = time.monotonic() + 10
            while len(srv.registry) and time.monotonic() < deadline:
                time.sleep(0.02)
            return len(srv.registry)

        with XStreamClient(f"127.0.0.1:{srv.port}") as client:
            for _ in range(3):  # more than --max-sessions: a held slot would refuse the next
                with pytest.raises(ValueError, match="RGB"):
                    list(client.stream([np.zeros((64, 64), np.uint8)], cfg))
            for _ in range(3):
                for _r in client.stream(frames, cfg):
                    break
                assert settled() == 0
            for _ in range(3):
                with pytest.raises(RuntimeError, match="in the with block"):
                    with client.open_session(cfg) as session:
                        session.send(frames[0])
                        raise RuntimeError("in the with block")
                assert settled() == 0

            def camera():
                yield frames[0]
                raise RuntimeError("camera unplugged")

            for _ in range(3):
                with pytest.raises(RuntimeError, match="camera unplugged"):
                    list(client.stream(camera(), cfg))
                assert settled() == 0
            assert len(list(client.stream(frames, cfg))) == len(frames)  # the server still has room
        assert srv.metrics.sessions_detached._value.get() == 0


@pytest.mark.timeout(120)
def test_asyncio_client_errors_free_the_server_session_and_raise_the_real_error(model):
    """The asyncio client: the same paths as the blocking one end the session on the server at once, and
    the caller gets the real error (a bare asyncio.CancelledError came out of a failing frame source, of a
    bad first frame and of results() after cancel(), as if the caller's own task had been cancelled)."""
    import asyncio
    import time

    from xstreamvggt_client import AsyncXStreamClient, CacheRequest, SessionConfig, SessionEnded

    from server_helpers import running_server, tiny_frames

    frames = [np.ascontiguousarray(f.transpose(1, 2, 0)) for f in tiny_frames()]
    cfg = SessionConfig(cache=CacheRequest(policy="xstream", max_tokens=64, kv_bits=4, group_size=16),
                        precision="float32", resize="none", frame_size=frames[0].shape[:2])

    async def camera():
        yield frames[0]
        raise RuntimeError("camera unplugged")

    with running_server(model, max_sessions=2, resume_window_s=30.0) as srv:

        def settled() -> int:
            deadline = time.monotonic() + 10
            while len(srv.registry) and time.monotonic() < deadline:
                time.sleep(0.02)
            return len(srv.registry)

        async def main():
            async with AsyncXStreamClient(f"127.0.0.1:{srv.port}") as client:
                for _ in range(3):
                    with pytest.raises(ValueError, match="RGB"):
                        [r async for r in client.stream([np.zeros((64, 64), np.uint8)], cfg)]
                for _ in range(3):
                    async for _r in client.stream(frames, cfg):
                        break
                    assert await asyncio.to_thread(settled) == 0
                for _ in range(3):
                    with pytest.raises(RuntimeError, match="camera unplugged"):
                        [r async for r in client.stream(camera(), cfg)]
                    assert await asyncio.to_thread(settled) == 0
                for _ in range(3):
                    with pytest.raises(RuntimeError, match="in the with block"):
                        async with client.open_session(cfg) as session:
                            await session.send(frames[0])
                            raise RuntimeError("in the with block")
                    assert await asyncio.to_thread(settled) == 0
                async with client.open_session(cfg) as session:
                    await session.send(frames[0])
                    session.cancel()
                    with pytest.raises(SessionEnded, match="cancelled"):
                        [r async for r in session.results()]
                return len([r async for r in client.stream(frames, cfg)])

        assert asyncio.run(main()) == len(frames)


@pytest.mark.timeout(120)
def test_asyncio_opens_refused_at_the_stream_start_are_retried(model):
    """A burst of asyncio opens against --max-unopened-streams 1: the refusals (RESOURCE_EXHAUSTED before the
    server reads the SessionOpen) that grpc.aio reports as INTERNAL "Internal error from Core" are retried,
    not raised as a final SessionEnded."""
    import asyncio

    from xstreamvggt_client import AsyncXStreamClient, CacheRequest, RetryPolicy, SessionConfig

    from server_helpers import running_server

    cfg = SessionConfig(cache=CacheRequest(policy="xstream", max_tokens=64, kv_bits=4, group_size=16),
                        precision="float32", resize="none", frame_size=(70, 98))
    patient = RetryPolicy(max_attempts=100, initial_backoff_s=0.005, max_backoff_s=0.05)
    with running_server(model, max_unopened_streams=1, max_sessions=64) as srv:

        async def one(client) -> str:
            try:
                async with client.open_session(cfg):
                    return "opened"
            except Exception as e:  # what the caller would get
                return f"{type(e).__name__}: {e}"

        async def main():
            outcomes = []
            for _ in range(3):
                async with AsyncXStreamClient(f"127.0.0.1:{srv.port}", retry=patient) as client:
                    outcomes += await asyncio.gather(*[one(client) for _ in range(30)])
            return outcomes

        outcomes = asyncio.run(main())
        refused = srv.metrics.admission_rejections.labels(reason="unopened")._value.get()
    assert refused > 0  # the burst did meet the cap: the path under test ran
    assert outcomes == ["opened"] * 90, sorted(set(outcomes))
