"""Every evaluation loader on a tiny synthetic data set in its layout, rendered from a known scene.

Two checks per data set:
- an oracle session that returns the exact scene geometry must score (near) perfectly, which
  proves the loader's file formats, axes and units and the runner's resampling are right;
- `xstreamvggt eval <task>` with the tiny reference model runs end to end, writes per-sequence
  and mean JSON plus the markdown table, and resumes without recomputing.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image

from xstreamvggt.cli import main
from xstreamvggt.eval.datasets import LayoutError, get_dataset
from xstreamvggt.eval.runner import EvalSettings, run_evaluation
from xstreamvggt.preprocess import preprocess_image

from conftest import TINY

IMAGE_SIZE = 56  # model input width: tiny and fast
N_FRAMES = 3
FAR = 100.0  # "sky" depth beyond the 70 m cap


# ------------------------------------------------------------------ the known scene


def rot_y(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def camera(i: int) -> np.ndarray:
    """Camera-to-world pose of frame i (OpenCV axes): a slow sideways move with a small yaw."""
    c2w = np.eye(4)
    c2w[:3, :3] = rot_y(3.0 * i)
    c2w[:3, 3] = [0.1 * i, 0.05 * i, 0.02 * i]
    return c2w


def render(c2w: np.ndarray, K: np.ndarray, h: int, w: int, uv: np.ndarray | None = None, sky: bool = False):
    """Depth (metres along the optical axis), world points and colours of the scene: the slanted
    plane z = 4 + 0.3 x (+ a far plane for rays pointing up when `sky`). `uv`: pixel coords [..., 2]."""
    if uv is None:
        v, u = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
        uv = np.stack([u, v], axis=-1)
    ray_c = np.stack([(uv[..., 0] - K[0, 2]) / K[0, 0], (uv[..., 1] - K[1, 2]) / K[1, 1], np.ones(uv.shape[:-1])], -1)
    R, c = c2w[:3, :3], c2w[:3, 3]
    ray_w = ray_c @ R.T
    n, d = np.array([-0.3, 0.0, 1.0]), 4.0
    depth = (d - n @ c) / (ray_w @ n)  # ray_c has z = 1, so the ray parameter is the depth
    if sky:
        depth = np.where(ray_c[..., 1] < -0.15, FAR, depth)
    pts = c + depth[..., None] * ray_w
    checker = ((np.floor(pts[..., 0] * 4) + np.floor(pts[..., 1] * 4)) % 2)[..., None]
    rgb = np.concatenate([0.2 + 0.6 * checker, 0.5 + 0.3 * np.sin(pts[..., :1] * 3), 0.8 - 0.5 * checker], -1)
    return depth, pts, (np.clip(rgb, 0, 1) * 255).astype(np.uint8)


def small_K(h: int, w: int) -> np.ndarray:
    return np.array([[0.9 * w, 0, (w - 1) / 2], [0, 0.9 * w, (h - 1) / 2], [0, 0, 1.0]])


def save_png(path: Path, arr: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(arr).save(path)


def save_png16(path: Path, arr: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.clip(np.rint(arr), 0, 65535).astype(np.uint16)).save(path)


def save_dpt(path: Path, depth: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = depth.shape
    with open(path, "wb") as f:
        np.array([202021.25], "<f4").tofile(f)
        np.array([w, h], "<i4").tofile(f)
        depth.astype("<f4").tofile(f)


def quat_xyzw(R: np.ndarray) -> np.ndarray:
    w = math.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    return np.array([(R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w), w])


# ------------------------------------------------------------------ one writer per layout
# Each returns (root, sequence name, K, (h, w), sky) describing what it rendered.


def write_sintel(root: Path):
    # the model grid equals this grid (56x42), so the sky edge is never blended by resampling
    h, w, K = 42, 56, small_K(42, 56)
    for i in range(N_FRAMES):
        depth, _, rgb = render(camera(i), K, h, w, sky=True)
        save_png(root / "training/final/alley_2" / f"frame_{i + 1:04d}.png", rgb)
        save_dpt(root / "training/depth/alley_2" / f"frame_{i + 1:04d}.dpt", depth)
    return "alley_2", K, (h, w), True


def write_bonn(root: Path):
    h, w, K = 84, 112, small_K(84, 112)
    d = root / "rgbd_bonn_dataset/rgbd_bonn_balloon2"
    for i in range(N_FRAMES):
        depth, _, rgb = render(camera(i), K, h, w)
        # Bonn's rgb and depth file names are different timestamps: pairing is by sorted order
        save_png(d / "rgb_110" / f"1548266469.{100 + i:06d}.png", rgb)
        save_png16(d / "depth_110" / f"1548266469.{200 + i:06d}.png", depth * 5000)
    return "balloon2", K, (h, w), False


def write_kitti(root: Path):
    h, w, K = 42, 140, small_K(42, 140)
    base = root / "depth_selection/val_selection_cropped"
    rng = np.random.default_rng(1)
    for i in range(N_FRAMES):
        depth, _, rgb = render(camera(i), K, h, w)
        sparse = np.where(rng.random(depth.shape) < 0.3, depth, 0.0)  # LiDAR-like: most pixels empty
        save_png(base / "image_gathered/2011_09_26_drive_0002_sync_02" / f"{5 + i:010d}.png", rgb)
        save_png16(base / "groundtruth_depth_gathered/2011_09_26_drive_0002_sync_02" / f"{5 + i:010d}.png", sparse * 256)
    return "2011_09_26_drive_0002_sync_02", K, (h, w), False


def write_tum(root: Path):
    h, w, K = 84, 112, small_K(84, 112)
    d = root / "rgbd_dataset_freiburg3_walking_xyz"
    lines = []
    for i in range(N_FRAMES):
        c2w = camera(i)
        save_png(d / "rgb_90" / f"{1341846313.5 + i / 10:.6f}.png", render(c2w, K, h, w)[2])
        q = quat_xyzw(c2w[:3, :3])
        lines.append(" ".join(f"{x:.9f}" for x in [1341846313.5 + i / 10, *c2w[:3, 3], *q]))
    (d / "groundtruth_90.txt").write_text("\n".join(lines) + "\n")
    return "rgbd_dataset_freiburg3_walking_xyz", K, (h, w), False


def write_scannet(root: Path):
    h, w, K = 84, 112, small_K(84, 112)
    d = root / "scene0707_00"
    rows = []
    for i in range(N_FRAMES):
        c2w = camera(i)
        (d / "color_90").mkdir(parents=True, exist_ok=True)
        Image.fromarray(render(c2w, K, h, w)[2]).save(d / "color_90" / f"frame_{i:04d}.jpg", quality=95)
        rows.append(" ".join(f"{x:.9f}" for x in c2w.ravel()))
    (d / "pose_90.txt").write_text("\n".join(rows) + "\n")
    return "scene0707_00", K, (h, w), False


def write_7scenes(root: Path):
    from xstreamvggt.eval.datasets.recon import SevenScenes

    h, w, K = 480, 640, SevenScenes.INTRINSICS
    (root / "chess").mkdir(parents=True)
    (root / "chess/TestSplit.txt").write_text("sequence1\n")
    d = root / "chess/seq-01"
    for i in range(N_FRAMES):
        c2w = camera(i)
        depth, _, rgb = render(c2w, K, h, w)
        save_png(d / f"frame-{i:06d}.color.png", rgb)
        save_png16(d / f"frame-{i:06d}.depth.proj.png", depth * 1000)
        np.savetxt(d / f"frame-{i:06d}.pose.txt", c2w)
    return "chess/seq-01", K, (h, w), False


def write_nrgbd(root: Path):
    from xstreamvggt.eval.datasets.recon import NeuralRGBD

    h, w, K = 480, 640, NeuralRGBD.INTRINSICS
    d = root / "breakfast_room"
    blocks = []
    for i in range(N_FRAMES):
        c2w = camera(i)
        depth, _, rgb = render(c2w, K, h, w)
        save_png(d / "images" / f"img{i}.png", rgb)
        save_png16(d / "depth" / f"depth{i}.png", depth * 1000)
        gl = c2w.copy()
        gl[:3, 1:3] *= -1.0  # the file stores OpenGL axes
        blocks.append("\n".join(" ".join(f"{x:.9f}" for x in row) for row in gl))
    (d / "poses.txt").write_text("\n".join(blocks) + "\n")
    return "breakfast_room", K, (h, w), False


WRITERS = {"sintel": ("depth", write_sintel), "bonn": ("depth", write_bonn), "kitti": ("depth", write_kitti),
           "tum": ("pose", write_tum), "scannet": ("pose", write_scannet),
           "7scenes": ("recon", write_7scenes), "nrgbd": ("recon", write_nrgbd)}


# ------------------------------------------------------------------ an oracle session


class OracleSession:
    """Returns the scene's exact geometry for each frame on the model grid, depth scaled by 1/3
    (so the alignment has work to do), points in the first camera's frame."""

    def __init__(self, K, size, sky, snap=False):
        self.K, self.size, self.sky, self.snap, self.i = K, size, sky, snap, 0
        h, w = size
        _, self.mapping = preprocess_image(np.zeros((h, w, 3), np.uint8), target=IMAGE_SIZE)

    def step(self, frame):
        mh, mw = self.mapping.model_size
        assert tuple(frame.shape[1:]) == (mh, mw)
        v, u = np.meshgrid(np.arange(mh, dtype=np.float64), np.arange(mw, dtype=np.float64), indexing="ij")
        uv = self.mapping.to_original(np.stack([u, v], -1))
        if self.snap:  # GT points are taken at the nearest original pixel
            uv = np.rint(uv)
        c2w = camera(self.i)
        depth, pts, _ = render(c2w, self.K, *self.size, uv=uv, sky=self.sky)
        first = np.linalg.inv(camera(0))
        pts0 = pts @ first[:3, :3].T + first[:3, 3]
        self.i += 1
        return SimpleNamespace(depth=(depth / 3.0).astype(np.float32), world_points=pts0.astype(np.float32),
                               extrinsic=np.linalg.inv(c2w)[:3, :4].astype(np.float32), cache_bytes=0)

    def close(self):
        pass


