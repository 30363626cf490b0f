"""Foxglove live view and recording (`--foxglove`): the MCAP file read back with the `mcap` reader and
its embedded protobuf schemas, and the live WebSocket server spoken to as Foxglove does."""

from __future__ import annotations

import base64
import json
import struct
import time

import numpy as np
import pytest

from foxglove_helpers import WebSocketClient, message_class, read_mcap

pytest.importorskip("foxglove")

TOPICS = {"/xstreamvggt/points": "foxglove.PointCloud", "/tf": "foxglove.FrameTransforms",
          "/xstreamvggt/image": "foxglove.RawImage", "/xstreamvggt/depth": "foxglove.RawImage",
          "/xstreamvggt/camera_info": "foxglove.CameraCalibration"}


def _cameras():
    """Camera 0 at the world origin; camera 1 one unit to its right (OpenCV +x), both looking along +z."""
    ext = np.zeros((2, 3, 4))
    ext[:, :, :3] = np.eye(3)
    ext[1, 0, 3] = -1.0  # camera-from-world t = -R c with c = (1, 0, 0)
    K = np.array([[40.0, 0, 8], [0, 40, 6], [0, 0, 1]])
    return ext, K


def _cloud(msg) -> np.ndarray:
    rec = np.frombuffer(msg.data, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgba", "u1", 4)])
    return np.stack([rec["x"], rec["y"], rec["z"]], 1), rec["rgba"]


def test_the_mcap_file_reads_back_with_frames_stamps_and_axes(tmp_path):
    pytest.importorskip("mcap")
    from xstreamvggt_client.sinks.foxglove_sink import FoxgloveSink

    ext, K = _cameras()
    H, W = 12, 16
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (2, H, W, 3), dtype=np.uint8)
    depth = rng.uniform(1, 3, (2, H, W)).astype(np.float32)
    valid = depth > 1.5
    # frame 0: straight ahead of camera 0 (5 m) and 1 m above it; frame 1: one more point
    points = [np.array([[0.0, 0, 5], [0, -1, 5]], np.float32), np.array([[2.0, 0, 4]], np.float32)]
    colors = [np.array([[255, 0, 0], [0, 255, 0]], np.uint8), np.array([[0, 0, 255]], np.uint8)]
    t0 = 1_765_000_000.25  # Unix seconds
    path = tmp_path / "view.mcap"
    with FoxgloveSink(None, path, voxel_size=0.0) as sink:
        assert sink.port is None
        for i in range(2):
            sink.log_frame(t0 + 0.5 * i, ext[i], K, depth[i], points[i], colors[i], image=images[i],
                           depth_valid=valid[i])
    with pytest.raises(FileExistsError):
        FoxgloveSink(None, path)

    messages = read_mcap(path)
    assert {(topic, schema) for topic, schema, _, _ in messages} == set(TOPICS.items())
    by_topic: dict[str, list] = {}
    for topic, _, log_time, msg in messages:
        by_topic.setdefault(topic, []).append((log_time, msg))
    stamps = [int(round((t0 + 0.5 * i) * 1e9)) for i in range(2)]
    for topic, items in by_topic.items():
        assert [t for t, _ in items] == stamps, topic  # log time = the source's Unix time
    for topic in ("/xstreamvggt/points", "/xstreamvggt/image", "/xstreamvggt/depth", "/xstreamvggt/camera_info"):
        for (t, msg), frame in zip(by_topic[topic], ("world" if "points" in topic else "camera_optical_frame",) * 2):
            assert msg.frame_id == frame and msg.timestamp.seconds * 10**9 + msg.timestamp.nanos == t, topic

    # accumulated cloud in REP 103 axes: ahead -> +x, up -> +z, right -> -y
    (_, first), (_, second) = by_topic["/xstreamvggt/points"]
    xyz0, rgba0 = _cloud(first)
    np.testing.assert_allclose(xyz0, [[5, 0, 0], [5, 0, 1]])
    np.testing.assert_array_equal(rgba0, [[255, 0, 0, 255], [0, 255, 0, 255]])
    xyz1, _ = _cloud(second)
    np.testing.assert_allclose(xyz1, [[5, 0, 0], [5, 0, 1], [4, -2, 0]])  # every frame's points so far

    for i, (_, msg) in enumerate(by_topic["/tf"]):
        (tf,) = msg.transforms
        assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "camera_optical_frame")
        np.testing.assert_allclose([tf.translation.x, tf.translation.y, tf.translation.z], [0, -i, 0], atol=1e-12)
        # the optical frame (z forward, x right, y down) expressed in world (x forward, y left, z up)
        q = [tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w]
        # the usual ROS body -> optical rotation (rpy -90°, 0, -90°)
        np.testing.assert_allclose(q, [-0.5, 0.5, -0.5, 0.5], atol=1e-12)
    for i, (_, msg) in enumerate(by_topic["/xstreamvggt/depth"]):
        assert (msg.encoding, msg.width, msg.height, msg.step) == ("32FC1", W, H, 4 * W)
        np.testing.assert_array_equal(np.frombuffer(msg.data, "<f4").reshape(H, W), np.where(valid[i], depth[i], 0))
    for i, (_, msg) in enumerate(by_topic["/xstreamvggt/image"]):
        assert (msg.encoding, msg.step) == ("rgb8", 3 * W)
        np.testing.assert_array_equal(np.frombuffer(msg.data, np.uint8).reshape(H, W, 3), images[i])
    (_, info), _ = by_topic["/xstreamvggt/camera_info"]
    assert (info.width, info.height) == (W, H)
    np.testing.assert_allclose(np.reshape(info.K, (3, 3)), K)


