"""ROS 2 output follows ROS conventions: REP 103 `world` with the camera optical frame (OpenCV axes)
as its child, stamps from the source's time (never 1970), standard message types. Read back with
`rosbags`; the end-to-end test streams the photos through a real server with `--rosbag` and
`--foxglove` and checks that both files carry the same frames, stamps and poses."""

from __future__ import annotations

import time

import numpy as np
import pytest

from conftest import EXAMPLE_BUILDING, REPO, TINY
from foxglove_helpers import read_mcap

pytest.importorskip("rosbags")

Y2020 = 1_577_836_800  # 2020-01-01T00:00:00Z, Unix seconds


def _read_bag(path):
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    out: dict[str, list] = {}
    with Reader(path) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        for conn, stamp, raw in reader.messages():
            out.setdefault(conn.topic, []).append((stamp, ts.deserialize_cdr(raw, conn.msgtype)))
    return types, out


def _rotate(q, v):
    """Rotate vector v by unit quaternion q = (x, y, z, w)."""
    x, y, z, w = q
    u = np.array([x, y, z])
    return v + 2 * np.cross(u, np.cross(u, v) + w * v)


def test_folder_stamps_are_now_plus_the_frame_period():
    from xstreamvggt_client.sources import open_source

    before = time.time()
    source = open_source(str(EXAMPLE_BUILDING), fps=4)
    frames = list(source)
    stamps = [source.unix_time(f.timestamp) for f in frames]
    assert before <= stamps[0] <= time.time()  # the first frame is stamped when it is read, not at 1970
    np.testing.assert_allclose(np.diff(stamps), 0.25)


