"""`xstreamvggt reconstruct`: the issue's parity command, real photos, video, and bad inputs."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from xstreamvggt.cli import main

from conftest import EXAMPLE_BUILDING

REL_TOL = 1e-5
REF_KEYS = ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc", "cache_len_global",
            "cache_len_camera")


@pytest.fixture
def tiny_model_args(tiny_dir):
    return ["--model-config", str(tiny_dir / "config.json"), "--weights", str(tiny_dir / "weights.safetensors")]


@pytest.mark.slow
def test_issue_command_reproduces_reference_arrays(tmp_path, tiny_dir, tiny_model_args, capsys):
    out = tmp_path / "out.npz"
    assert main(["reconstruct", str(tiny_dir / "inputs.npz"), *tiny_model_args, "--out", str(out)]) == 0
    got = np.load(out)
    ref = np.load(tiny_dir / "outputs_full.npz")
    s, h, w = 6, 70, 98
    for key in REF_KEYS:
        assert got[key].shape == ref[key].shape, key
        for i in range(s):
            err = np.abs(got[key][i].astype(np.float64) - ref[key][i]).max()
            assert err <= REL_TOL * np.abs(ref[key][i]).max(), f"{key} frame {i}: {err:.2e}"
    assert got["extrinsic"].shape == (s, 3, 4) and got["intrinsic"].shape == (s, 3, 3)
    assert got["cache_bytes"].shape == (s,) and np.all(np.diff(got["cache_bytes"]) >= 0)
    # the full cache grows (its capacity x1.5 geometrically), exactly as its budget says, frame by frame
    from xstreamvggt.cache import FULL, cache_budget
    from xstreamvggt.config import ModelConfig

    cfg = ModelConfig.from_json_file(tiny_dir / "config.json")
    assert got["cache_bytes"].tolist() == [cache_budget(cfg, FULL, 40, 4, max_frames=i + 1).total_bytes
                                           for i in range(s)]
    assert got["cache_bytes"][-1] > 4 * got["cache_bytes"][0]
    np.testing.assert_array_equal(got["images"], np.load(tiny_dir / "inputs.npz")["images"])
    np.testing.assert_allclose(got["intrinsic"][:, 0, 2], w / 2)
    np.testing.assert_allclose(got["intrinsic"][:, 1, 2], h / 2)
    assert "wrote" in capsys.readouterr().err


@pytest.mark.slow
def test_runs_on_the_nine_example_photos(tmp_path, tiny_model_args):
    out = tmp_path / "building.npz"
    assert main(["reconstruct", str(EXAMPLE_BUILDING), *tiny_model_args, "--size", "154",
                 "--out", str(out)]) == 0
    got = np.load(out)
    # 512x384 photos, width 154 -> height round(384 * 154 / 512 / 14) * 14 = 112
    assert got["depth"].shape == (9, 112, 154, 1)
    assert got["world_points"].shape == (9, 112, 154, 3)
    assert got["pose_enc"].shape == (9, 9) and got["extrinsic"].shape == (9, 3, 4)
    assert got["images"].shape == (9, 3, 112, 154)
    assert got["cache_len_global"][-1].tolist() == [9 * (5 + 8 * 11)] * 4
    assert got["cache_len_camera"][-1].tolist() == [9 * 4] * 2
    for key in got.files:
        assert np.isfinite(got[key]).all(), key
    assert (got["depth"] > 0).all() and (got["depth_conf"] >= 1).all()


@pytest.mark.slow
def test_random_model_is_loudly_labelled_untrained(tmp_path, tiny_dir, capsys):
    out = tmp_path / "r.npz"
    assert main(["reconstruct", str(tiny_dir / "inputs.npz"), "--random-model", "tiny", "--max-frames", "2",
                 "--out", str(out)]) == 0
    assert "UNTRAINED" in capsys.readouterr().err
    assert np.load(out)["depth"].shape == (2, 70, 98, 1)


@pytest.mark.slow
def test_video_input(tmp_path, tiny_model_args):
    iio = pytest.importorskip("imageio.v3")
    pytest.importorskip("imageio_ffmpeg")
    rng = np.random.default_rng(0)
    video = tmp_path / "clip.mp4"
    iio.imwrite(video, (rng.random((3, 96, 128, 3)) * 255).astype(np.uint8), fps=5)
    out = tmp_path / "v.npz"
    assert main(["reconstruct", str(video), *tiny_model_args, "--size", "112", "--out", str(out)]) == 0
    assert np.load(out)["depth"].shape == (3, 84, 112, 1)


def test_video_without_imageio_names_the_extra(tmp_path, tiny_model_args, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "imageio", None)
    monkeypatch.setitem(sys.modules, "imageio.v3", None)
    video = tmp_path / "clip.mp4"
    video.write_bytes(b"\0" * 16)
    assert main(["reconstruct", str(video), *tiny_model_args, "--out", str(tmp_path / "o.npz")]) == 2
    assert "pip install 'xstreamvggt[video]'" in capsys.readouterr().err


def _bad_inputs(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "0.jpg").write_bytes(b"definitely not a jpeg")
    np.savez(tmp_path / "nokey.npz", frames=np.zeros((1, 3, 14, 14), np.float32))
    np.savez(tmp_path / "shape.npz", images=np.zeros((2, 14, 14, 3), np.float32))
    np.savez(tmp_path / "range.npz", images=np.full((1, 3, 14, 14), 3.0, np.float32))
    np.savez(tmp_path / "ints.npz", images=np.zeros((1, 3, 14, 14), np.int32))
    (tmp_path / "garbage.npz").write_bytes(b"PK not really")
    return [
        (tmp_path / "missing", "input not found"),
        (empty, "no images"),
        (broken, "cannot read image"),
        (tmp_path / "nokey.npz", "no 'images' array"),
        (tmp_path / "shape.npz", r"must be \[S, 3, H, W\]"),
        (tmp_path / "range.npz", r"lie in \[0, 1\]"),
        (tmp_path / "ints.npz", "must be uint8 or float"),
        (tmp_path / "garbage.npz", "cannot read"),
    ]


def test_bad_inputs_give_one_clear_error(tmp_path, tiny_model_args, capsys):
    import re

    for path, message in _bad_inputs(tmp_path):
        rc = main(["reconstruct", str(path), *tiny_model_args, "--out", str(tmp_path / "o.npz")])
        err = capsys.readouterr().err
        assert rc == 2, path
        assert re.search(message, err), (path, err)
        assert "Traceback" not in err and err.count("\n") == 1, err
    assert not (tmp_path / "o.npz").exists()


def test_bad_model_and_option_choices(tmp_path, tiny_dir, tiny_model_args, capsys):
    inp = str(tiny_dir / "inputs.npz")
    out = str(tmp_path / "o.npz")
    cases = [
        ([inp, "--out", out], "exactly one of"),
        ([inp, "--random-model", "tiny", *tiny_model_args, "--out", out], "exactly one of"),
        ([inp, "--weights", str(tiny_dir / "weights.safetensors"), "--out", out], "needs --model-config"),
        ([inp, "--checkpoint", str(tmp_path / "nope.pth"), "--out", out], "checkpoint not found"),
        ([inp, "--random-model", "tiny", "--kv-bits", "3", "--out", out], "kv_bits"),
        ([inp, "--random-model", "tiny", "--out", str(tmp_path / "no" / "o.npz")],
         f"--out {tmp_path / 'no' / 'o.npz'}: the output folder {tmp_path / 'no'} does not exist"),
        ([inp, "--random-model", "tiny", "--size", "100", "--out", out], "--size must be a positive multiple of 14 up to 1036"),
        ([inp, "--random-model", "nope", "--out", out], "unknown model preset"),
        ([inp, "--random-model", "tiny", "--device", "cuda:x", "--out", out], "--device"),
    ]
    for argv, message in cases:
        rc = main(["reconstruct", *argv])
        err = capsys.readouterr().err
        assert rc == 2 and message in err, (argv, err)
        assert "Traceback" not in err and err.count("\n") == 1, err


@pytest.mark.parametrize("mode,flags", [
    ("prune", ["--cache", "xstream", "--cache-tokens", "100", "--pool-size", "16", "--kv-bits", "16"]),
    ("prune_small", ["--cache", "xstream", "--cache-tokens", "12", "--pool-size", "16", "--kv-bits", "16"]),
])
@pytest.mark.slow
def test_cache_flags_reach_the_cache(tmp_path, tiny_dir, tiny_model_args, mode, flags):
    """The xstream flags reproduce the official XStreamVGGT runs (the CLI passes its CacheConfig through)."""
    out = tmp_path / f"{mode}.npz"
    assert main(["reconstruct", str(tiny_dir / "inputs.npz"), *tiny_model_args, *flags, "--out", str(out)]) == 0
    got, ref = np.load(out), np.load(tiny_dir / f"outputs_{mode}.npz")
    np.testing.assert_array_equal(got["cache_len_global"], ref["cache_len_global"])
    np.testing.assert_array_equal(got["cache_len_camera"], ref["cache_len_camera"])
    for key in ("depth", "world_points", "pose_enc"):
        for i in range(6):
            assert np.abs(got[key][i] - ref[key][i]).max() <= REL_TOL * np.abs(ref[key][i]).max(), (key, i)


def test_image_folder_applies_exif_orientation(tmp_path):
    from PIL import Image

    from xstreamvggt.io import open_sequence

    # a phone photo: landscape pixels (top half black) tagged "rotate 90 degrees clockwise to view"
    pixels = np.full((28, 56, 3), 255, np.uint8)
    pixels[:14] = 0
    exif = Image.Exif()
    exif[0x0112] = 6
    Image.fromarray(pixels).save(tmp_path / "0.jpg", exif=exif.tobytes(), quality=95)
    # the next frame of the same portrait shot, stored upright without a tag
    Image.fromarray(np.ascontiguousarray(np.rot90(pixels, k=-1))).save(tmp_path / "1.jpg", quality=95)
    frames = list(open_sequence(tmp_path, target=28, mode="pad"))
    assert [f.mapping.orig_size for f in frames] == [(56, 28), (56, 28)]
    upright = frames[0].image[0].numpy()  # [28, 28]: the 14-wide portrait in the middle, white pad
    assert upright[:, 7:14].mean() > 0.9 and upright[:, 14:21].mean() < 0.1  # black half is on the right
    assert np.abs(frames[0].image.numpy() - frames[1].image.numpy()).max() < 0.1


@pytest.mark.slow
def test_unwritable_output_is_one_clear_error(tmp_path, tiny_dir, tiny_model_args, capsys, monkeypatch):
    inp = str(tiny_dir / "inputs.npz")
    a_file = tmp_path / "file.npz"
    a_file.write_bytes(b"")
    assert main(["reconstruct", inp, *tiny_model_args, "--out", str(a_file / "o.npz")]) == 2
    assert "not a folder" in capsys.readouterr().err
    assert main(["reconstruct", inp, *tiny_model_args, "--max-frames", "0", "--out", str(tmp_path / "o.npz")]) == 2
    assert "--max-frames must be >= 1" in capsys.readouterr().err

    def disk_full(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez", disk_full)
    out = tmp_path / "o.npz"
    assert main(["reconstruct", inp, *tiny_model_args, "--max-frames", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "cannot write" in err and "No space left" in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == [a_file]  # no partial file left behind


def test_out_of_memory_is_one_clear_error(tmp_path, tiny_dir, tiny_model_args, capsys, monkeypatch):
    import torch

    from xstreamvggt.session import StreamingSession
    from xstreamvggt.weights import ModelSource

    inp = str(tiny_dir / "inputs.npz")
    real_step = StreamingSession.step

    def step_then_oom(self, frame, **kw):
        if self.frames_seen == 2:
            raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")
        return real_step(self, frame, **kw)

    monkeypatch.setattr(StreamingSession, "step", step_then_oom)
    assert main(["reconstruct", inp, *tiny_model_args, "--out", str(tmp_path / "o.npz")]) == 2
    err = capsys.readouterr().err
    assert "out of memory on cpu at frame 2" in err and "--cache xstream" in err and "Traceback" not in err

    def load_oom(self, device="cpu", dtype="float32"):
        raise torch.OutOfMemoryError("CUDA out of memory")

    monkeypatch.setattr(ModelSource, "load", load_oom)
    assert main(["reconstruct", inp, *tiny_model_args, "--out", str(tmp_path / "o.npz")]) == 2
    assert "not enough memory on cpu for the model" in capsys.readouterr().err


def test_palette_gif_frames_are_read_whole(tmp_path):
    pytest.importorskip("imageio.v3")
    from PIL import Image

    from xstreamvggt.io import open_sequence

    rng = np.random.default_rng(0)
    grey = [(rng.random((28, 42)) * 255).astype(np.uint8) for _ in range(3)]
    frames = [Image.fromarray(g).convert("P") for g in grey]  # imageio reads these as [H, W] frames
    frames[0].save(tmp_path / "clip.gif", save_all=True, append_images=frames[1:])
    seq = open_sequence(tmp_path / "clip.gif", target=42)
    assert seq.num_frames == 3
    got = [f.image for f in seq]
    assert [tuple(t.shape) for t in got] == [(3, 28, 42)] * 3  # not a 28x3 strip of the first columns
    assert np.abs(got[1][0].numpy() - grey[1] / 255.0).max() < 0.05


def test_image_folder_skips_hidden_files(tmp_path):
    from PIL import Image

    from xstreamvggt.io import open_sequence

    for i in (10, 2):
        Image.fromarray(np.full((28, 42, 3), i, np.uint8)).save(tmp_path / f"{i}.png")
    (tmp_path / "._2.png").write_bytes(b"\0\5\26\7 macOS AppleDouble")  # not an image
    seq = open_sequence(tmp_path, target=42)
    assert [f.name for f in seq] == ["2.png", "10.png"]


def test_export_writes_the_stream_formats(tmp_path, tiny_dir, tiny_model_args, capsys):
    import json

    from PIL import Image

    from xstreamvggt_client.sinks import read_glb_points, read_ply_points

    out, export = tmp_path / "out.npz", tmp_path / "export"
    assert main(["reconstruct", str(tiny_dir / "inputs.npz"), *tiny_model_args, "--out", str(out),
                 "--export", str(export)]) == 0
    got = np.load(out)
    s = len(got["depth"])
    err = capsys.readouterr().err  # stderr is not a terminal here: progress lines, first and last
    assert f"reconstruct: 1/{s} frames" in err and f"reconstruct: done, {s}/{s} frames" in err
    summary = json.loads((export / "summary.json").read_text())
    assert summary["frames"] == s and summary["outputs"]["depth_png_scale"] == 1000.0
    # the same arrays in the export's results.npz, plus the timestamps the formats need
    exported = np.load(export / "results.npz")
    for key in got.files:
        np.testing.assert_array_equal(exported[key], got[key])
    pts, _ = read_ply_points(export / "scene.ply")
    assert len(pts) == summary["outputs"]["points"] > 0
    np.testing.assert_array_equal(read_glb_points(export / "scene.glb")[0], pts)
    pngs = sorted((export / "depth").glob("*.png"))
    assert len(pngs) == s and len(sorted((export / "depth_vis").glob("*.png"))) == s
    d0 = np.asarray(Image.open(pngs[0]))
    np.testing.assert_array_equal(d0, np.rint(got["depth"][0, ..., 0].astype(np.float64) * 1000).astype(np.uint16))
    assert len((export / "trajectory.txt").read_text().splitlines()) == s
    assert (export / "colmap" / "images.txt").is_file()


def test_export_to_a_file_is_one_clear_error(tmp_path, tiny_dir, tiny_model_args, capsys):
    (tmp_path / "f").write_text("x")
    rc = main(["reconstruct", str(tiny_dir / "inputs.npz"), *tiny_model_args, "--out", str(tmp_path / "o.npz"),
               "--export", str(tmp_path / "f")])
    assert rc == 2 and "--export" in capsys.readouterr().err


def test_unwritable_save_session_is_refused_before_any_frame(tmp_path, tiny_dir, tiny_model_args, capsys,
                                                            monkeypatch):
    from xstreamvggt.session import StreamingSession

    def no_step(self, frame, **kw):
        raise AssertionError("a frame was streamed before --save-session was checked")

    monkeypatch.setattr(StreamingSession, "step", no_step)
    (tmp_path / "a_file").write_text("x")
    (tmp_path / "a_dir").mkdir()
    cases = [(tmp_path / "nope" / "s.xsv", "does not exist"), (tmp_path / "a_file" / "s.xsv", "not a folder"),
             (tmp_path / "a_dir", "is a folder")]
    for target, message in cases:
        rc = main(["reconstruct", str(tiny_dir / "inputs.npz"), *tiny_model_args, "--out", str(tmp_path / "b.npz"),
                   "--save-session", str(target)])
        err = capsys.readouterr().err
        assert rc == 2 and "--save-session" in err and message in err, (target, err)
        assert "Traceback" not in err and err.count("\n") == 1, err
    assert not (tmp_path / "b.npz").exists()


def test_a_late_save_session_failure_keeps_the_reconstruction(tmp_path, tiny_dir, tiny_model_args, capsys,
                                                              monkeypatch):
    from pathlib import Path

    real_write = Path.write_bytes

    def full_disk_for_sessions(self, data):
        if self.name.startswith("s.xsv"):
            raise OSError(28, "No space left on device")
        return real_write(self, data)

    monkeypatch.setattr(Path, "write_bytes", full_disk_for_sessions)
    out = tmp_path / "b.npz"
    rc = main(["reconstruct", str(tiny_dir / "inputs.npz"), *tiny_model_args, "--max-frames", "2", "--out", str(out),
               "--save-session", str(tmp_path / "s.xsv")])
    err = capsys.readouterr().err
    assert rc == 2 and "--save-session" in err and "No space left" in err and str(out) in err, err
    assert "Traceback" not in err
    assert np.load(out)["depth"].shape[0] == 2  # the frames streamed are not lost
    assert not (tmp_path / "s.xsv").exists() and not (tmp_path / "s.xsv.partial").exists()
