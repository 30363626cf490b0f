"""The cache policies inside the tiny reference model, against the official outputs.

`xstream` with 16-bit storage must reproduce `outputs_prune.npz` (L_max 100) and
`outputs_prune_small.npz` (L_max 12, camera-trunk pruning) within 1e-5 x max|ref| with the
same kept rows and cache lengths; the test-only official fake quantization must match
frame 0 of `outputs_prune_quant.npz`; real INT4 storage must stay as close to
`outputs_prune.npz` as the official simulation does.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from xstreamvggt.cache import CacheConfig

ARRAYS = ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc", "pose_enc_iters",
          "agg_tokens", "dino_patch_tokens")
OUTPUTS = ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc")


@pytest.fixture(scope="module")
def images(tiny_dir):
    return np.load(tiny_dir / "inputs.npz")["images"]


def run(model, images, cache_cfg, hooks=False):
    """Stream the frames; returns stacked arrays, per-frame kept rows / T_in per global layer,
    and the camera-trunk prune events (frame, layer, T_in, kept)."""
    from xstreamvggt.session import StreamingSession

    s = StreamingSession(model, cache_cfg)
    out = {k: [] for k in ARRAYS}
    lens_g, lens_c, kept, t_in, cam_events = [], [], [], [], []
    frame = [0]
    for li, layer in enumerate(s.cache.camera_layers):
        layer.on_prune = (lambda li: lambda r: cam_events.append((frame[0], li, r.total, r.kept.tolist())))(li)
    with torch.no_grad():
        for i, img in enumerate(images):
            frame[0] = i
            before = [c.prune_count for c in s.cache.global_layers]
            r = s.step(img, return_tokens=True)
            for k in ARRAYS:
                out[k].append(getattr(r, k) if k not in ("pose_enc_iters",) else r.pose_enc_iters)
            lens_g.append(r.cache_len_global)
            lens_c.append(r.cache_len_camera)
            kept.append([c.last_prune.kept.tolist() if c.prune_count > b else None
                         for c, b in zip(s.cache.global_layers, before)])
            t_in.append([c.last_prune.total if c.prune_count > b else 0
                         for c, b in zip(s.cache.global_layers, before)])
    arrays = {k: np.stack(v) for k, v in out.items()}
    return arrays, np.array(lens_g), np.array(lens_c), kept, np.array(t_in), cam_events, s


def rel_err(a, ref):
    a = np.asarray(a).reshape(np.shape(ref))
    return float(np.abs(a - ref).max() / np.abs(ref).max())


def assert_close_per_frame(arrays, ref, frames, tol=1e-5):
    for k in ARRAYS:
        for f in frames:
            e = rel_err(arrays[k][f], ref[k][f])
            assert e <= tol, f"{k} frame {f}: max diff / max|ref| = {e:.2e} > {tol}"


def assert_kept(kept, ref):
    for f in range(ref["kept_idx"].shape[0]):
        for l in range(ref["kept_idx"].shape[1]):
            want = ref["kept_idx"][f, l]
            if ref["prune_T_in"][f, l] == 0:
                assert kept[f][l] is None, f"frame {f} layer {l}: pruned but the reference did not"
            else:
                assert kept[f][l] == want.tolist(), f"frame {f} layer {l}: kept rows differ"


def test_prune_matches_reference(model, images, tiny_dir):
    ref = np.load(tiny_dir / "outputs_prune.npz")
    arrays, lg, lc, kept, t_in, cam, _ = run(model, images, CacheConfig("xstream", 100, 16, 16))
    np.testing.assert_array_equal(lg, ref["cache_len_global"])
    np.testing.assert_array_equal(lc, ref["cache_len_camera"])
    np.testing.assert_array_equal(t_in, ref["prune_T_in"])
    assert_kept(kept, ref)
    assert kept[3][0] == ref["kept_idx_f3_l0"].tolist()
    assert cam == []
    assert_close_per_frame(arrays, ref, range(len(images)))


def test_prune_small_matches_reference(model, images, tiny_dir):
    ref = np.load(tiny_dir / "outputs_prune_small.npz")
    arrays, lg, lc, kept, t_in, cam, _ = run(model, images, CacheConfig("xstream", 12, 16, 16))
    np.testing.assert_array_equal(lg, ref["cache_len_global"])
    np.testing.assert_array_equal(lc, ref["cache_len_camera"])
    np.testing.assert_array_equal(t_in, ref["prune_T_in"])
    assert_kept(kept, ref)
    assert len(cam) == len(ref["cam_prune_frame"])
    for (f, l, t, k), rf, rl, rt, rk in zip(cam, ref["cam_prune_frame"], ref["cam_prune_layer"],
                                            ref["cam_prune_T_in"], ref["cam_prune_kept"]):
        assert (f, l, t, k) == (rf, rl, rt, rk.tolist())
    assert_close_per_frame(arrays, ref, range(len(images)))


@pytest.mark.slow
def test_official_fake_quant_frame0_and_early_frames(model, images, tiny_dir):
    ref = np.load(tiny_dir / "outputs_prune_quant.npz")
    cfg = CacheConfig("xstream", 100, 16, kv_bits=4, group_size=64, fake_quant=True)
    arrays, lg, lc, kept, t_in, _, _ = run(model, images, cfg)
    np.testing.assert_array_equal(lg, ref["cache_len_global"])
    np.testing.assert_array_equal(t_in, ref["prune_T_in"])
    assert_close_per_frame(arrays, ref, [0])
    # frames 1-2: the official run itself moves by ~3e-5 under 1e-7 input noise (README)
    assert_close_per_frame(arrays, ref, [1, 2], tol=3e-4)


@pytest.mark.slow
@pytest.mark.parametrize("group", [64, 16])  # 16: almost nothing left in the full-precision residual
def test_real_int4_no_worse_than_official_simulation(model, images, tiny_dir, group):
    prune = np.load(tiny_dir / "outputs_prune.npz")
    official = np.load(tiny_dir / "outputs_prune_quant.npz")
    cfg = CacheConfig("xstream", 100, 16, kv_bits=4, group_size=group)
    arrays, lg, *_ , s = run(model, images, cfg)
    np.testing.assert_array_equal(lg, prune["cache_len_global"])
    report = []
    for k in OUTPUTS:
        ours = rel_err(arrays[k], prune[k])
        theirs = rel_err(official[k], prune[k])
        report.append(f"{k}: real int4 {ours:.2e} vs official simulation {theirs:.2e}")
        assert ours <= theirs, report[-1]
    print("\n".join(report))
    st = s.cache.global_layers[0].storage
    assert st.requant_events <= st.tokens_stored


def rel_l2(a, ref):
    a = np.asarray(a).reshape(np.shape(ref))
    return float(np.linalg.norm(a - ref) / np.linalg.norm(ref))


@pytest.mark.slow
def test_real_int4_pose_below_official_simulation_at_g64(model, images):
    """Relative L2 vs the unquantized pruned run of the same frames (bench/results/int4_deviation.md):
    the packed INT4 storage as configured by default (value residual) deviates on every output at most
    0.8x as much as the official simulation at G = 64 (measured: 0.54 worst, pose_enc 0.42), and on
    pose_enc at most 0.6x. Deterministic: fixed fixture, weights and settings."""
    base, *_ = run(model, images, CacheConfig("xstream", 100, 16, kv_bits=16))
    ours, *_ = run(model, images, CacheConfig("xstream", 100, 16, kv_bits=4, group_size=64))
    sim, *_ = run(model, images, CacheConfig("xstream", 100, 16, kv_bits=4, group_size=64, fake_quant=True))
    ratio = {k: rel_l2(ours[k], base[k]) / rel_l2(sim[k], base[k]) for k in OUTPUTS}
    print({k: round(r, 3) for k, r in ratio.items()})
    assert ratio["pose_enc"] <= 0.6, ratio
    assert all(r <= 0.8 for r in ratio.values()), ratio