def settings_for(task: str, name: str) -> EvalSettings:
    spec = get_dataset(name).spec
    return EvalSettings(task=task, dataset=name, model="oracle", cache={}, image_size=IMAGE_SIZE,
                        align={"depth": "scale", "pose": "sim3", "recon": "median"}[task],
                        max_depth=spec.max_depth, post_clip_max=spec.post_clip_max, stride=1,
                        crop=None, icp_threshold=0.1 if task == "recon" else None)


@pytest.mark.parametrize("name", list(WRITERS))
def test_oracle_scores_perfectly(name, tmp_path):
    task, writer = WRITERS[name]
    seq, K, size, sky = writer(tmp_path / "data")
    res = run_evaluation(get_dataset(name), tmp_path / "data", settings_for(task, name),
                         lambda: OracleSession(K, size, sky, snap=task == "recon"), tmp_path / "out", progress=False)
    m = res["sequences"][seq]
    if task == "depth":
        # bilinear resampling of the model-grid depth back to the GT grid is the only error left
        assert m["abs_rel"] < 0.01 and m["delta_1_25"] > 0.99
        assert m["scale"] == pytest.approx(3.0, rel=0.01)
        if sky:  # far pixels lie beyond the 70 m cap and are not counted
            gt = np.stack([render(camera(i), K, *size, sky=True)[0] for i in range(N_FRAMES)])
            assert m["valid_pixels"] == int(((gt > 0) & (gt < 70)).sum()) < gt.size
    elif task == "pose":
        assert m["frames"] == N_FRAMES
        assert m["ate"] < 1e-5 and m["rpe_trans"] < 1e-5 and m["rpe_rot"] < 1e-3
    else:
        # GT points come from 16-bit millimetre depth: sub-millimetre quantisation remains
        assert m["acc"] < 1e-3 and m["comp"] < 1e-3 and m["nc"] > 0.99
        mh, mw = preprocess_image(np.zeros((*size, 3), np.uint8), target=IMAGE_SIZE)[1].model_size
        assert m["points_gt"] == N_FRAMES * mh * mw