def test_the_live_server_advertises_and_publishes_the_topics():
    from xstreamvggt_client.sinks.foxglove_sink import FoxgloveSink

    ext, K = _cameras()
    with FoxgloveSink("127.0.0.1:0", None, voxel_size=0.0) as sink:
        assert sink.port and sink.port > 0
        ws = WebSocketClient(sink.port)
        try:
            assert ws.handshake.startswith("HTTP/1.1 101")
            channels: dict[str, dict] = {}
            while not channels:
                opcode, data = ws.receive()
                msg = json.loads(data)
                if msg["op"] == "advertise":
                    channels = {c["topic"]: c for c in msg["channels"]}
            assert {t: c["schemaName"] for t, c in channels.items()} == TOPICS
            points = channels["/xstreamvggt/points"]
            ws.send_json({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": points["id"]}]})
            stamp = time.time()
            received = None
            for _ in range(50):  # the subscription takes effect asynchronously: log until data arrives
                sink.log_frame(stamp, ext[0], K, np.ones((12, 16), np.float32), np.array([[0.0, 0, 5]]),
                               np.array([[1, 2, 3]], np.uint8))
                ws.sock.settimeout(0.2)
                try:
                    while True:
                        opcode, data = ws.receive()
                        if opcode == 2:
                            received = data
                            break
                except TimeoutError:
                    continue
                break
            assert received is not None, "no message data for the subscription"
            assert received[0] == 1  # binary opcode "message data"
            sub_id, log_time = struct.unpack("<IQ", received[1:13])
            assert sub_id == 7 and abs(log_time - stamp * 1e9) < 60e9  # the frame's stamp (+1 ns per repeat)
            cls = message_class(points["schemaName"], base64.b64decode(points["schema"]))
            cloud = cls.FromString(received[13:])
            assert cloud.frame_id == "world"
            np.testing.assert_allclose(_cloud(cloud)[0][0], [5, 0, 0])
        finally:
            ws.close()
        with pytest.raises(RuntimeError, match=f"--foxglove 127.0.0.1:{sink.port}: cannot start"):
            FoxgloveSink(f"127.0.0.1:{sink.port}", None)  # the port is taken: one clear message


def test_a_bad_address_is_one_clear_line(tmp_path, capsys):
    from xstreamvggt_client.cli import main
    from xstreamvggt_client.sinks.foxglove_sink import parse_address

    from conftest import EXAMPLE_BUILDING

    assert parse_address("0.0.0.0:9000") == ("0.0.0.0", 9000) and parse_address("8765") == ("127.0.0.1", 8765)
    assert main(["stream", str(EXAMPLE_BUILDING), "--out", str(tmp_path / "o"), "--foxglove", "host:http"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--foxglove wants HOST:PORT" in err and "Traceback" not in err