def test_world_is_rep103_with_the_optical_frame_as_child(tmp_path):
    from xstreamvggt_client.sinks.rosbag_sink import RosbagSink

    # camera 0 at the origin; camera 1 one unit to its right, turned 90° to its left (looking along -x_cv)
    ext = np.zeros((2, 3, 4))
    ext[0, :, :3] = np.eye(3)
    R1_wc = np.array([[0.0, 0, -1], [0, 1, 0], [1, 0, 0]])  # camera-to-world: its z (forward) is world -x
    c1 = np.array([1.0, 0, 0])
    ext[1, :, :3], ext[1, :, 3] = R1_wc.T, -R1_wc.T @ c1
    K = np.array([[40.0, 0, 8], [0, 40, 6], [0, 0, 1]])
    ahead, above = np.array([0.0, 0, 5]), np.array([0.0, -1, 5])  # OpenCV: forward 5 m; 1 m up (y down)
    t0 = 1_765_000_000.5
    with RosbagSink(tmp_path / "bag") as sink:
        sink.log_frame(t0, ext[0], K, np.ones((12, 16)), np.stack([ahead, above]), np.zeros((2, 3), np.uint8))
        sink.log_frame(t0, ext[1], K, np.ones((12, 16)), np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    types, msgs = _read_bag(tmp_path / "bag")
    assert types == {"/xstreamvggt/points": "sensor_msgs/msg/PointCloud2", "/xstreamvggt/depth": "sensor_msgs/msg/Image",
                     "/xstreamvggt/image": "sensor_msgs/msg/Image",
                     "/xstreamvggt/camera_info": "sensor_msgs/msg/CameraInfo", "/tf": "tf2_msgs/msg/TFMessage"}
    (stamp0, cloud), _ = msgs["/xstreamvggt/points"]
    assert cloud.header.frame_id == "world"
    xyz = np.frombuffer(cloud.data.tobytes(), "<f4").reshape(-1, 4)[:, :3]
    np.testing.assert_allclose(xyz, [[5, 0, 0], [5, 0, 1]])  # straight ahead: +x; up: +z
    # stamps: the given Unix time; the repeated time gets +1 ns
    assert [s for s, _ in msgs["/tf"]] == [int(t0 * 1e9), int(t0 * 1e9) + 1] and stamp0 == int(t0 * 1e9)
    for topic in ("/xstreamvggt/depth", "/xstreamvggt/camera_info"):
        assert all(m.header.frame_id == "camera_optical_frame" for _, m in msgs[topic])
    for i, (stamp, m) in enumerate(msgs["/tf"]):
        (tf,) = m.transforms
        assert (tf.header.frame_id, tf.child_frame_id) == ("world", "camera_optical_frame")
        sec, ns = tf.header.stamp.sec, tf.header.stamp.nanosec
        assert sec * 10**9 + ns == stamp and sec > Y2020
        q = [tf.transform.rotation.x, tf.transform.rotation.y, tf.transform.rotation.z, tf.transform.rotation.w]
        t = np.array([tf.transform.translation.x, tf.transform.translation.y, tf.transform.translation.z])
        # a point 5 m in front of camera i, through tf (optical frame -> world)
        front = _rotate(q, np.array([0.0, 0, 5])) + t
        if i == 0:
            np.testing.assert_allclose(front, [5, 0, 0], atol=1e-9)
        else:  # one unit to the right of camera 0 is world -y; turned left, it looks along world +y
            np.testing.assert_allclose(t, [0, -1, 0], atol=1e-12)
            np.testing.assert_allclose(front, [0, 4, 0], atol=1e-9)
        np.testing.assert_allclose(_rotate(q, np.array([0.0, -1, 0])), [0, 0, 1], atol=1e-9)  # image up is world up


@pytest.mark.slow
def test_streamed_photos_give_the_same_frames_stamps_and_poses_in_the_bag_and_the_foxglove_mcap(tmp_path):
    pytest.importorskip("foxglove")
    pytest.importorskip("mcap")
    from xstreamvggt.cli import main as cli
    from xstreamvggt_client.geometry import OPENCV_TO_REP103
    from xstreamvggt_server.launcher import ServerProcess

    before = time.time()
    with ServerProcess.start(["--model-config", str(TINY / "config.json"), "--weights", str(TINY / "weights.safetensors"),
                              "--metrics-port", "off", "--device", "cpu"], timeout_s=120, cwd=REPO) as server:
        rc = cli(["stream", str(EXAMPLE_BUILDING), "--server", server.address, "--out", str(tmp_path / "run"),
                  "--size", "126", "--fps", "20", "--rosbag", str(tmp_path / "bag"), "--foxglove", "127.0.0.1:0",
                  "--no-progress"])
    assert rc == 0
    arrays = np.load(tmp_path / "run" / "results.npz")
    types, bag = _read_bag(tmp_path / "bag")
    fox = read_mcap(tmp_path / "run" / "foxglove.mcap")
    fox_tf = [(t, m) for topic, _, t, m in fox if topic == "/tf"]
    assert len(bag["/tf"]) == len(fox_tf) == 9
    assert {topic for topic, *_ in fox} == {"/xstreamvggt/points", "/tf", "/xstreamvggt/image", "/xstreamvggt/depth",
                                            "/xstreamvggt/camera_info"}
    bag_stamps = [s for s, _ in bag["/tf"]]
    assert bag_stamps == [t for t, _ in fox_tf]  # one clock for both
    assert before <= bag_stamps[0] / 1e9 <= time.time() and all(np.diff(bag_stamps) > 0)
    np.testing.assert_allclose(np.diff(bag_stamps) / 1e9, np.diff(arrays["timestamp"]), atol=1e-6)
    for (_, b), (_, f), E in zip(bag["/tf"], fox_tf, arrays["extrinsic"].astype(np.float64)):
        (tb,), (tf,) = b.transforms, f.transforms
        centre = -E[:, :3].T @ E[:, 3]
        want = OPENCV_TO_REP103 @ centre
        got_b = [tb.transform.translation.x, tb.transform.translation.y, tb.transform.translation.z]
        got_f = [tf.translation.x, tf.translation.y, tf.translation.z]
        np.testing.assert_allclose(got_b, want, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(got_f, got_b)
    # the live cloud accumulates: its last message has at least as many points as any single bag cloud
    fox_points = [m for topic, _, _, m in fox if topic == "/xstreamvggt/points"]
    sizes = [len(m.data) // m.point_stride for m in fox_points]
    assert sizes == sorted(sizes) and sizes[-1] >= max(c.width for _, c in bag["/xstreamvggt/points"])
