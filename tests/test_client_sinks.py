"""Sinks of the client: every file format is written, read back with an independent reader, and checked."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from xstreamvggt_client.sinks import (
    PointSet,
    read_glb_points,
    read_ply_points,
    select_points,
    voxel_downsample,
    write_colmap_text,
    write_depth_maps,
    write_glb_points,
    write_ply_points,
    write_tum_trajectory,
)
from xstreamvggt_client.sinks.colmap import read_colmap_text
from xstreamvggt_client.sinks.trajectory import read_tum_trajectory


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _cameras(S: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    ext = np.zeros((S, 3, 4))
    for i in range(S):
        ext[i, :, :3] = _random_rotation(rng) if i else np.eye(3)
        ext[i, :, 3] = rng.normal(size=3) if i else 0
    K = np.array([[60.0, 0, 24], [0, 58.0, 16], [0, 0, 1]])
    return ext, np.repeat(K[None], S, axis=0)


def _cloud(n: int = 500, seed: int = 1) -> PointSet:
    rng = np.random.default_rng(seed)
    return PointSet(
        rng.normal(size=(n, 3)).astype(np.float32),
        rng.integers(0, 256, size=(n, 3), dtype=np.uint8),
        np.zeros((n, 3), np.int32),
    )


def test_ply_loads_with_trimesh_and_holds_the_points(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    c = _cloud()
    path = write_ply_points(tmp_path / "scene.ply", c.points, c.colors)
    loaded = trimesh.load(path)
    assert isinstance(loaded, trimesh.PointCloud)
    np.testing.assert_array_equal(np.asarray(loaded.vertices, np.float32), c.points)
    np.testing.assert_array_equal(np.asarray(loaded.colors)[:, :3], c.colors)
    pts, cols = read_ply_points(path)
    np.testing.assert_array_equal(pts, c.points)
    np.testing.assert_array_equal(cols, c.colors)
    assert path.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")


def test_glb_loads_with_trimesh_as_points_with_colours(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    c = _cloud(333)
    path = write_glb_points(tmp_path / "scene.glb", c.points, c.colors)
    assert path.stat().st_size % 4 == 0
    scene = trimesh.load(path)
    geoms = list(scene.geometry.values()) if isinstance(scene, trimesh.Scene) else [scene]
    assert len(geoms) == 1 and isinstance(geoms[0], trimesh.PointCloud)
    # glTF axes (y up, z towards the viewer): OpenCV's y and z flipped
    gltf = c.points * np.array([1, -1, -1], np.float32)
    np.testing.assert_allclose(np.asarray(geoms[0].vertices), gltf, rtol=0, atol=0)
    np.testing.assert_array_equal(np.asarray(geoms[0].colors)[:, :3], c.colors)
    pts, cols = read_glb_points(path)
    np.testing.assert_array_equal(pts, c.points)
    np.testing.assert_array_equal(cols, c.colors)


def test_empty_cloud_still_writes_valid_files(tmp_path):
    empty = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
    assert read_ply_points(write_ply_points(tmp_path / "e.ply", *empty))[0].shape == (0, 3)
    assert read_glb_points(write_glb_points(tmp_path / "e.glb", *empty))[0].shape == (0, 3)


def test_select_points_filters_by_confidence_and_non_finite():
    S, H, W = 2, 4, 5
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(S, H, W, 3)).astype(np.float32)
    pts[0, 0, 0] = np.nan
    conf = rng.uniform(1, 3, size=(S, H, W))
    colors = rng.uniform(0, 1, size=(S, 3, H, W)).astype(np.float32)  # channel-first floats are accepted
    cloud = select_points(pts, conf, colors, threshold=2.0)
    expected = (conf >= 2.0) & np.isfinite(pts).all(-1)
    assert len(cloud) == expected.sum()
    f, r, c = cloud.source.T
    np.testing.assert_array_equal(cloud.points, pts[f, r, c])
    np.testing.assert_array_equal(cloud.colors, np.rint(colors[f, :, r, c] * 255).astype(np.uint8))
    # Percentile: drop the lowest half of the (finite-conf) values.
    half = select_points(pts, conf, colors, percentile=50)
    assert abs(len(half) - (np.isfinite(pts).all(-1) & (conf >= np.median(conf))).sum()) == 0


def test_voxel_downsample_averages_each_occupied_voxel():
    # Two voxels of edge 1: three points in [0,1)^3 and two in [2,3)x[0,1)^2.
    pts = np.array([[0.1, 0.2, 0.3], [0.5, 0.5, 0.5], [0.9, 0.8, 0.1], [2.2, 0.1, 0.1], [2.4, 0.3, 0.9]], np.float32)
    cols = np.array([[0, 0, 0], [30, 30, 30], [60, 60, 60], [100, 0, 0], [200, 0, 0]], np.uint8)
    src = np.arange(15, dtype=np.int32).reshape(5, 3)
    out = voxel_downsample(PointSet(pts, cols, src), 1.0)
    assert len(out) == 2
    order = np.argsort(out.points[:, 0])
    np.testing.assert_allclose(out.points[order], [pts[:3].mean(0), pts[3:].mean(0)], rtol=1e-6)
    np.testing.assert_array_equal(out.colors[order], [[30, 30, 30], [150, 0, 0]])
    np.testing.assert_array_equal(out.source[order], [src[0], src[3]])
    # A random cloud: as many points out as distinct voxel cells (counted independently).
    c = _cloud(2000)
    cells = {tuple(v) for v in np.floor(c.points / 0.5).astype(int)}
    assert len(voxel_downsample(c, 0.5)) == len(cells)
    assert voxel_downsample(c, 0.0) is c


def test_depth_png_is_16_bit_millimetres_with_zero_invalid(tmp_path):
    depth = np.array([[[0.5, 1.2344], [70.0, np.nan]], [[2.0, -1.0], [0.0004, 3.0]]], np.float32)[..., None]
    valid = np.ones((2, 2, 2), bool)
    valid[1, 1, 1] = False
    pngs = write_depth_maps(tmp_path / "depth", depth, valid)
    assert [p.name for p in pngs] == ["frame_000000.png", "frame_000001.png"]
    a = np.asarray(Image.open(pngs[0]))
    b = np.asarray(Image.open(pngs[1]))
    header = pngs[0].read_bytes()[:26]
    assert header[12:16] == b"IHDR" and header[24] == 16 and header[25] == 0  # 16-bit greyscale
    assert a.shape == (2, 2) and b.shape == (2, 2)
    np.testing.assert_array_equal(a, [[500, 1234], [0, 0]])  # > 65.535 m and NaN are invalid
    np.testing.assert_array_equal(b, [[2000, 0], [0, 0]])  # negative, < 0.5 mm, masked
    np.testing.assert_array_equal(np.load(tmp_path / "depth" / "frame_000000.npy"), depth[0, ..., 0])


def test_tum_trajectory_is_camera_to_world_with_unit_quaternions(tmp_path):
    from scipy.spatial.transform import Rotation

    ext, _ = _cameras(7)
    ts = np.arange(7) * 0.1 + 1000.0
    path = write_tum_trajectory(tmp_path / "traj.txt", ts, ext)
    lines = path.read_text().splitlines()
    assert len(lines) == 7 and all(len(l.split()) == 8 for l in lines)
    rows = read_tum_trajectory(path)
    np.testing.assert_allclose(rows[:, 0], ts, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(rows[:, 4:], axis=1), 1.0, atol=1e-9)
    for row, E in zip(rows, ext):
        R_wc = Rotation.from_quat(row[4:]).as_matrix()  # scipy: (x, y, z, w)
        np.testing.assert_allclose(R_wc, E[:, :3].T, atol=1e-7)
        np.testing.assert_allclose(row[1:4], -E[:, :3].T @ E[:, 3], atol=1e-7)
    np.testing.assert_allclose(rows[0, 1:], [0, 0, 0, 0, 0, 0, 1], atol=1e-12)


def test_colmap_text_model_parses_and_is_consistent(tmp_path):
    from scipy.spatial.transform import Rotation

    S, H, W = 3, 32, 48
    ext, K = _cameras(S, seed=3)
    # Points seen by their source pixels: unproject a pixel at depth 2 through each source camera.
    rng = np.random.default_rng(5)
    src = np.stack([rng.integers(0, S, 40), rng.integers(0, H, 40), rng.integers(0, W, 40)], 1).astype(np.int32)
    pts = []
    for f, r, c in src:
        cam = np.linalg.inv(K[f]) @ np.array([c, r, 1.0]) * 2.0
        pts.append(ext[f, :, :3].T @ (cam - ext[f, :, 3]))
    cloud = PointSet(np.asarray(pts, np.float32), rng.integers(0, 256, (40, 3), dtype=np.uint8), src)
    names = [f"frame_{i:06d}.png" for i in range(S)]
    write_colmap_text(tmp_path / "colmap", ext, K, (H, W), names, cloud)
    model = read_colmap_text(tmp_path / "colmap")
    assert sorted(model["cameras"]) == [1, 2, 3]
    kind, w, h, params = model["cameras"][1]
    assert (kind, w, h) == ("PINHOLE", W, H)
    np.testing.assert_allclose(params, [60, 58, 24.5, 16.5])  # principal point moved to COLMAP's pixel corners
    assert len(model["images"]) == S and len(model["points"]) == 40
    for i in range(S):
        qwxyz, t, cam_id, name, xys, ids = model["images"][i + 1]
        assert cam_id == i + 1 and name == names[i]
        np.testing.assert_allclose(np.linalg.norm(qwxyz), 1, atol=1e-8)
        R = Rotation.from_quat(np.r_[qwxyz[1:], qwxyz[0]]).as_matrix()
        np.testing.assert_allclose(R, ext[i, :, :3], atol=1e-7)  # world-to-camera
        np.testing.assert_allclose(t, ext[i, :, 3], atol=1e-7)
        assert len(ids) == (src[:, 0] == i).sum()
    for pid, (xyz, rgb, err, track) in model["points"].items():
        assert track.shape == (1, 2)
        img_id, idx = track[0]
        _, _, _, _, xys, ids = model["images"][img_id]
        assert ids[idx] == pid  # the track points at the observation that names this point
        np.testing.assert_allclose(xys[idx], [src[pid - 1, 2] + 0.5, src[pid - 1, 1] + 0.5])
        assert 0 <= err < 1e-3  # points were made from their pixels, so they reproject onto them
        np.testing.assert_array_equal(rgb, cloud.colors[pid - 1])


def _frames(S=4, H=12, W=16, seed=0):
    rng = np.random.default_rng(seed)
    ext, K = _cameras(S, seed)
    K[:, 0, 2], K[:, 1, 2] = W / 2, H / 2
    return (
        ext,
        K,
        rng.integers(0, 256, (S, H, W, 3), dtype=np.uint8),
        rng.uniform(0.5, 5, (S, H, W)).astype(np.float32),
        [rng.normal(size=(10 + i, 3)).astype(np.float32) for i in range(S)],
    )


def test_rerun_recording_loads_back(tmp_path):
    rr = pytest.importorskip("rerun")
    from xstreamvggt_client.sinks.rerun_sink import RerunSink

    ext, K, images, depth, points = _frames()
    path = tmp_path / "stream.rrd"
    with RerunSink(path) as sink:
        for i in range(len(ext)):
            sink.log_frame(i, 0.1 * i, ext[i], K[i], images[i], depth[i], points[i], images[i, 0, : len(points[i])])
    rows: dict[str, int] = {}
    timelines = set()
    for chunk in rr.chunk.RrdReader(path).stream().to_chunks():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
        timelines.update(chunk.timeline_names)
    for entity in ("/world/camera", "/world/camera/image", "/world/camera/image/rgb", "/world/camera/image/depth",
                   "/world/points", "/world/trajectory"):
        assert rows.get(entity) == len(ext), (entity, rows)
    assert {"frame", "capture_time"} <= timelines


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("how", ["url", "spawn"])
def test_rerun_without_a_viewer_saves_a_file_with_a_warning(tmp_path, how, capsys, monkeypatch):
    rr = pytest.importorskip("rerun")
    from xstreamvggt_client.sinks.rerun_sink import RerunSink, viewer_listening

    url = f"rerun+http://127.0.0.1:{_free_port()}/proxy"
    assert not viewer_listening(url)
    if how == "spawn":
        monkeypatch.setenv("PATH", str(tmp_path))  # no viewer executable to start (a headless machine)
        if viewer_listening(None):
            pytest.skip("a Rerun viewer listens on this machine's default port")
    kwargs = {"url": url} if how == "url" else {"spawn": True}
    fallback = tmp_path / "recording.rrd"
    ext, K, images, depth, points = _frames()
    with RerunSink(fallback_path=fallback, **kwargs) as sink:
        assert sink.saved_to == fallback
        sink.log_frame(0, 0.0, ext[0], K[0], images[0], depth[0], points[0], images[0, 0, : len(points[0])])
    err = capsys.readouterr().err
    assert "warning:" in err and str(fallback) in err
    entities = {c.entity_path for c in rr.chunk.RrdReader(fallback).stream().to_chunks()}
    assert "/world/points" in entities
    # Without a fallback the caller still gets an error that says what is missing.
    with pytest.raises(RuntimeError, match="Rerun viewer"):
        RerunSink(**kwargs)


def test_rosbag_reads_back_with_types_counts_and_values(tmp_path):
    pytest.importorskip("rosbags")
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    from xstreamvggt_client.sinks import rosbag_sink as rb

    ext, K, images, depth, points = _frames()
    S, H, W = depth.shape
    valid = depth > 1.0
    bag = tmp_path / "bag"
    with rb.RosbagSink(bag) as sink:
        for i in range(S):
            colors = images[i].reshape(-1, 3)[: len(points[i])]
            sink.log_frame(0.0, ext[i], K[i], depth[i], points[i], colors, image=images[i], depth_valid=valid[i])
    assert list(bag.glob("*.mcap")), "storage must be MCAP"
    ts = get_typestore(Stores.ROS2_HUMBLE)
    expected_types = {
        rb.TOPIC_POINTS: "sensor_msgs/msg/PointCloud2",
        rb.TOPIC_DEPTH: "sensor_msgs/msg/Image",
        rb.TOPIC_IMAGE: "sensor_msgs/msg/Image",
        rb.TOPIC_CAMERA_INFO: "sensor_msgs/msg/CameraInfo",
        rb.TOPIC_TF: "tf2_msgs/msg/TFMessage",
    }
    seen: dict[str, list] = {t: [] for t in expected_types}
    with Reader(bag) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == expected_types
        stamps = []
        for conn, stamp, raw in reader.messages():
            seen[conn.topic].append(ts.deserialize_cdr(raw, conn.msgtype))
            stamps.append(stamp)
    assert all(len(v) == S for v in seen.values())
    assert len(set(stamps)) == S  # equal input timestamps still give one distinct stamp per frame
    for i in range(S):
        d = seen[rb.TOPIC_DEPTH][i]
        assert (d.encoding, d.height, d.width) == ("32FC1", H, W)
        np.testing.assert_array_equal(np.frombuffer(d.data.tobytes(), "<f4").reshape(H, W), np.where(valid[i], depth[i], 0))
        pc = seen[rb.TOPIC_POINTS][i]
        assert pc.width == len(points[i]) and [f.name for f in pc.fields] == ["x", "y", "z", "rgb"]
        xyz = np.frombuffer(pc.data.tobytes(), "<f4").reshape(-1, 4)[:, :3]
        np.testing.assert_array_equal(xyz, np.stack([points[i][:, 2], -points[i][:, 0], -points[i][:, 1]], 1))
        info = seen[rb.TOPIC_CAMERA_INFO][i]
        np.testing.assert_allclose(info.k.reshape(3, 3), K[i])
        tf = seen[rb.TOPIC_TF][i].transforms[0]
        assert (tf.header.frame_id, tf.child_frame_id) == ("world", "camera_optical_frame")
        centre = -ext[i, :, :3].T @ ext[i, :, 3]
        # REP 103 world: (x, y, z) = (z, -x, -y) of the model's OpenCV-axes world
        np.testing.assert_allclose([tf.transform.translation.x, tf.transform.translation.y, tf.transform.translation.z],
                                   [centre[2], -centre[0], -centre[1]])
    with pytest.raises(FileExistsError):
        rb.RosbagSink(bag)


def test_confidence_threshold_is_exact_for_float16_results():
    import warnings

    from xstreamvggt_client.sinks.pointcloud import confidence_mask

    conf = np.array([1.0, 1.0009765625, 2.0, 65504.0], np.float16)  # exact float16 values
    assert confidence_mask(conf, 1.0004).tolist() == [False, True, True, True]  # 1.0004 is not 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow of the threshold to float16 inf
        assert not confidence_mask(conf, 1e9).any()
    assert confidence_mask(conf, 1.0004).tolist() == confidence_mask(conf.astype(np.float32), 1.0004).tolist()


def test_depth_vis_is_colour_over_one_sequence_range_with_black_invalid(tmp_path):
    from xstreamvggt_client.sinks.depth import DEPTH_PNG_SCALE, colorize_depth, colormap, depth_range

    assert DEPTH_PNG_SCALE == 1000.0  # millimetres for a metric model; docs and summary.json say so
    ramp = colormap(np.linspace(0, 1, 50))
    assert ramp.shape == (50, 3) and ramp.dtype == np.uint8
    brightness = ramp.astype(int).sum(1)
    assert np.all(np.diff(brightness) <= 0)  # near is bright, far is dark: ordered even in greyscale
    assert len({tuple(c) for c in ramp}) > 40  # a colour ramp, not a few bands

    rng = np.random.default_rng(3)
    depth = rng.uniform(1.0, 3.0, size=(2, 6, 7)).astype(np.float32)
    depth[0, 0, 0] = np.nan
    depth[1, 0, 0] = 0.0
    valid = np.ones(depth.shape, bool)
    valid[1, 2, 3] = False
    write_depth_maps(tmp_path / "depth", depth, valid, ["a", "b"], vis_dir=tmp_path / "vis")
    vis = [np.asarray(Image.open(tmp_path / "vis" / f"{n}.png")) for n in ("a", "b")]
    assert vis[0].shape == (6, 7, 3) and vis[0].dtype == np.uint8
    assert (vis[0][0, 0] == 0).all() and (vis[1][0, 0] == 0).all() and (vis[1][2, 3] == 0).all()
    near, far = depth_range(depth, valid)
    assert 1.0 <= near < far <= 3.0
    np.testing.assert_array_equal(vis[1], colorize_depth(depth[1], near, far, valid[1]))
    # One range for the sequence: equal depths in two frames get equal colours.
    d = float(depth[0, 3, 3])
    same = colorize_depth(np.full((1, 1), d), near, far)[0, 0]
    np.testing.assert_array_equal(vis[0][3, 3], same)
    # The 16-bit PNG next to it keeps depth x 1000.
    np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "depth" / "a.png"))[3, 3], np.rint(d * 1000))
