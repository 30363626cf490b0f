"""Session snapshots: a restored session continues bit-identically (every policy and bit width);
the format is versioned and checksummed and refuses other models and settings."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from xstreamvggt.cache import CacheConfig
from xstreamvggt.session import StreamingSession
from xstreamvggt.snapshot import FORMAT_VERSION, SnapshotError, model_identity, read_header
from xstreamvggt.weights import load_model

N, M = 3, 3  # frames before the snapshot, frames after it
XS4 = CacheConfig("xstream", 64, 16, kv_bits=4, group_size=16)

SLOW = pytest.mark.slow
CONFIGS = [
    CacheConfig("full", kv_bits=16),
    CacheConfig("full", kv_bits=4, group_size=16),
    CacheConfig("xstream", 64, 16, kv_bits=4, group_size=16),  # the fast lane runs these three
    pytest.param(CacheConfig("xstream", 64, 16, kv_bits=8, group_size=16, quantize_camera=True), marks=SLOW),
    pytest.param(CacheConfig("xstream", 64, 16, kv_bits=2, group_size=32), marks=SLOW),
    pytest.param(CacheConfig("xstream", 64, 16, kv_bits=16), marks=SLOW),
    pytest.param(CacheConfig("random", 80, kv_bits=4, group_size=16, seed=3), marks=SLOW),
    pytest.param(CacheConfig("sliding", 50, kv_bits=2, group_size=32), marks=SLOW),
    pytest.param(CacheConfig("sliding", 50, kv_bits=8, group_size=16), marks=SLOW),
    pytest.param(CacheConfig("xstream", 64, 16, kv_bits=4, group_size=16, fake_quant=True), marks=SLOW),
    pytest.param(CacheConfig("xstream", 64, 16, kv_bits=4, group_size=16, full_precision_special=True,
                             value_residual=False), marks=SLOW),
]


@pytest.fixture(scope="module")
def images(tiny_dir):
    return torch.from_numpy(np.load(tiny_dir / "inputs.npz")["images"])


def _outputs(r) -> list[np.ndarray]:
    return [r.depth, r.depth_conf, r.world_points, r.world_points_conf, r.pose_enc, r.extrinsic, r.intrinsic]


def _id(c) -> str:
    return (f"{c.policy}-{c.kv_bits}b{'-cam' if c.quantize_camera else ''}{'-fake' if c.fake_quant else ''}"
            f"{'-special' if c.full_precision_special else ''}{'' if c.value_residual else '-novres'}")


@pytest.mark.parametrize("cfg", CONFIGS, ids=[_id(c.values[0] if hasattr(c, "values") else c) for c in CONFIGS])
def test_restored_session_continues_bit_identically(model, images, cfg):
    with torch.inference_mode():
        straight = StreamingSession(model, cache_config=cfg)
        ref = [straight.step(images[i]) for i in range(N + M)]
        first = StreamingSession(model, cache_config=cfg)
        for i in range(N):
            first.step(images[i])
        data = first.snapshot()
        first.close()  # the restored session shares nothing with the original
        again = StreamingSession.restore(model, data)
        assert again.frames_seen == N and again.frame_size == (70, 98)
        got = [again.step(images[i]) for i in range(N, N + M)]
    for a, b in zip(got, ref[N:], strict=True):
        for x, y in zip(_outputs(a), _outputs(b), strict=True):
            assert torch.equal(torch.from_numpy(x), torch.from_numpy(y))
        assert a.frame_index == b.frame_index
        assert a.cache_len_global == b.cache_len_global and a.cache_len_camera == b.cache_len_camera
        assert a.cache_bytes == b.cache_bytes


def test_header_and_format(model, images):
    s = StreamingSession(model, cache_config=XS4)
    with torch.inference_mode():
        s.step(images[0])
        s.step(images[1])
    data = s.snapshot()
    h = read_header(data)
    assert h["frames_seen"] == 2 and h["frame_size"] == [70, 98] and h["dtype"] == "float32"
    assert h["model"] == model_identity(model) and h["cache_bytes"] == s.cache_bytes()
    assert CacheConfig(**h["cache_config"]) == XS4
    assert data[:8] == b"XSVSNAP\0" and int.from_bytes(data[8:12], "little") == FORMAT_VERSION


def test_damaged_or_foreign_snapshots_are_refused(model, images, tiny_dir):
    s = StreamingSession(model, cache_config=XS4)
    with torch.inference_mode():
        s.step(images[0])
    data = s.snapshot()
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0xFF
    with pytest.raises(SnapshotError, match="checksum"):
        StreamingSession.restore(model, bytes(flipped))
    with pytest.raises(SnapshotError, match="checksum|short"):
        StreamingSession.restore(model, data[:-100])
    with pytest.raises(SnapshotError, match="magic"):
        StreamingSession.restore(model, b"NOTASNAP" + data[8:])
    future = data[:8] + (FORMAT_VERSION + 1).to_bytes(4, "little") + data[12:]
    with pytest.raises(SnapshotError, match="version"):
        StreamingSession.restore(model, future)
    with pytest.raises(SnapshotError, match="cache settings"):
        StreamingSession.restore(model, data, cache_config=dataclasses.replace(XS4, max_tokens=32))
    # the same architecture with other weights is another model
    other = load_model(model_config=tiny_dir / "config.json", weights=tiny_dir / "weights.safetensors").eval()
    with torch.no_grad():
        next(other.parameters()).add_(1e-3)
    assert model_identity(other) != model_identity(model)
    with pytest.raises(SnapshotError, match="another model"):
        StreamingSession.restore(other, data)


def test_a_failed_session_cannot_be_snapshotted(model):
    s = StreamingSession(model, cache_config=CacheConfig("full", kv_bits=16))
    s.failed = "RuntimeError: boom"
    with pytest.raises(RuntimeError, match="failed"):
        s.snapshot()


def test_reconstruct_save_and_resume_session_continue_bit_identically(tmp_path, tiny_dir, capsys):
    from xstreamvggt.cli import main

    model_args = ["--model-config", str(tiny_dir / "config.json"), "--weights", str(tiny_dir / "weights.safetensors")]
    cache = ["--cache", "xstream", "--cache-tokens", "64", "--kv-bits", "4", "--group-size", "16"]
    images = np.load(tiny_dir / "inputs.npz")["images"]
    np.savez(tmp_path / "head.npz", images=images[:3])
    np.savez(tmp_path / "tail.npz", images=images[3:])
    run = lambda src, out, *extra: main(["reconstruct", str(src), *model_args, *cache, "--out", str(out), *extra])  # noqa: E731
    assert run(tiny_dir / "inputs.npz", tmp_path / "all.npz") == 0
    assert run(tmp_path / "head.npz", tmp_path / "head_out.npz", "--save-session", str(tmp_path / "s.xsv")) == 0
    # the snapshot's cache settings apply, whatever the flags say
    assert main(["reconstruct", str(tmp_path / "tail.npz"), *model_args, "--out", str(tmp_path / "tail_out.npz"),
                 "--resume-session", str(tmp_path / "s.xsv")]) == 0
    whole, head, tail = (np.load(tmp_path / n) for n in ("all.npz", "head_out.npz", "tail_out.npz"))
    for k in ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc", "cache_len_global",
              "cache_bytes"):
        assert np.array_equal(np.concatenate([head[k], tail[k]]), whole[k]), k
    (tmp_path / "bad.xsv").write_bytes(b"garbage")
    capsys.readouterr()
    assert main(["reconstruct", str(tmp_path / "tail.npz"), *model_args, "--out", str(tmp_path / "x.npz"),
                 "--resume-session", str(tmp_path / "bad.xsv")]) != 0
    err = capsys.readouterr().err
    assert "--resume-session" in err and "snapshot" in err and "Traceback" not in err