@pytest.mark.slow
@pytest.mark.parametrize("name", list(WRITERS))
def test_cli_runs_tiny_model_end_to_end(name, tmp_path, tiny_dir, capsys):
    task, writer = WRITERS[name]
    seq, *_ = writer(tmp_path / "data")
    out = tmp_path / "out"
    argv = ["eval", task, "--dataset", name, "--root", str(tmp_path / "data"), "--out", str(out),
            "--model-config", str(TINY / "config.json"), "--weights", str(TINY / "weights.safetensors"),
            "--size", str(IMAGE_SIZE), "--cache", "full", "--no-progress"]
    if name in ("sintel", "bonn"):
        argv += ["--sequences", seq]
    if task == "recon":
        argv += ["--stride", "1"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "(paper)" in printed and "this run" in printed
    res = json.loads((out / "results.json").read_text())
    m = res["sequences"][seq]
    key = {"depth": "abs_rel", "pose": "ate", "recon": "acc"}[task]
    assert math.isfinite(m[key]) and math.isfinite(res["mean"][key])
    assert m["frames"] == N_FRAMES and m["fps"] > 0
    if name != "tum":  # resuming is the runner's, the same for every data set: check it once
        return
    seq_file = next((out / "sequences").glob("*.json"))
    stamp = seq_file.stat().st_mtime_ns
    assert main(argv) == 0  # resumed: the finished sequence is read back, not recomputed
    assert seq_file.stat().st_mtime_ns == stamp
    assert "skipped" in capsys.readouterr().err
    # other settings into the same folder are refused with a clear message
    assert main(argv + ["--cache-tokens", "999", "--cache", "xstream"]) == 2
    assert "other settings" in capsys.readouterr().err


def test_missing_layout_names_the_expected_files(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    for name in ("sintel", "bonn", "kitti", "tum", "scannet", "7scenes", "nrgbd"):
        with pytest.raises(LayoutError, match="expected layout"):
            get_dataset(name).sequences(tmp_path / "empty")
    rc = main(["eval", "depth", "--dataset", "sintel", "--root", str(tmp_path / "empty"), "--out", str(tmp_path / "o"),
               "--model-config", str(TINY / "config.json"), "--weights", str(TINY / "weights.safetensors")])
    err = capsys.readouterr().err
    assert rc == 2 and "training/final/<seq>/frame_XXXX.png" in err and "Traceback" not in err


def test_tum_pose_count_mismatch_is_a_layout_error(tmp_path):
    write_tum(tmp_path)
    gt = tmp_path / "rgbd_dataset_freiburg3_walking_xyz/groundtruth_90.txt"
    gt.write_text("\n".join(gt.read_text().splitlines()[:-1]) + "\n")
    with pytest.raises(LayoutError, match="3 frames but 2 poses"):
        get_dataset("tum").sequences(tmp_path)


def _tiny_eval(task: str, name: str, root: Path, out: Path) -> list[str]:
    return ["eval", task, "--dataset", name, "--root", str(root), "--out", str(out),
            "--model-config", str(TINY / "config.json"), "--weights", str(TINY / "weights.safetensors"),
            "--size", str(IMAGE_SIZE), "--cache", "full", "--no-progress", "--stride", "1"]


def test_corrupt_frame_is_one_clear_error_naming_the_file(tmp_path, capsys):
    seq, *_ = write_tum(tmp_path / "data")
    bad = sorted((tmp_path / "data" / seq / "rgb_90").glob("*.png"))[1]
    bad.write_bytes(b"not a png")
    rc = main(_tiny_eval("pose", "tum", tmp_path / "data", tmp_path / "out"))
    err = capsys.readouterr().err
    assert rc == 2 and bad.name in err and "cannot read image" in err, err
    # the error is one line; the lines before it say what model `eval` builds (announced, not an error)
    lines = err.strip().splitlines()
    assert "Traceback" not in err and sum("error" in line for line in lines) == 1, err
    assert lines[-1].startswith("xstreamvggt eval: error:") and all(
        line.startswith("eval pose: evaluating") for line in lines[:-1]), err


def test_scene_without_any_ground_truth_pose_is_one_clear_error(tmp_path, capsys):
    seq, *_ = write_nrgbd(tmp_path / "data")
    posefile = tmp_path / "data" / seq / "poses.txt"
    posefile.write_text("\n".join(" ".join(["nan"] * 4) for _ in range(4 * N_FRAMES)) + "\n")
    rc = main(_tiny_eval("recon", "nrgbd", tmp_path / "data", tmp_path / "out"))
    err = capsys.readouterr().err
    assert rc == 2 and f"sequence {seq}: no selected frame has a ground-truth pose" in err, err
    assert "Traceback" not in err


@pytest.mark.parametrize("name", ["tum", "scannet", "7scenes", "nrgbd"])
def test_malformed_pose_file_is_a_layout_error_naming_it(name, tmp_path):
    _, writer = WRITERS[name]
    seq, *_ = writer(tmp_path)
    posefile = {"tum": tmp_path / seq / "groundtruth_90.txt", "scannet": tmp_path / seq / "pose_90.txt",
                "7scenes": tmp_path / seq / "frame-000001.pose.txt", "nrgbd": tmp_path / seq / "poses.txt"}[name]
    words = posefile.read_text().split(" ")
    words[1] = "x1.5"
    posefile.write_text(" ".join(words))
    with pytest.raises(LayoutError, match=rf"{posefile.name}: 'x1.5' is not a number"):
        get_dataset(name).sequences(tmp_path)


def test_7scenes_pose_file_must_hold_one_matrix(tmp_path):
    seq, *_ = write_7scenes(tmp_path)
    posefile = tmp_path / seq / "frame-000002.pose.txt"
    posefile.write_text(posefile.read_text() * 2)
    with pytest.raises(LayoutError, match="frame-000002.pose.txt holds 2 4x4 matrices, expected one"):
        get_dataset("7scenes").sequences(tmp_path)


@pytest.mark.parametrize("flag,value", [("--max-frames", "-1"), ("--max-frames", "0"), ("--stride", "0"),
                                        ("--stride", "-2")])
def test_non_positive_frame_selection_is_refused(flag, value, tmp_path, capsys):
    write_tum(tmp_path / "data")
    argv = _tiny_eval("pose", "tum", tmp_path / "data", tmp_path / "out")
    argv[argv.index("--stride"):argv.index("--stride") + 2] = []
    rc = main(argv + [flag, value])
    err = capsys.readouterr().err
    assert rc == 2 and f"{flag} must be positive, got {int(value)}" in err and "Traceback" not in err, err
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_a_data_set_run_in_parts_reports_every_finished_sequence(tmp_path, capsys):
    """--sequences may differ between runs into one folder: the last run's results.json and
    table cover every sequence finished there, not only the last part."""
    import shutil

    first, *_ = write_tum(tmp_path / "data")
    second = "rgbd_dataset_freiburg3_sitting_static"
    shutil.copytree(tmp_path / "data" / first, tmp_path / "data" / second)
    argv = _tiny_eval("pose", "tum", tmp_path / "data", tmp_path / "out")
    assert main(argv + ["--sequences", first]) == 0
    assert main(argv + ["--sequences", second]) == 0
    res = json.loads((tmp_path / "out" / "results.json").read_text())
    assert sorted(res["sequences"]) == sorted([first, second]) and res["mean"]["sequences"] == 2
    ates = [res["sequences"][n]["ate"] for n in (first, second)]
    assert res["mean"]["ate"] == pytest.approx(sum(ates) / 2)
    table = (tmp_path / "out" / "results.md").read_text().split("## Per sequence")[1]
    assert f"| {first} |" in table and f"| {second} |" in table


def test_non_finite_predicted_poses_are_a_sequence_error(tmp_path):
    """A model that diverges (e.g. float16 overflow) must give one clear error naming the frame,
    not a LinAlgError from the trajectory alignment."""
    from xstreamvggt.eval.runner import SequenceError

    seq, K, size, sky = write_tum(tmp_path / "data")

    class Diverging(OracleSession):
        def step(self, frame):
            r = super().step(frame)
            if self.i == 2:
                r.extrinsic = np.full((3, 4), np.nan, np.float32)
            return r

    with pytest.raises(SequenceError, match=rf"sequence {seq}: .*non-finite camera poses at frame\(s\) 1 "):
        run_evaluation(get_dataset("tum"), tmp_path / "data", settings_for("pose", "tum"),
                       lambda: Diverging(K, size, sky), tmp_path / "out", progress=False)
    assert not list((tmp_path / "out" / "sequences").glob("*.json"))


def _scannet_with_finite_poses(root: Path, finite: int) -> str:
    """The ScanNet scene with all but the first `finite` pose rows `inf` (ScanNet's "no pose")."""
    seq, *_ = write_scannet(root)
    posefile = root / seq / "pose_90.txt"
    rows = posefile.read_text().splitlines()
    posefile.write_text("\n".join(r if i < finite else " ".join(["inf"] * 16) for i, r in enumerate(rows)) + "\n")
    return seq


@pytest.mark.parametrize("finite,message", [(0, "no selected frame has a ground-truth pose"),
                                            (1, r"only one selected frame \(frame 0 of 3\) has a ground-truth pose")])
def test_pose_scene_without_two_ground_truth_poses_stops_before_the_model_loads(finite, message, tmp_path, capsys,
                                                                                monkeypatch):
    from xstreamvggt.weights import ModelSource

    seq = _scannet_with_finite_poses(tmp_path / "data", finite)

    def no_load(self, *a, **k):
        raise AssertionError("the model was loaded before the ground truth was checked")

    monkeypatch.setattr(ModelSource, "load", no_load)
    rc = main(_tiny_eval("pose", "scannet", tmp_path / "data", tmp_path / "out"))
    err = capsys.readouterr().err
    assert rc == 2 and re.search(rf"^xstreamvggt eval: error: sequence {seq}: {message}", err), err
    assert "Traceback" not in err and err.count("\n") == 1, err
    assert not (tmp_path / "out" / "sequences").exists()


def test_pose_scoring_checks_the_ground_truth_before_streaming(tmp_path):
    from xstreamvggt.eval.runner import SequenceError, score_pose

    _scannet_with_finite_poses(tmp_path / "data", 1)
    seq = get_dataset("scannet").sequences(tmp_path / "data")[0]

    def no_session():
        raise AssertionError("streamed a sequence that cannot be scored")

    with pytest.raises(SequenceError, match="only one selected frame"):
        score_pose(seq, settings_for("pose", "scannet"), no_session, lambda it, **kw: it)


def test_result_files_are_strict_json_with_null_for_missing_numbers(tmp_path):
    """A stored record with a number that could not be computed (null) is read back and averaged
    without it; nothing written is NaN."""
    seq, K, size, sky = write_tum(tmp_path / "data")
    second = "rgbd_dataset_freiburg3_sitting_static"
    out = tmp_path / "out"
    (out / "sequences").mkdir(parents=True)
    (out / "sequences" / f"{second}.json").write_text(json.dumps(
        {"sequence": second, "ate": None, "rpe_trans": None, "rpe_rot": None, "frames": 1, "scale": 1.0,
         "seconds": 0.0, "fps": None, "peak_cache_bytes": 0}))
    res = run_evaluation(get_dataset("tum"), tmp_path / "data", settings_for("pose", "tum"),
                         lambda: OracleSession(K, size, sky), out, progress=False)
    assert res["mean"]["sequences"] == 1 and res["mean"]["ate"] < 1e-5

    def no_nan(name):
        raise AssertionError(f"{name} written into JSON")

    for path in (out / "results.json", out / "run.json", *(out / "sequences").glob("*.json")):
        json.loads(path.read_text(), parse_constant=no_nan)


def test_json_writer_turns_nan_into_null():
    from xstreamvggt.eval.runner import json_text

    assert json.loads(json_text({"ate": float("nan"), "x": [np.float32(np.inf), 1.5], "n": np.int64(3)})) == \
        {"ate": None, "x": [None, 1.5], "n": 3}


def test_pose_task_parser_names_itself_for_an_unknown_flag(tmp_path, capsys):
    write_tum(tmp_path / "data")
    with pytest.raises(SystemExit) as e:
        main(_tiny_eval("pose", "tum", tmp_path / "data", tmp_path / "out") + ["--align", "median"])
    err = capsys.readouterr().err
    assert e.value.code == 2
    assert "xstreamvggt eval pose: error: unrecognized arguments: --align median (pose trajectories are always " \
           "Sim(3)-aligned" in err, err


def test_eval_does_not_call_a_weights_file_trained(tmp_path, capsys):
    seq, *_ = write_tum(tmp_path / "data")
    assert main(_tiny_eval("pose", "tum", tmp_path / "data", tmp_path / "out") + ["--max-frames", "2"]) == 0
    err = capsys.readouterr().err
    assert "building weights.safetensors on auto" in err and "trained" not in err, err


def test_missing_official_sequences_are_a_logged_line_not_a_python_warning(tmp_path, caplog):
    """A Sintel folder with one of the official sequences: the run goes on with it, and says what is missing
    in one logged line (a Python UserWarning printed its source line too)."""
    import logging
    import warnings

    from xstreamvggt.eval.datasets import get_dataset

    write_sintel(tmp_path)
    dataset = get_dataset("sintel", "depth")
    with warnings.catch_warnings(), caplog.at_level(logging.WARNING, logger="xstreamvggt.eval"):
        warnings.simplefilter("error")
        names = [seq.name for seq in dataset.sequences(tmp_path)]
    assert names == ["alley_2"]
    lines = [r.getMessage() for r in caplog.records if r.name == "xstreamvggt.eval"]
    assert len(lines) == 1 and lines[0].startswith("sintel: ") and "official sequence(s) missing" in lines[0]
